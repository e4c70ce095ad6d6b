"""The participant protocol on the database, independent of HTTP: enrol,
state, answers, demographics, withdrawal, completion.

Every function takes the app's resources ``res`` (an object with ``db``, a
:class:`~study_app.db.Database`, and ``layouts``, a
:class:`~study_app.layout.LayoutCache`: the app's
:class:`~study_app.app.AppState`) and a :class:`~study_app.study.Study`; errors
a client can cause raise :class:`ProtocolError` with an HTTP status and a
message naming the problem, after rolling back (no stored data changes).
Each answer is committed in its own short transaction before it is
acknowledged.
"""
from __future__ import annotations

import hashlib
import hmac
import random
import re
import secrets
import zlib
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

from sqlalchemy import update
from sqlalchemy.exc import IntegrityError

from .constants import (AGE_MAX, AGE_MIN, ATTENTION_STATEMENT, CODE_ALPHABET, CODE_LENGTH,
                        COMPLETED, EXCLUDED, EXTERNAL_ID_PARAMS, GENDERS, IN_PROGRESS,
                        LIKERT, MAX_PARAM_LENGTH, MAX_RT_MS, PAIRWISE,
                        PRACTICE, RANKING, RECRUITER_ID_PATTERN, RECRUITER_PARAMS, REFUSAL_LIMIT,
                        REFUSAL_WINDOW_S, REPEAT, SESSION_PARAMS, SUBMISSION_ID_MAX, TOKEN_BYTES,
                        TIMED_OUT, TRIAL_ID_MAX, WITHDRAWN)
from . import pairwise as pw
from . import raw_sql as sql
from .db import read_transaction, write_transaction
from .design import plan_participant
from .layout import Layout, plan_layout
from .models import participants
from .quality import assess
from .study import Study

SUBMISSION_RE = re.compile(r"[A-Za-z0-9_-]{8,%d}" % SUBMISSION_ID_MAX)
RANKING_KINDS = (PRACTICE, RANKING, REPEAT)
_SEQ_RETRIES = 20
_PRUNE_ALL_ONE_IN = 200


class ProtocolError(Exception):
    """A request the protocol refuses: ``status`` is the HTTP status."""

    def __init__(self, status: int, message: str, **extra):
        super().__init__(message)
        self.status = status
        self.message = message
        self.extra = extra
        #: the participant whose request was refused, where known (per-token limit)
        self.participant_id = None


def utcnow() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def _now(res) -> datetime:
    """The app's clock (``res.now``, the ``NOW`` setting of tests), else :func:`utcnow`."""
    clock = getattr(res, "now", None)
    return clock() if clock is not None else utcnow()


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_code(study: Study) -> str:
    if study.completion_code:
        return study.completion_code
    return "".join(secrets.choice(CODE_ALPHABET) for _ in range(CODE_LENGTH))


_RECRUITER_ID = re.compile(RECRUITER_ID_PATTERN)


def _param_value(params, param):
    value = params.get(param)
    if value is None or value == "":
        return None
    if not isinstance(value, str):
        raise ProtocolError(400, f"parameter {param} must be a string, "
                                 f"got {type(value).__name__}")
    if not _RECRUITER_ID.fullmatch(value):  # no stripping: a real id has no spaces
        raise ProtocolError(400, f"parameter {param} must be 1-{MAX_PARAM_LENGTH} "
                                 "letters, digits, - or _")
    return value


def recruiter_fields(params, session_param: str = "") -> dict:
    """Participant columns from recruiter query parameters (Prolific, MTurk).

    Each value must be 1-128 letters, digits, ``-`` or ``_``
    (:data:`~study_app.constants.RECRUITER_ID_PATTERN`); others are refused
    with 400, so no formula or control character is ever stored.

    ``recruiter_session`` is the per-session value a resume must match: the
    parameter ``session_param`` names (a study-file key), else ``SESSION_ID``
    for a ``PROLIFIC_PID`` and ``assignmentId`` for a ``workerId``
    (:data:`~study_app.constants.SESSION_PARAMS`)."""
    out = {}
    for param, column in RECRUITER_PARAMS.items():
        value = _param_value(params, param)
        if value is not None:
            out[column] = value
    for param in EXTERNAL_ID_PARAMS:
        column = RECRUITER_PARAMS[param]
        if column in out:
            out["external_id"] = f"{param}:{out[column]}"
            session = _param_value(params, session_param or SESSION_PARAMS[param])
            if session is not None:
                out["recruiter_session"] = session
            break
    return out


def link_params(study: Study) -> tuple:
    """The query parameters a consent page carries over to the enrolment."""
    extra = (study.session_param,) if study.session_param not in ("", *RECRUITER_PARAMS) else ()
    return tuple(RECRUITER_PARAMS) + extra


