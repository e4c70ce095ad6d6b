"""Named constants of the study app, in one place.

The method, statement and status ids are contracts of ../shared/DESIGN.md:
the export and the analysis rely on them.
"""
from __future__ import annotations

# Contract ids (method, statement, status, manifest) come from the floor package.
from caristudy_common.contract import (ALL_METHODS, COMPLETED, EXCLUDED, IN_PROGRESS,  # noqa: F401
                                       LIKERT_MAX, LIKERT_MIN, MANIFEST_COLUMNS, METHODS,
                                       STATUSES, WITHDRAWN)
from caristudy_common.contract import MANIFEST_FILE as MANIFEST  # noqa: F401
from caristudy_common.contract import ORIGINAL as REFERENCE  # noqa: F401
from caristudy_common.contract import STATEMENT_TEXT as STATEMENTS  # noqa: F401

#: A session that went without an answer past the study's
#: ``session_timeout_min`` (it frees its place); extends the contract's four
#: statuses, exported only with ``--all``.
TIMED_OUT = "timed_out"
ALL_STATUSES = STATUSES + (TIMED_OUT,)

LIKERT_LABELS = ("Strongly disagree", "Disagree", "Neither agree nor disagree",
                 "Agree", "Strongly agree")
#: Statement id of the instructed-response item (never exported to likert.csv).
ATTENTION_STATEMENT = "attention"

#: Trial kinds, in protocol order.  Only ``ranking`` and ``likert`` are exported.
PRACTICE, RANKING, REPEAT, LIKERT = "practice", "ranking", "repeat", "likert"
TRIAL_KINDS = (PRACTICE, RANKING, REPEAT, LIKERT)
#: A pairwise-comparison trial of Part 1 (study_app/pairwise.py); exported to pairwise.csv.
PAIRWISE = "pairwise"

#: Query parameters recorded from recruiters (Prolific, MTurk) -> participant column.
RECRUITER_PARAMS = {
    "PROLIFIC_PID": "prolific_pid",
    "STUDY_ID": "prolific_study_id",
    "SESSION_ID": "prolific_session_id",
    "workerId": "worker_id",
    "assignmentId": "assignment_id",
    "hitId": "hit_id",
}
#: Which of them identify a person (one participation per id).
EXTERNAL_ID_PARAMS = ("PROLIFIC_PID", "workerId")
MAX_PARAM_LENGTH = 100  # with "PROLIFIC_PID:" it fits external_id (128)
#: The characters of a recruiter id (Prolific: 24 hex digits; MTurk: upper-case
#: letters and digits; the simulator: letters, digits, - and _).  Anything
#: else is refused at the door: it never reaches the CSVs a spreadsheet opens.
RECRUITER_ID_PATTERN = r"[A-Za-z0-9_-]{1,%d}" % MAX_PARAM_LENGTH

#: Gender options of the optional demographics form.
GENDERS = ("female", "male", "non-binary", "other", "prefer not to say")
AGE_MIN, AGE_MAX = 18, 120

#: ``status`` values of a stimulus manifest row (stimuli/manifest.py writes them):
#: a flagged image tripped the quality flags, a failed one was not produced.
STATUS_OK, STATUS_FLAGGED, STATUS_FAILED = "ok", "flagged", "failed"
#: What a study does with flagged images (study-file key ``flagged``): leave
#: them out of the trials, show them, or leave out every identity that has one.
FLAGGED_OMIT, FLAGGED_SERVE, FLAGGED_DROP_IDENTITY = "omit", "serve", "drop-identity"
FLAGGED_CHOICES = (FLAGGED_OMIT, FLAGGED_SERVE, FLAGGED_DROP_IDENTITY)
#: A ranking trial needs at least this many caricatures (with "omit", an
#: identity with fewer unflagged ones is left out).
MIN_RANKED = 2
#: How positions (Part 1) and the method order (Part 2) are randomized per participant.
COUNTERBALANCED, RANDOM = "counterbalanced", "random"
ORDERINGS = (COUNTERBALANCED, RANDOM)

#: Image files a stimulus set may use.
IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg",
               ".webp": "image/webp"}

