"""Named constants of the analysis (the contract values of ../shared/DESIGN.md).

Method and statement ids, CSV columns and file names are contracts checked
outside this package: change them only together with DESIGN.md.
"""
from __future__ import annotations

# Method ids in the order the paper lists them (tables and figures use it).
METHODS = ("edfm", "sela", "geo1", "geo2", "deep")
ORIGINAL = "original"
# Display names used in the paper (figures and report only).
METHOD_LABELS = {"edfm": "EDFM", "sela": "Sela", "geo1": "Geo.1", "geo2": "Geo.2",
                 "deep": "Deep"}

STATEMENTS = ("identity", "expected", "like")
STATEMENT_TEXT = {
    "identity": "They preserve the identity of the person",
    "expected": "They correspond to what would be expected of a caricature",
    "like": "I like the results",
}
LIKERT_MIN, LIKERT_MAX = 1, 5

STATUSES = ("in_progress", "completed", "withdrawn", "excluded")
COMPLETED = "completed"

# Export CSV contract: the named columns come first, in this order.
RANKINGS_FILE = "rankings.csv"
LIKERT_FILE = "likert.csv"
PARTICIPANTS_FILE = "participants.csv"
RANKINGS_COLUMNS = ("participant", "trial", "identity", "method", "position", "rank", "rt_ms")
LIKERT_COLUMNS = ("participant", "method", "statement", "score", "rt_ms")
PARTICIPANTS_COLUMNS = ("participant", "status", "started_at", "completed_at", "age", "gender")
CSV_COLUMNS = {RANKINGS_FILE: RANKINGS_COLUMNS, LIKERT_FILE: LIKERT_COLUMNS,
               PARTICIPANTS_FILE: PARTICIPANTS_COLUMNS}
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

# Output file names (contract: stats.json and report.html).
STATS_FILE = "stats.json"
REPORT_FILE = "report.html"
FIGURES_DIR = "figures"
TABLES_DIR = "tables"