# --------------------------------------------------------------------- enrol
def enrol(res, study: Study, params=None, user_agent: str = "",
          image_url=None, address: str | None = None, pilot: bool = False,
          condition: str | None = None) -> dict:
    """Create a participant who consented (or resume one by external id and session).

    Returns ``{"token", "participant", "resumed", "next"}``; ``next`` is the
    participant's state, as :func:`state` gives it.  The token is the
    participant's only credential; only its hash is stored.  A resume (the
    same recruiter id *and* the same recruiter session value as at the first
    enrolment, from another client) gets a token of its own, recorded in
    ``participant_tokens``: the earlier tokens keep working.  A known
    recruiter id with another session value, or none, gets 409 and no token
    (recorded in ``enrol_refusals`` for the admin pages): a recruiter id
    alone, which others can see, is no credential.

    A study with ``max_participants`` refuses a new participant once its
    places are taken (:func:`places_taken`) with 409 and ``full: true``
    (and ``redirect_url``, the study's ``full_redirect_url``): nothing is
    stored.  Sessions past ``session_timeout_min`` are marked ``timed_out``
    first, which frees their places.  A study with conditions assigns the
    least-filled one (:func:`assign_condition`).  ``pilot``: an admin's
    walk through the study, outside the cap and the balance; ``condition``
    chooses a pilot's condition (ignored for others).

    ``address`` is the client's; more than ``res.enrol_limit`` enrolments
    from one address within ``res.enrol_window_s`` are refused with 429
    (``enrol_limit`` 0: no limit).
    """
    fields = recruiter_fields(params or {}, study.session_param)
    token = secrets.token_urlsafe(TOKEN_BYTES)
    external = fields.get("external_id")
    session = fields.get("recruiter_session")
    limit = getattr(res, "enrol_limit", 0)
    for _ in range(_SEQ_RETRIES):
        refused = None
        try:
            with write_transaction(res.db) as conn:
                if limit and address is not None:
                    _count_enrolment(conn, address[:64], limit, res.enrol_window_s)
                row = (sql.BY_EXTERNAL.execute(conn, {"s": study.slug, "e": external}).fetchone()
                       if external else None)
                resumed = row is not None
                if resumed:
                    row_id, public_id, stored = row
                    now = sql.db_time(conn, _now(res))
                    if not _same_session(stored, session):
                        refused = _refusal(study, external)
                        _REFUSAL.execute(conn, {"p": row_id, "now": now, "r": refused[0],
                                                "s": session, "ua": (user_agent or "")[:256]})
                    else:
                        sql.ADD_TOKEN.execute(conn, {"p": row_id, "h": token_hash(token),
                                                     "now": now, "ua": (user_agent or "")[:256]})
                        sql.SEEN.execute(conn, {"id": row_id, "now": now})
                else:
                    new = _enrol_new(conn, res, study, token, fields, user_agent,
                                     pilot, condition)
                    full = new is None
                    if not full:
                        view, public_id, pid, ids, plan = new
                        _assign_first(conn, res, view, pid, ids, plan)
            if refused is not None:  # recorded (committed), and no token
                raise ProtocolError(409, refused[1])
            if not resumed and full:  # the time-outs are committed; nothing else stored
                raise ProtocolError(409, "this study is full: every place is taken",
                                    full=True, redirect_url=study.full_redirect_url or None)
            if resumed:
                return {"token": token, "participant": public_id, "resumed": True,
                        "next": state(res, study, token, image_url)}
            layout = plan_layout(ids, plan)  # after the commit: off the write lock
            res.layouts.put(pid, layout)
            # a new participant's state is known without reading it back
            p = SimpleNamespace(public_id=public_id, status=IN_PROGRESS, progress=0,
                                n_trials=len(layout.trials), completed_at=None,
                                demographics_done=not study.demographics,
                                condition=view.condition)
            return {"token": token, "participant": p.public_id, "resumed": False,
                    "next": _state(view, p, layout, image_url)}
        except (IntegrityError, res.db.engine.dialect.dbapi.IntegrityError):
            continue  # a concurrent enrolment took this seq (PostgreSQL): take the next
    raise ProtocolError(503, "could not enrol: too many concurrent enrolments, try again")


def _enrol_new(conn, res, study, token, fields, user_agent, pilot, condition):
    """A new participant in the enrolment's transaction: (their condition's
    view of the study, public id, row id, trial ids, plan), or None when the
    study is full (sessions past the time-out are marked first)."""
    now = _now(res)
    if (study.max_participants is not None or study.conditions) and \
            conn.dialect.name == "postgresql":
        # the count and the insert in one queue per study (SQLite's writers
        # queue on the write lock already).  The unique (study, seq) alone
        # keeps the count right too (a concurrent enrolment's insert fails and
        # recounts), but each collision costs one of the _SEQ_RETRIES
        _STUDY_LOCK.execute(conn, {"k": zlib.crc32(study.slug.encode())})
    if study.session_timeout_min is not None:
        sweep_timeouts(conn, study, now)
    if (not pilot and study.max_participants is not None
            and places_taken(conn, study) >= study.max_participants):
        return None
    seq = sql.NEXT_SEQ.execute(conn, {"s": study.slug}).fetchone()[0]
    view = study
    if study.conditions:
        view = study.for_condition(condition if pilot and condition
                                   else assign_condition(conn, study, seq))
    public_id = _public_id(study)
    pid, ids, plan = _insert_participant(
        conn, view, seq, public_id, token, fields, user_agent,
        getattr(res, "blinding_key", None), pilot=pilot, now=now,
        version=getattr(res, "versions", {}).get(study.slug, 1))
    return view, public_id, pid, ids, plan