#: Request limits.
MAX_BODY_BYTES = 16 * 1024
MAX_RT_MS = 24 * 3600 * 1000
SUBMISSION_ID_MAX = 64

#: Participant tokens and completion codes.
TOKEN_BYTES = 24
CODE_ALPHABET = "ABCDEFGHJKLMNPQRSTUVWXYZ23456789"  # no 0/O, 1/I
CODE_LENGTH = 8

#: A participant in progress without activity for this long counts as dropped.
DROPPED_AFTER_S = 30 * 60

#: Enrolments (and resumes) per client address per window; 0 turns the limit off.
ENROL_LIMIT = 50
ENROL_WINDOW_S = 10 * 60
ENROL_LIMIT_ENV = "CARISTUDY_ENROL_LIMIT"

#: Admin login rate limit, per client address: this many failures within the
#: window pass at once; after them each attempt waits for a back-off that
#: doubles per failure up to LOGIN_BACKOFF_MAX_S (a delay, never a lock: an
#: attacker sharing the admin's address delays the admin by at most that).
LOGIN_MAX_FAILURES = 5
LOGIN_WINDOW_S = 5 * 60
LOGIN_BACKOFF_BASE_S = 2.0
LOGIN_BACKOFF_MAX_S = 60
ADMIN_PASSWORD_ENV = "CARISTUDY_ADMIN_PASSWORD"
ADMIN_PASSWORD_HASH_ENV = "CARISTUDY_ADMIN_PASSWORD_HASH"
DATABASE_URL_ENV = "DATABASE_URL"
STUDY_ENV = "CARISTUDY_STUDY"
STIMULI_ENV = "CARISTUDY_STIMULI"
SECURE_COOKIES_ENV = "CARISTUDY_SECURE_COOKIES"   # "0" turns the Secure flag off
MIGRATE_ENV = "CARISTUDY_MIGRATE"                 # "0": check the schema instead of upgrading
#: how many reverse proxies in front of the server set X-Forwarded-For/-Proto/-Host
#: (werkzeug's ProxyFix); default 0: the headers are ignored, never trusted
TRUSTED_PROXIES_ENV = "CARISTUDY_TRUSTED_PROXIES"
SQLITE_SYNCHRONOUS_ENV = "CARISTUDY_SQLITE_SYNCHRONOUS"   # NORMAL (default), FULL, EXTRA
MIN_PASSWORD_LENGTH = 8

#: SQLite: how long a writer waits for the lock before failing.
SQLITE_BUSY_TIMEOUT_S = 10.0
#: SQLite WAL checkpoints run in a background thread of each writing process
#: this often (a checkpoint copies pages and fsyncs: ~20 ms that a request
#: holding the write lock would otherwise wait for) ...
SQLITE_CHECKPOINT_INTERVAL_S = 1.0
#: ... which stops after this long without writes, and starts again with the next one
SQLITE_CHECKPOINT_IDLE_S = 30.0
#: a writer still checkpoints itself if the WAL grows past this many pages
#: (SQLite's default is 1,000; the background thread normally keeps it far below)
SQLITE_WAL_AUTOCHECKPOINT_PAGES = 20000

#: The recruiter parameter carrying the per-session value that a resume from
#: another browser must bring, per person-id parameter (a study file's
#: ``session_param`` names another): Prolific's SESSION_ID, MTurk's assignmentId.
SESSION_PARAMS = {"PROLIFIC_PID": "SESSION_ID", "workerId": "assignmentId"}
#: What a study file's ``session_param`` may be (a query parameter name).
SESSION_PARAM_PATTERN = r"[A-Za-z][A-Za-z0-9_]{0,39}"
#: Refused answers (409 already answered / not current, 404 not this
#: participant's trial, 403) per participant per window; past it, 429.
REFUSAL_LIMIT = 100
REFUSAL_WINDOW_S = 10 * 60
#: The largest trial id (the column is a 32-bit INTEGER on PostgreSQL).
TRIAL_ID_MAX = 2**31 - 1
#: Admin logins: failures of all addresses together per LOGIN_WINDOW_S past
#: which only browsers with a device cookie (an earlier successful login)
#: may try; the device cookie lives this long.
LOGIN_GLOBAL_FAILURES = 50
DEVICE_COOKIE_DAYS = 180
