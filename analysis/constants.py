"""Named constants of the analysis (the contract values of ../shared/DESIGN.md).

Method and statement ids, CSV columns and file names are contracts checked
outside this package: change them only together with DESIGN.md.
"""
from __future__ import annotations

# Contract ids, files and columns come from the floor package.
from caristudy_common.contract import (COMPLETED, CSV_COLUMNS, LIKERT_COLUMNS,  # noqa: F401
                                       LIKERT_FILE, LIKERT_MAX, LIKERT_MIN, METHOD_LABELS,
                                       METHODS, ORIGINAL, PARTICIPANTS_COLUMNS,
                                       PARTICIPANTS_FILE, RANKINGS_COLUMNS, RANKINGS_FILE,
                                       REPORT_FILE, STATEMENT_TEXT, STATEMENTS, STATS_FILE,
                                       STATUSES as _CONTRACT_STATUSES)

#: Participant statuses an export may hold: the contract's, and ``timed_out`` (a session
#: abandoned past the study's time-out, exported with ``--all``; issue 33).
TIMED_OUT = "timed_out"
STATUSES = tuple(dict.fromkeys((*_CONTRACT_STATUSES, TIMED_OUT)))

TABLE_FILES = {"rankings": RANKINGS_FILE, "likert": LIKERT_FILE,
               "participants": PARTICIPANTS_FILE}

# The study's design (paper section 5.3).
N_IDENTITIES = 12
IDENTITY_NAMES = tuple(f"id{i:02d}" for i in range(1, N_IDENTITIES + 1))

# Statistics.
ALPHA = 0.05
TOP_K = (1, 2, 3)
# Differences are rounded before the signed-rank test so that equal
# differences tie and zero differences drop whatever the floating-point noise.
WILCOXON_DECIMALS = 9
# R's wilcox.test uses the exact null distribution below this many non-zero
# differences (when there are no ties and no zeros).
WILCOXON_EXACT_BELOW = 50
CI_LEVEL = 0.95

# Output folders beside stats.json and report.html.
FIGURES_DIR = "figures"
TABLES_DIR = "tables"

# A ranking trial from which the study app left flagged images out ranks fewer
# methods; fewer than this is no ranking.
MIN_TRIAL_METHODS = 2