def _asap(res, study):
    """The study's asap scheduler, or None (not an asap study)."""
    return getattr(res, "asap", {}).get(study.slug)


def _assign_first(conn, res, study, pid, ids, plan) -> None:
    """An asap study: the first trial's pair, assigned in the enrolment's transaction."""
    scheduler = _asap(res, study)
    if scheduler is not None and plan.trials and plan.trials[0].kind == PAIRWISE:
        plan.trials[0].items = pw.assign(conn, study, scheduler, pid, ids[0])


def _count_enrolment(conn, address: str, limit: int, window_s: float) -> None:
    """Refuse (429) the enrolment past ``limit`` from ``address`` in the window, or
    record it; in the enrolment's own write transaction, so concurrent ones
    from one address are counted one after the other."""
    now = utcnow()
    since = sql.db_time(conn, now - timedelta(seconds=window_s))
    sql.PRUNE_ENROLMENTS.execute(conn, {"a": address, "since": since})
    if sql.COUNT_ENROLMENTS.execute(conn, {"a": address}).fetchone()[0] >= limit:
        raise ProtocolError(429, f"too many enrolments from this address ({limit} per "
                                 f"{window_s / 60:g} minutes); try again later")
    sql.ADD_ENROLMENT.execute(conn, {"a": address, "now": sql.db_time(conn, now)})
    if secrets.randbelow(_PRUNE_ALL_ONE_IN) == 0:  # other addresses' old rows, now and then
        sql.PRUNE_ALL_ENROLMENTS.execute(conn, {"since": since})


_REFUSAL = sql.RawSql("INSERT INTO enrol_refusals (participant_id, at, reason, "
                      "recruiter_session, user_agent) VALUES (:p, :now, :r, :s, :ua)")
#: enrol_refusals.reason: another session value than the first enrolment's (or
#: none), and a second session under repeat_visits = "refuse"
OTHER_SESSION, SECOND_SESSION = "other-session", "second-session"


def _same_session(stored: str | None, given: str | None) -> bool:
    """Whether a resume brings the session value of the first enrolment (no
    value on either side never matches: a recruiter id alone is no credential)."""
    if not stored or not given:
        return False
    return hmac.compare_digest(stored.encode(), given.encode())


def _refusal(study: Study, external: str) -> tuple:
    """(reason, message) of an enrolment with a known recruiter id that gets no token."""
    param = external.split(":")[0]
    if study.repeat_visits == "refuse":
        return SECOND_SESSION, f"{param} has already taken part in this study"
    return OTHER_SESSION, ("you already started this study in another browser: carry on "
                           "there (this link's session is not the one that started it)")


#: characters of the random part of a public participant id (hex: 40 bits)
PUBLIC_ID_HEX = 10


def _public_id(study: Study) -> str:
    """A random public id: it says nothing about the order of enrolment (the
    sequence number, which the counterbalancing uses, stays in the database)."""
    return f"{study.slug}-{secrets.token_hex(PUBLIC_ID_HEX // 2)}"


def _insert_participant(conn, study, seq, public_id, token, fields, user_agent, key, *,
                        pilot=False, now=None, version=1):
    """``study``: the participant's condition's view, whose own sequence
    number (participants of that condition so far) counterbalances the plan."""
    if study.condition is not None:
        extra = {"pilot": pilot, "condition": study.condition, "study_version": version}
        plan_seq = _CONDITION_SEQ.execute(conn, {"s": study.slug,
                                                  "c": study.condition}).fetchone()[0]
    else:
        extra = {"pilot": pilot, "study_version": version}
        plan_seq = seq
    plan = plan_participant(study, plan_seq, key)
    now = sql.db_time(conn, now or utcnow())
    row = dict(study=study.slug, seq=seq, public_id=public_id,
               token_hash=token_hash(token), status=IN_PROGRESS, started_at=now,
               last_seen_at=now, demographics_done=not study.demographics, progress=0,
               n_trials=len(plan.trials), seed=plan.seed, latin_row=plan.latin_row,
               user_agent=(user_agent or "")[:256], flags="", excluded_reason="", **extra,
               **fields)
    # raw DB-API statements: this runs under the write lock, and SQLAlchemy's
    # per-row work on the ~100 trial and item rows was most of an enrolment
    pid = sql.insert_sql("participants", tuple(row), returning="id").execute(conn, row).fetchone()[0]
    sql.TRIAL.executemany(conn, [
        (pid, i, t.kind, t.number, t.identity, t.method, t.repeat_of, t.attention)
        for i, t in enumerate(plan.trials)])
    ids = [r[0] for r in sql.TRIAL_IDS.execute(conn, {"p": pid}).fetchall()]
    if len(ids) != len(plan.trials):
        raise RuntimeError(f"participant {pid}: {len(ids)} trial rows, {len(plan.trials)} planned")
    sql.ITEM.executemany(conn, [
        (tid, pos, img.image_id, img.identity, img.method)
        for tid, t in zip(ids, plan.trials) for pos, img in t.items])
    return pid, ids, plan


