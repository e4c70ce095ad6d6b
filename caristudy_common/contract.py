"""The ids, files and columns that ../shared/DESIGN.md fixes as contracts.

Checks outside this repository rely on them: change them only together with
DESIGN.md.  Every part takes them from here.
"""
from __future__ import annotations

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
