"""The ids, files and columns that ../shared/DESIGN.md fixes as contracts.

Checks outside this repository rely on them: change them only together with
DESIGN.md.  Every part takes them from here.
"""
from __future__ import annotations

import re

#: Caricature methods, in the order the paper lists them (tables and figures use it).
METHODS = ("edfm", "sela", "geo1", "geo2", "deep")
#: The unmodified face, shown beside the caricatures.
ORIGINAL = "original"
ALL_METHODS = (ORIGINAL,) + METHODS
#: Display names used in the paper (figures and reports only).
METHOD_LABELS = {"edfm": "EDFM", "sela": "Sela", "geo1": "Geo.1", "geo2": "Geo.2", "deep": "Deep"}

#: Likert statements of part 2 (paper section 5.3): id -> default wording.
STATEMENT_TEXT = {
    "identity": "They preserve the identity of the person",
    "expected": "They correspond to what would be expected of a caricature",
    "like": "I like the results",
}
STATEMENTS = tuple(STATEMENT_TEXT)
LIKERT_MIN, LIKERT_MAX = 1, 5

#: Participant status values.
IN_PROGRESS, COMPLETED, WITHDRAWN, EXCLUDED = "in_progress", "completed", "withdrawn", "excluded"
STATUSES = (IN_PROGRESS, COMPLETED, WITHDRAWN, EXCLUDED)

#: Export files and their leading columns (further columns may follow, in any order).
RANKINGS_FILE = "rankings.csv"
LIKERT_FILE = "likert.csv"
PARTICIPANTS_FILE = "participants.csv"
RANKINGS_COLUMNS = ("participant", "trial", "identity", "method", "position", "rank", "rt_ms")
LIKERT_COLUMNS = ("participant", "method", "statement", "score", "rt_ms")
PARTICIPANTS_COLUMNS = ("participant", "status", "started_at", "completed_at", "age", "gender")
CSV_COLUMNS = {RANKINGS_FILE: RANKINGS_COLUMNS, LIKERT_FILE: LIKERT_COLUMNS,
               PARTICIPANTS_FILE: PARTICIPANTS_COLUMNS}

#: A stimulus set's manifest (written by stimuli, read by study_app).
MANIFEST_FILE = "manifest.csv"
MANIFEST_COLUMNS = ("image_id", "identity", "method", "file")

#: Analysis outputs.
STATS_FILE = "stats.json"
REPORT_FILE = "report.html"

# ---------------------------------------------------------------------------
# A lab's own study (DESIGN.md: "The method set is open").  These say what is
# free and what is reserved; every part checks ids with them.

#: Ids of a study's own methods and statements.
ID_PATTERN = r"[a-z][a-z0-9_]{0,31}"
ID_RE = re.compile(rf"^{ID_PATTERN}$")
#: Method ids nobody else may take: the paper's five and the unmodified face.
RESERVED_METHOD_IDS = frozenset(ALL_METHODS)
#: Methods on one ranking page.
MIN_STUDY_METHODS, MAX_STUDY_METHODS = 2, 8
#: Likert statements per page and points on the scale.
MAX_STATEMENTS = 10
MIN_SCALE_POINTS, MAX_SCALE_POINTS = 2, 11
#: The paper's scale (its five labels, 1 = strongly disagree).
DEFAULT_SCALE_LABELS = ("Strongly disagree", "Disagree", "Neither agree nor disagree",
                        "Agree", "Strongly agree")
#: The group of the Python entry points that add methods (name = method id).
METHOD_ENTRY_POINT_GROUP = "caristudy.methods"

#: Pairwise trials (2AFC) and the data package that describes an export.
PAIRWISE_FILE = "pairwise.csv"
PAIRWISE_COLUMNS = ("participant", "trial", "identity", "left", "right", "chosen", "rt_ms")
DATAPACKAGE_FILE = "datapackage.json"


def check_id(value, what: str = "id") -> str:
    """``value`` if it is a free-form id (``[a-z][a-z0-9_]{0,31}``), else ValueError naming it.

    >>> check_id("scale2", "method id")
    'scale2'
    """
    if not isinstance(value, str) or not ID_RE.match(value):
        raise ValueError(f"{what} {value!r} must match {ID_PATTERN} "
                         "(a lowercase letter, then up to 31 lowercase letters, digits or _)")
    return value


def is_paper_design(methods, statements, points) -> bool:
    """Whether a design is the paper's: its five methods, its three statements, 5 points.

    >>> is_paper_design(METHODS, STATEMENTS, 5)
    True
    """
    return (tuple(methods) == METHODS and tuple(statements) == STATEMENTS
            and int(points) == LIKERT_MAX - LIKERT_MIN + 1)