_STUDY_LOCK = sql.RawSql("SELECT pg_advisory_xact_lock(:k)")
_CONDITION_SEQ = sql.RawSql("SELECT count(*) FROM participants WHERE study = :s "
                            "AND condition = :c")
#: statuses that hold a place: finished, or in progress within the time-out
PLACE_STATUSES = (COMPLETED, EXCLUDED, IN_PROGRESS)
_PLACES = sql.RawSql("SELECT count(*) FROM participants WHERE study = :s AND pilot = :f "
                     "AND status IN (:a, :b, :c)")
_PLACES_BY_CONDITION = sql.RawSql(
    "SELECT condition, count(*) FROM participants WHERE study = :s AND pilot = :f "
    "AND status IN (:a, :b, :c) GROUP BY condition")
_TIME_OUT = sql.RawSql("UPDATE participants SET status = :t WHERE study = :s AND status = :i "
                       "AND last_seen_at < :cut")


def _place_params(study) -> dict:
    return {"s": study.slug, "f": False, "a": PLACE_STATUSES[0], "b": PLACE_STATUSES[1],
            "c": PLACE_STATUSES[2]}


def places_taken(conn, study: Study) -> int:
    """Places taken (pilots aside): completed and excluded participants (they
    finished), and those in progress (:func:`sweep_timeouts` first frees the
    ones past the time-out)."""
    return _PLACES.execute(conn, _place_params(study)).fetchone()[0]


_PLACES_HELD = sql.RawSql(
    "SELECT count(*) FROM participants WHERE study = :s AND pilot = :f AND "
    "(status IN (:a, :b) OR (status = :c AND last_seen_at >= :cut))")


def is_full(res, study: Study) -> bool:
    """Whether every place of a capped study is taken (a read: sessions past
    the time-out are not counted, as :func:`enrol` would mark them)."""
    if study.max_participants is None:
        return False
    cut = (_now(res) - timedelta(minutes=study.session_timeout_min)
           if study.session_timeout_min is not None else datetime(1970, 1, 1))
    with read_transaction(res.db) as conn:
        held = _PLACES_HELD.execute(conn, _place_params(study) | {
            "cut": sql.db_time(conn, cut)}).fetchone()[0]
    return held >= study.max_participants


def sweep_timeouts(conn, study: Study, now: datetime) -> int:
    """Mark ``timed_out`` the sessions in progress whose last answer is older
    than ``session_timeout_min``; how many (none without a time-out)."""
    if study.session_timeout_min is None:
        return 0
    cut = now - timedelta(minutes=study.session_timeout_min)
    return _TIME_OUT.execute(conn, {"t": TIMED_OUT, "s": study.slug, "i": IN_PROGRESS,
                                    "cut": sql.db_time(conn, cut)}).rowcount


def condition_counts(conn, study: Study) -> dict:
    """condition name -> places it holds (as :func:`places_taken` counts them)."""
    counts = dict(_PLACES_BY_CONDITION.execute(conn, _place_params(study)).fetchall())
    return {name: counts.get(name, 0) for name in study.condition_names}


def assign_condition(conn, study: Study, seq: int) -> str:
    """The condition of the participant ``seq``: the one holding the fewest
    places (completed, excluded, in progress; pilots aside), ties broken by
    a draw seeded with the study's seed and ``seq`` (the same database
    state and seed give the same assignment)."""
    counts = condition_counts(conn, study)
    least = min(counts.values())
    tied = [name for name in study.condition_names if counts[name] == least]
    return tied[random.Random(f"{study.seed}:{seq}").randrange(len(tied))]


def _expired(res, study: Study, p) -> bool:
    """Whether the session in progress went without an answer past the time-out."""
    if study.session_timeout_min is None or p.status != IN_PROGRESS:
        return False
    seen = p.last_seen_at
    if isinstance(seen, str):
        seen = datetime.fromisoformat(seen)
    return _now(res) - seen > timedelta(minutes=study.session_timeout_min)


def _view(res, study: Study, p) -> Study:
    """The participant's condition's view of the study, after marking a
    session past its time-out as ``timed_out`` (in ``p``; the row follows at
    the next :func:`sweep_timeouts`)."""
    if _expired(res, study, p):
        p.status = TIMED_OUT
    return study.for_condition(getattr(p, "condition", None))


# --------------------------------------------------------------------- state
def _participant(conn, study: Study, token: str | None, *, lock=False):
    if not token:
        raise ProtocolError(401, "no participant token: start the study from its first page")
    pg_lock = lock and conn.dialect.name != "sqlite"
    query = sql.PARTICIPANT_LOCK if pg_lock else sql.PARTICIPANT
    hashed = token_hash(token)
    row = query.execute(conn, {"h": hashed}).fetchone()
    if row is None:  # a token of a resume from another client
        query = sql.PARTICIPANT_BY_TOKEN_LOCK if pg_lock else sql.PARTICIPANT_BY_TOKEN
        row = query.execute(conn, {"h": hashed}).fetchone()
    if row is None:
        raise ProtocolError(401, "unknown participant token")
    p = SimpleNamespace(**dict(zip(sql.PARTICIPANT_COLUMNS, row)))
    if p.study != study.slug:
        exc = ProtocolError(403, f"this participant token belongs to another study, "
                                 f"not {study.slug!r}")
        exc.participant_id = p.id
        raise exc
    if isinstance(p.completed_at, str):
        p.completed_at = datetime.fromisoformat(p.completed_at)
    if isinstance(p.refusals_since, str):
        p.refusals_since = datetime.fromisoformat(p.refusals_since)
    p.demographics_done = bool(p.demographics_done)
    return p


def _phase(p, trial=None) -> str:
    if p.status == WITHDRAWN:
        return "withdrawn"
    if p.status == TIMED_OUT:
        return "timed_out"
    if p.status in (COMPLETED, EXCLUDED):
        return "done"
    if not p.demographics_done:
        return "demographics"
    if trial is None:
        return "done"
    return {PRACTICE: "practice", RANKING: "ranking", REPEAT: "ranking", LIKERT: "likert",
            PAIRWISE: "pairwise"}[trial.kind]


def state(res, study: Study, token: str | None, image_url=None) -> dict:
    """Where the participant stands, and the current trial's layout (no methods)."""
    with read_transaction(res.db) as conn:
        p = _participant(conn, study, token)
        layout = res.layouts.get(conn, p.id)
        if (p.progress < len(layout.trials) and layout.trials[p.progress].kind == PAIRWISE
                and not layout.trials[p.progress].images):
            # an asap pair another server process assigned: read it
            from .layout import load_layout
            layout = load_layout(conn, p.id)
            res.layouts.put(p.id, layout)
    return _state(_view(res, study, p), p, layout, image_url)


def _state(study, p, layout: Layout, image_url=None) -> dict:
    """``image_url``: participant public id (and the study's view, for a
    participant of a condition) -> (image id -> URL); None: the ids."""
    if image_url is None:
        image_url = lambda image_id: image_id  # noqa: E731
    elif study.condition is not None:
        image_url = image_url(p.public_id, study)
    else:
        image_url = image_url(p.public_id)
    current = None
    if p.status == IN_PROGRESS and p.progress < len(layout.trials):
        current = layout.trials[p.progress]
    phase = _phase(p, current)
    out = {"participant": p.public_id, "phase": phase, "status": p.status,
           "answered": p.progress, "total": p.n_trials}
    if phase in ("practice", "ranking", "likert", "pairwise"):
        kind = "likert" if current.kind == LIKERT else (
            "practice" if current.kind == PRACTICE else
            "pairwise" if current.kind == PAIRWISE else "ranking")
        trial = {"id": current.id, "kind": kind,
                 "items": [{"position": pos, "url": image_url(i)}
                           for pos, i in enumerate(current.images, start=1)],
                 "part": current.part, "number": current.number, "of": current.of}
        if current.kind == LIKERT:
            trial["statements"] = [{"id": s, "text": t} for s, t in study.statements]
            trial["scale"] = {"points": study.scale.points, "labels": study.scale.point_labels}
            if current.attention:
                trial["statements"].append({"id": ATTENTION_STATEMENT,
                                            "text": study.attention.instructed_text})
        else:
            trial["reference"] = ({"url": image_url(current.reference)}
                                  if current.reference else None)
        if current.kind == PAIRWISE:
            trial["no_difference"] = study.pairwise.no_difference
        out["trial"] = trial
        nxt = layout.trials[p.progress + 1] if p.progress + 1 < len(layout.trials) else None
        out["next_images"] = ([image_url(i) for i in ((nxt.reference,) if nxt.reference else ())
                               + nxt.images] if nxt else [])
    elif phase == "done":
        out["completed_at"] = p.completed_at.isoformat() + "Z" if p.completed_at else None
    return out


# ---------------------------------------------------------------- answering
def _check_int(payload, key, lo, hi):
    value = payload.get(key)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(400, f"field {key!r} must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise ProtocolError(422, f"field {key!r} must be in {lo}..{hi}, got {value}")
    return value


def parse_answer(payload) -> dict:
    """Check the shape of an answer body (before touching the database)."""
    if not isinstance(payload, dict):
        raise ProtocolError(400, "the body must be a JSON object")
    missing = [k for k in ("trial_id", "submission_id", "rt_ms") if k not in payload]
    if missing:
        raise ProtocolError(400, f"missing field(s): {', '.join(missing)}")
    unknown = sorted(set(payload) - {"trial_id", "submission_id", "rt_ms", "ranks", "scores",
                                     "chosen"})
    if unknown:
        raise ProtocolError(400, f"unknown field(s): {', '.join(unknown)}")
    # no row id is larger (an INTEGER column): a larger one never reaches the database
    trial_id = _check_int(payload, "trial_id", 1, TRIAL_ID_MAX)
    sub = payload["submission_id"]
    if not isinstance(sub, str) or not SUBMISSION_RE.fullmatch(sub):
        raise ProtocolError(400, f"submission_id must be 8-{SUBMISSION_ID_MAX} characters "
                                 "of letters, digits, - or _")
    rt = _check_int(payload, "rt_ms", 0, MAX_RT_MS)
    ranks, scores, chosen = payload.get("ranks"), payload.get("scores"), payload.get("chosen")
    if sum(v is not None for v in (ranks, scores, chosen)) != 1:
        raise ProtocolError(400, "give either 'ranks' (ranking trial), 'scores' (Likert page) "
                                 "or 'chosen' (pairwise trial)")
    if chosen is not None:
        if isinstance(chosen, bool) or not isinstance(chosen, int):
            raise ProtocolError(400, f"'chosen' must be an integer (1 left, 2 right, "
                                     f"0 no difference), got {chosen!r}")
    elif ranks is not None:
        if not isinstance(ranks, list) or not all(
                isinstance(r, int) and not isinstance(r, bool) for r in ranks):
            raise ProtocolError(400, f"'ranks' must be a list of integers, got {ranks!r}")
    else:
        if not isinstance(scores, dict) or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in scores.values()):
            raise ProtocolError(400, f"'scores' must map statement ids to integers, got {scores!r}")
    return {"trial_id": trial_id, "submission_id": sub, "rt_ms": rt,
            "ranks": ranks, "scores": scores, "chosen": chosen}


def _validate_values(study, trial, n_items, ans):
    if trial.kind == PAIRWISE:
        if ans["chosen"] is None:
            raise ProtocolError(422, f"trial {trial.id} is a pairwise trial: send 'chosen'")
        allowed = (pw.LEFT, pw.RIGHT) + ((pw.NO_DIFFERENCE,) if study.pairwise.no_difference
                                         else ())
        if ans["chosen"] not in allowed:
            raise ProtocolError(422, f"'chosen' must be one of {list(allowed)} (1 left, 2 right"
                                     + (", 0 no difference" if study.pairwise.no_difference
                                        else "; this study has no 'no difference' answer")
                                     + f"), got {ans['chosen']}")
        return {"chosen": ans["chosen"]}
    if ans["chosen"] is not None:
        raise ProtocolError(422, f"trial {trial.id} is not a pairwise trial: 'chosen' is "
                                 "for pairwise trials")
    if trial.kind in RANKING_KINDS:
        if ans["ranks"] is None:
            raise ProtocolError(422, f"trial {trial.id} is a ranking trial: send 'ranks'")
        ranks = ans["ranks"]
        if sorted(ranks) != list(range(1, n_items + 1)):
            raise ProtocolError(422, f"ranks must be a permutation of 1..{n_items} "
                                     f"(rank of positions 1..{n_items}), got {ranks}")
        return {pos: r for pos, r in enumerate(ranks, start=1)}
    if ans["scores"] is None:
        raise ProtocolError(422, f"trial {trial.id} is a Likert page: send 'scores'")
    expected = set(study.statement_ids) | ({ATTENTION_STATEMENT} if trial.attention else set())
    got = set(ans["scores"])
    if got != expected:
        raise ProtocolError(422, f"scores must answer exactly {', '.join(sorted(expected))}; "
                                 f"missing {sorted(expected - got)}, unknown {sorted(got - expected)}")
    lo, hi = study.scale.min, study.scale.max
    for sid, v in ans["scores"].items():
        if not lo <= v <= hi:
            raise ProtocolError(422, f"score of {sid!r} must be in {lo}..{hi} (the study's "
                                     f"{study.scale.points}-point scale), got {v}")
    return dict(ans["scores"])


def submit(res, study: Study, token: str | None, payload, image_url=None) -> dict:
    """Store one answer.

    Returns ``{"status": "stored"|"duplicate", "trial_id", "completed", "next"}``
    where ``next`` is the participant's state after this answer.  A retry
    (the same ``submission_id`` as the stored answer of that trial) is
    acknowledged as a duplicate without a new row; any other second answer
    to an answered trial is refused with 409, whatever its values, and the
    first answer is kept.  Refusals (409, 404, 403) count towards the
    participant's limit (:func:`check_refusals`).
    """
    ans = parse_answer(payload)
    cache = res.layouts
    try:
        try:
            with write_transaction(res.db) as conn:
                result, p, layout = _submit(conn, study, token, ans, cache, res)
            if result["status"] == "stored" and study.pairwise is not None:
                cache.put(p.id, layout)  # with the next asap pair, once committed
                if _asap(res, study) is not None:
                    _asap(res, study).notify()
        except (IntegrityError, res.db.engine.dialect.dbapi.IntegrityError):
            # a concurrent copy of this submission won the race (or the
            # submission id is taken): answer as for a retry
            with read_transaction(res.db) as conn:
                p = _participant(conn, study, token)
                try:
                    layout = cache.get(conn, p.id)
                    trial = _trial_of(layout, ans["trial_id"])
                    result = _already_answered(conn, p, trial, ans)
                except ProtocolError as exc:
                    exc.participant_id = p.id
                    raise
    except ProtocolError as exc:
        count_refusal(res, exc)
        raise
    result["next"] = _state(study.for_condition(p.condition), p, layout, image_url)
    return result


def _trial_of(layout: Layout, trial_id):
    """The caller's trial ``trial_id``; 404 for any other, another
    participant's or none (the same reply: existence is not told)."""
    trial = layout.by_id.get(trial_id)
    if trial is None:
        raise ProtocolError(404, f"unknown trial id {trial_id} (not one of this participant's)")
    return trial


_ANSWER_OF = sql.RawSql("SELECT submission_id FROM answers WHERE trial_id = :t")


def _already_answered(conn, p, trial, ans):
    """The reply to an answer for a trial already answered, or a submission
    id already used: a duplicate only for the stored answer's own submission
    id; the values are never compared (they would tell the stored ones)."""
    row = _ANSWER_OF.execute(conn, {"t": trial.id}).fetchone()
    if row is not None and hmac.compare_digest(row[0].encode(), ans["submission_id"].encode()):
        return {"status": "duplicate", "trial_id": trial.id,
                "completed": p.status in (COMPLETED, EXCLUDED)}
    if row is None:
        raise ProtocolError(409, f"submission id {ans['submission_id']!r} was already used; "
                                 "give each answer a new one")
    raise ProtocolError(409, f"trial {trial.id} was already answered; the first answer is kept")


def check_refusals(p) -> None:
    """429 once the participant had :data:`REFUSAL_LIMIT` refused requests
    (409, 404, 403) within :data:`REFUSAL_WINDOW_S`: a token probing trial
    ids or answers gets no further (a person with two tabs gets a few)."""
    if p.refusals >= REFUSAL_LIMIT and p.refusals_since is not None and (
            utcnow() - p.refusals_since).total_seconds() < REFUSAL_WINDOW_S:
        exc = ProtocolError(429, f"too many refused requests from this participant "
                                 f"({REFUSAL_LIMIT} in {REFUSAL_WINDOW_S // 60} minutes); "
                                 "wait a few minutes and reload the page")
        raise exc


_COUNT_REFUSAL = sql.RawSql(
    "UPDATE participants SET "
    "refusals = CASE WHEN refusals_since IS NULL OR refusals_since < :since THEN 1 "
    "ELSE refusals + 1 END, "
    "refusals_since = CASE WHEN refusals_since IS NULL OR refusals_since < :since THEN :now "
    "ELSE refusals_since END WHERE id = :id")


def count_refusal(res, exc: ProtocolError) -> None:
    """Count a refused request (409, 404, 403) of a known participant, in a
    transaction of its own (the refused one was rolled back)."""
    if exc.participant_id is None or exc.status not in (403, 404, 409):
        return
    now = utcnow()
    with write_transaction(res.db) as conn:
        _COUNT_REFUSAL.execute(conn, {
            "since": sql.db_time(conn, now - timedelta(seconds=REFUSAL_WINDOW_S)),
            "now": sql.db_time(conn, now), "id": exc.participant_id})


def _submit(conn, study, token, ans, cache, res=None):
    p = _participant(conn, study, token, lock=True)
    _view(res, study, p)  # a session past its time-out takes no more answers
    try:
        check_refusals(p)
        layout = cache.get(conn, p.id)
        trial = _trial_of(layout, ans["trial_id"])
        if trial.idx < p.progress:
            return _already_answered(conn, p, trial, ans), p, layout
        if p.status != IN_PROGRESS:
            raise ProtocolError(409, f"participant {p.public_id} has status {p.status}; "
                                     "no more answers are taken")
        if not p.demographics_done:
            raise ProtocolError(409, "the demographics page comes first")
        if trial.idx != p.progress:
            current = layout.trials[p.progress].id
            raise ProtocolError(409, f"trial {trial.id} is not the current trial "
                                     f"(answer trial {current} first)", current_trial=current)
    except ProtocolError as exc:
        exc.participant_id = p.id
        raise
    values = _validate_values(study, trial, len(trial.images), ans)
    now = _now(res)
    answer_id = sql.ANSWER.execute(conn, {"t": trial.id, "p": p.id, "s": ans["submission_id"],
                                           "rt": ans["rt_ms"],
                                           "now": sql.db_time(conn, now)}).fetchone()[0]
    if trial.kind == PAIRWISE:
        pw.VALUE.execute(conn, {"a": answer_id, "v": values["chosen"]})
    else:
        (sql.RANK if trial.kind in RANKING_KINDS else sql.LIKERT).executemany(
            conn, [{"a": answer_id, "k": k, "v": v} for k, v in values.items()])
    done = p.progress + 1 == p.n_trials
    if done:
        changes = _finish(conn, study, p)
        moved = sql.COMPLETE.execute(conn, dict(
            changes, new=p.progress + 1, now=sql.db_time(conn, now), id=p.id,
            old=p.progress)).rowcount
        p.status, p.completed_at = changes["status"], now
    else:
        moved = sql.PROGRESS.execute(conn, {"new": p.progress + 1, "now": sql.db_time(conn, now),
                                             "id": p.id, "old": p.progress}).rowcount
    if moved != 1:
        raise IntegrityError("progress moved concurrently", None, None)
    p.progress += 1
    scheduler = _asap(res, study)
    if scheduler is not None and p.progress < len(layout.trials):
        nxt = layout.trials[p.progress]
        if nxt.kind == PAIRWISE and not nxt.images:
            layout = pw.fill_layout(layout, nxt, pw.assign(conn, study, scheduler, p.id, nxt.id))
    return {"status": "stored", "trial_id": trial.id, "completed": done}, p, layout


def _finish(conn, study, p) -> dict:
    """Quality checks and exclusion rules once the last answer is in: the
    columns of :data:`sql.COMPLETE`."""
    rank_rows = sql.FINISH_RANKS.execute(conn, {"p": p.id, "k1": RANKING,
                                                 "k2": REPEAT}).fetchall()
    rts = {idx: rt for idx, kind, _, rt, _, _ in rank_rows if kind == RANKING}
    by_idx: dict = {}
    repeat_of = None
    for idx, kind, of, _, method, rank in rank_rows:
        by_idx.setdefault(idx, {})[method] = rank
        if kind == REPEAT:
            repeat_idx, repeat_of = idx, of
    first = by_idx.get(repeat_of) if repeat_of is not None else None
    second = by_idx.get(repeat_idx) if repeat_of is not None else None
    lik = sql.FINISH_LIKERT.execute(conn, {"p": p.id}).fetchall()
    scores = [s for st, s in lik if st != ATTENTION_STATEMENT]
    att = [s for st, s in lik if st == ATTENTION_STATEMENT]
    q = assess(study, ranking_rts=list(rts.values()), likert_scores=scores,
               attention_answer=att[0] if att else None,
               first_ranks=first, repeat_ranks=second)
    return dict(status=EXCLUDED if q.excluded else COMPLETED, code=new_code(study),
                attention=q.attention_passed, tau=q.retest_tau, flags=",".join(q.flags),
                reason="; ".join(q.excluded))


# ------------------------------------------------------------ other steps
def demographics(res, study: Study, token: str | None, payload) -> dict:
    """Store the optional age and gender (both may be null: the participant skipped)."""
    if not isinstance(payload, dict):
        raise ProtocolError(400, "the body must be a JSON object")
    unknown = sorted(set(payload) - {"age", "gender"})
    if unknown:
        raise ProtocolError(400, f"unknown field(s): {', '.join(unknown)}")
    age, gender = payload.get("age"), payload.get("gender")
    if age is not None:
        if isinstance(age, bool) or not isinstance(age, int):
            raise ProtocolError(400, f"'age' must be an integer or null, got {age!r}")
        if not AGE_MIN <= age <= AGE_MAX:
            raise ProtocolError(422, f"'age' must be in {AGE_MIN}..{AGE_MAX}, got {age}")
    if gender is not None and gender not in GENDERS:
        raise ProtocolError(422, f"'gender' must be one of {', '.join(GENDERS)} or null, "
                                 f"got {gender!r}")
    try:
        with write_transaction(res.db) as conn:
            p = _participant(conn, study, token, lock=True)
            _view(res, study, p)  # a session past its time-out takes no more answers
            try:
                check_refusals(p)
                # a second answer is refused whatever its values: comparing them
                # with the stored ones would let a token read the stored ones back
                if p.demographics_done:
                    raise ProtocolError(409, "demographics were already answered; the first "
                                             "answer is kept")
                if p.status != IN_PROGRESS:
                    raise ProtocolError(409, f"participant has status {p.status}")
            except ProtocolError as exc:
                exc.participant_id = p.id
                raise
            sql.DEMOGRAPHICS.execute(conn, {"age": age, "gender": gender, "done": True,
                                             "now": sql.db_time(conn, _now(res)), "id": p.id})
    except ProtocolError as exc:
        count_refusal(res, exc)
        raise
    return {"status": "stored"}


def withdraw(res, study: Study, token: str | None) -> dict:
    with write_transaction(res.db) as conn:
        p = _participant(conn, study, token, lock=True)
        if p.status == WITHDRAWN:
            return {"status": "duplicate"}
        if p.status != IN_PROGRESS:
            raise ProtocolError(409, f"participant has status {p.status} and cannot withdraw")
        conn.execute(update(participants).where(participants.c.id == p.id)
                     .values(status=WITHDRAWN, last_seen_at=utcnow()))
    return {"status": "withdrawn"}


def completion(res, study: Study, token: str | None) -> dict:
    """The completion code and redirect, only once every answer is stored."""
    with read_transaction(res.db) as conn:
        p = _participant(conn, study, token)
    if p.status not in (COMPLETED, EXCLUDED):
        raise ProtocolError(409, f"the study is not finished: {p.progress} of {p.n_trials} "
                                 "pages answered")
    redirect = study.redirect_url.replace("{code}", p.completion_code or "") or None
    return {"participant": p.public_id, "code": p.completion_code, "redirect_url": redirect}
