"""The participant protocol on the database, independent of HTTP.

Every function takes an engine and a :class:`~study_app.study.Study`; errors
a client can cause raise :class:`ProtocolError` with an HTTP status and a
message naming the problem, after rolling back (no stored data changes).
Each answer is committed in its own short transaction before it is
acknowledged.
"""
from __future__ import annotations

import hashlib
import re
import secrets
from datetime import datetime, timezone

from sqlalchemy import and_, func, insert, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError

from .constants import (AGE_MAX, AGE_MIN, ATTENTION_STATEMENT, CODE_ALPHABET, CODE_LENGTH,
                        COMPLETED, EXCLUDED, EXTERNAL_ID_PARAMS, GENDERS, IN_PROGRESS,
                        LIKERT, LIKERT_MAX, LIKERT_MIN, MAX_PARAM_LENGTH, MAX_RT_MS,
                        PRACTICE, RANKING, RECRUITER_PARAMS, REPEAT, SUBMISSION_ID_MAX,
                        TOKEN_BYTES, WITHDRAWN)
from .db import read_transaction, write_transaction
from .design import plan_participant
from .models import answers, likert_values, participants, rank_values, trial_items, trials
from .quality import assess
from .study import Study

SUBMISSION_RE = re.compile(r"^[A-Za-z0-9_-]{8,%d}$" % SUBMISSION_ID_MAX)
RANKING_KINDS = (PRACTICE, RANKING, REPEAT)
_SEQ_RETRIES = 20


class ProtocolError(Exception):
    """A request the protocol refuses: ``status`` is the HTTP status."""

    def __init__(self, status: int, message: str, **extra):
        super().__init__(message)
        self.status = status
        self.message = message
        self.extra = extra


def utcnow() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_code(study: Study) -> str:
    if study.completion_code:
        return study.completion_code
    return "".join(secrets.choice(CODE_ALPHABET) for _ in range(CODE_LENGTH))


def recruiter_fields(params) -> dict:
    """Participant columns from recruiter query parameters (Prolific, MTurk)."""
    out = {}
    for param, column in RECRUITER_PARAMS.items():
        value = (params.get(param) or "").strip()
        if value:
            if len(value) > MAX_PARAM_LENGTH or not value.isprintable():
                raise ProtocolError(400, f"query parameter {param} is too long or not printable")
            out[column] = value
    for param in EXTERNAL_ID_PARAMS:
        column = RECRUITER_PARAMS[param]
        if column in out:
            out["external_id"] = f"{param}:{out[column]}"
            break
    return out


# --------------------------------------------------------------------- enrol
def enrol(engine: Engine, study: Study, params=None, user_agent: str = "") -> dict:
    """Create a participant who consented (or resume one by external id).

    Returns ``{"token", "participant", "resumed"}``.  The token is the
    participant's only credential; only its hash is stored.
    """
    fields = recruiter_fields(params or {})
    token = secrets.token_urlsafe(TOKEN_BYTES)
    external = fields.get("external_id")
    for _ in range(_SEQ_RETRIES):
        try:
            with write_transaction(engine) as conn:
                if external:
                    row = conn.execute(select(participants.c.id, participants.c.public_id)
                                       .where(participants.c.study == study.slug,
                                              participants.c.external_id == external)).first()
                    if row is not None:
                        if study.repeat_visits == "refuse":
                            raise ProtocolError(409, f"{external.split(':')[0]} "
                                                     "has already taken part in this study")
                        # a second visit resumes: the new token replaces the old one
                        conn.execute(update(participants).where(participants.c.id == row.id)
                                     .values(token_hash=token_hash(token), last_seen_at=utcnow()))
                        return {"token": token, "participant": row.public_id, "resumed": True}
                seq = conn.execute(select(func.coalesce(func.max(participants.c.seq) + 1, 0))
                                   .where(participants.c.study == study.slug)).scalar_one()
                _insert_participant(conn, study, seq, token, fields, user_agent)
                return {"token": token, "participant": _public_id(study, seq), "resumed": False}
        except IntegrityError:
            continue  # a concurrent enrolment took this seq (PostgreSQL): take the next
    raise ProtocolError(503, "could not enrol: too many concurrent enrolments, try again")


def _public_id(study: Study, seq: int) -> str:
    return f"{study.slug}-{seq + 1:04d}"


def _insert_participant(conn, study, seq, token, fields, user_agent):
    plan = plan_participant(study, seq)
    now = utcnow()
    pid = conn.execute(insert(participants).returning(participants.c.id).values(
        study=study.slug, seq=seq, public_id=_public_id(study, seq),
        token_hash=token_hash(token), status=IN_PROGRESS, started_at=now, last_seen_at=now,
        demographics_done=not study.demographics, progress=0, n_trials=len(plan.trials),
        seed=plan.seed, latin_row=plan.latin_row, user_agent=(user_agent or "")[:256],
        flags="", excluded_reason="", **fields)).scalar_one()
    rows = [dict(participant_id=pid, idx=i, kind=t.kind, number=t.number, identity=t.identity,
                 method=t.method, repeat_of=t.repeat_of, attention=t.attention)
            for i, t in enumerate(plan.trials)]
    ids = conn.execute(insert(trials).returning(trials.c.id, sort_by_parameter_order=True),
                       rows).scalars().all()
    items = [dict(trial_id=tid, position=pos, image_id=img.image_id, identity=img.identity,
                  method=img.method)
             for tid, t in zip(ids, plan.trials) for pos, img in t.items]
    conn.execute(insert(trial_items), items)
    return pid


# --------------------------------------------------------------------- state
def _participant(conn, study: Study, token: str | None, *, lock=False):
    if not token:
        raise ProtocolError(401, "no participant token: start the study from its first page")
    query = select(participants).where(participants.c.token_hash == token_hash(token))
    if lock:
        query = query.with_for_update()
    row = conn.execute(query).first()
    if row is None:
        raise ProtocolError(401, "unknown participant token")
    if row.study != study.slug:
        raise ProtocolError(403, f"this participant token belongs to another study, "
                                 f"not {study.slug!r}")
    return row


def _phase(study: Study, p, trial=None) -> str:
    if p.status == WITHDRAWN:
        return "withdrawn"
    if p.status in (COMPLETED, EXCLUDED):
        return "done"
    if not p.demographics_done:
        return "demographics"
    if trial is None:
        return "done"
    return {PRACTICE: "practice", RANKING: "ranking", REPEAT: "ranking", LIKERT: "likert"}[trial.kind]


def state(engine: Engine, study: Study, token: str | None, image_url=None) -> dict:
    """Where the participant stands, and the current trial's layout (no methods)."""
    with read_transaction(engine) as conn:
        p = _participant(conn, study, token)
        return _state(conn, study, p, image_url)


def _state(conn, study, p, image_url=None) -> dict:
    image_url = image_url or (lambda image_id: image_id)
    rows = conn.execute(select(trials.c.id, trials.c.idx, trials.c.kind, trials.c.attention)
                        .where(trials.c.participant_id == p.id,
                               trials.c.idx.between(p.progress, p.progress + 1))
                        .order_by(trials.c.idx)).all()
    current = rows[0] if rows and rows[0].idx == p.progress else None
    if p.status != IN_PROGRESS:
        current = None
    phase = _phase(study, p, current)
    out = {"participant": p.public_id, "phase": phase, "status": p.status,
           "answered": p.progress, "total": p.n_trials}
    if phase in ("practice", "ranking", "likert"):
        ids = [current.id] + ([rows[1].id] if len(rows) > 1 else [])
        items = conn.execute(select(trial_items.c.trial_id, trial_items.c.position,
                                    trial_items.c.image_id)
                             .where(trial_items.c.trial_id.in_(ids))
                             .order_by(trial_items.c.trial_id, trial_items.c.position)).all()
        mine = [i for i in items if i.trial_id == current.id]
        trial = {"id": current.id, "kind": "likert" if current.kind == LIKERT else (
                     "practice" if current.kind == PRACTICE else "ranking"),
                 "items": [{"position": i.position, "url": image_url(i.image_id)}
                           for i in mine if i.position > 0]}
        counts = _part_counts(conn, p, current.idx)
        trial.update(counts)
        if current.kind == LIKERT:
            trial["statements"] = [{"id": s, "text": text} for s, text in study.statements]
            if current.attention:
                trial["statements"].append({"id": ATTENTION_STATEMENT,
                                            "text": study.attention.instructed_text})
        else:
            ref = [i for i in mine if i.position == 0]
            trial["reference"] = {"url": image_url(ref[0].image_id)} if ref else None
        out["trial"] = trial
        out["next_images"] = [image_url(i.image_id) for i in items if i.trial_id != current.id]
    elif phase == "done":
        out["completed_at"] = p.completed_at.isoformat() + "Z" if p.completed_at else None
    return out


def _part_counts(conn, p, idx) -> dict:
    """The page's number within its part (1-based) and the part's length."""
    rows = conn.execute(select(trials.c.kind, func.count(), func.min(trials.c.idx))
                        .where(trials.c.participant_id == p.id).group_by(trials.c.kind)).all()
    by_kind = {r[0]: (r[1], r[2]) for r in rows}
    part1 = [k for k in (RANKING, REPEAT) if k in by_kind]
    n1 = sum(by_kind[k][0] for k in part1)
    start1 = min((by_kind[k][1] for k in part1), default=0)
    if LIKERT in by_kind and idx >= by_kind[LIKERT][1]:
        return {"part": 2, "number": idx - by_kind[LIKERT][1] + 1, "of": by_kind[LIKERT][0]}
    if PRACTICE in by_kind and idx < start1:
        return {"part": 0, "number": 1, "of": by_kind[PRACTICE][0]}
    return {"part": 1, "number": idx - start1 + 1, "of": n1}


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
    unknown = sorted(set(payload) - {"trial_id", "submission_id", "rt_ms", "ranks", "scores"})
    if unknown:
        raise ProtocolError(400, f"unknown field(s): {', '.join(unknown)}")
    trial_id = _check_int(payload, "trial_id", 1, 2**62)
    sub = payload["submission_id"]
    if not isinstance(sub, str) or not SUBMISSION_RE.match(sub):
        raise ProtocolError(400, f"submission_id must be 8-{SUBMISSION_ID_MAX} characters "
                                 "of letters, digits, - or _")
    rt = _check_int(payload, "rt_ms", 0, MAX_RT_MS)
    ranks, scores = payload.get("ranks"), payload.get("scores")
    if (ranks is None) == (scores is None):
        raise ProtocolError(400, "give either 'ranks' (ranking trial) or 'scores' (Likert page)")
    if ranks is not None:
        if not isinstance(ranks, list) or not all(
                isinstance(r, int) and not isinstance(r, bool) for r in ranks):
            raise ProtocolError(400, f"'ranks' must be a list of integers, got {ranks!r}")
    else:
        if not isinstance(scores, dict) or not all(
                isinstance(v, int) and not isinstance(v, bool) for v in scores.values()):
            raise ProtocolError(400, f"'scores' must map statement ids to integers, got {scores!r}")
    return {"trial_id": trial_id, "submission_id": sub, "rt_ms": rt,
            "ranks": ranks, "scores": scores}


def _validate_values(study, trial, n_items, ans):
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
    for sid, v in ans["scores"].items():
        if not LIKERT_MIN <= v <= LIKERT_MAX:
            raise ProtocolError(422, f"score of {sid!r} must be in {LIKERT_MIN}..{LIKERT_MAX}, got {v}")
    return dict(ans["scores"])


def _stored_values(conn, trial, answer_id):
    if trial.kind in RANKING_KINDS:
        rows = conn.execute(select(rank_values.c.position, rank_values.c.rank)
                            .where(rank_values.c.answer_id == answer_id)).all()
    else:
        rows = conn.execute(select(likert_values.c.statement, likert_values.c.score)
                            .where(likert_values.c.answer_id == answer_id)).all()
    return {k: v for k, v in rows}


def submit(engine: Engine, study: Study, token: str | None, payload) -> dict:
    """Store one answer.  Returns ``{"status": "stored"|"duplicate", "completed": bool}``.

    A retry of an answer already stored (same values) is acknowledged as a
    duplicate without a new row; a different answer to an answered trial is
    refused with 409 and the first answer is kept.
    """
    ans = parse_answer(payload)
    try:
        with write_transaction(engine) as conn:
            return _submit(conn, study, token, ans)
    except IntegrityError:
        # a concurrent copy of this submission won the race: answer as for a retry
        with read_transaction(engine) as conn:
            p = _participant(conn, study, token)
            trial = _trial_of(conn, p, ans["trial_id"])
            return _already_answered(conn, study, p, trial, ans)


def _trial_of(conn, p, trial_id):
    trial = conn.execute(select(trials).where(trials.c.id == trial_id)).first()
    if trial is None:
        raise ProtocolError(404, f"unknown trial id {trial_id}")
    if trial.participant_id != p.id:
        raise ProtocolError(403, f"trial {trial_id} belongs to another participant")
    return trial


def _already_answered(conn, study, p, trial, ans):
    existing = conn.execute(select(answers.c.id, answers.c.submission_id)
                            .where(answers.c.trial_id == trial.id)).first()
    if existing is None:
        raise ProtocolError(409, f"submission id {ans['submission_id']!r} was already used "
                                 "for another trial")
    n_items = len(ans["ranks"]) if ans["ranks"] is not None else 0
    try:
        values = _validate_values(study, trial, n_items, ans)
    except ProtocolError:
        values = None
    if values is not None and values == _stored_values(conn, trial, existing.id):
        return {"status": "duplicate", "trial_id": trial.id,
                "completed": p.status in (COMPLETED, EXCLUDED)}
    raise ProtocolError(409, f"trial {trial.id} was already answered; the first answer is kept")


def _submit(conn, study, token, ans):
    p = _participant(conn, study, token, lock=True)
    trial = _trial_of(conn, p, ans["trial_id"])
    if trial.idx < p.progress:
        return _already_answered(conn, study, p, trial, ans)
    if p.status != IN_PROGRESS:
        raise ProtocolError(409, f"participant {p.public_id} has status {p.status}; "
                                 "no more answers are taken")
    if not p.demographics_done:
        raise ProtocolError(409, "the demographics page comes first")
    if trial.idx != p.progress:
        current = conn.execute(select(trials.c.id).where(trials.c.participant_id == p.id,
                                                         trials.c.idx == p.progress)).scalar()
        raise ProtocolError(409, f"trial {trial.id} is not the current trial "
                                 f"(answer trial {current} first)", current_trial=current)
    n_items = conn.execute(select(func.count()).select_from(trial_items)
                           .where(trial_items.c.trial_id == trial.id,
                                  trial_items.c.position > 0)).scalar_one()
    values = _validate_values(study, trial, n_items, ans)
    now = utcnow()
    answer_id = conn.execute(insert(answers).returning(answers.c.id).values(
        trial_id=trial.id, participant_id=p.id, submission_id=ans["submission_id"],
        rt_ms=ans["rt_ms"], received_at=now)).scalar_one()
    if trial.kind in RANKING_KINDS:
        conn.execute(insert(rank_values), [dict(answer_id=answer_id, position=pos, rank=r)
                                           for pos, r in values.items()])
    else:
        conn.execute(insert(likert_values), [dict(answer_id=answer_id, statement=s, score=v)
                                             for s, v in values.items()])
    done = p.progress + 1 == p.n_trials
    changes = dict(progress=p.progress + 1, last_seen_at=now)
    if done:
        changes.update(_finish(conn, study, p, now))
    moved = conn.execute(update(participants).where(participants.c.id == p.id,
                                                    participants.c.progress == p.progress)
                         .values(**changes)).rowcount
    if moved != 1:
        raise IntegrityError("progress moved concurrently", None, None)
    return {"status": "stored", "trial_id": trial.id, "completed": done}


def _finish(conn, study, p, now) -> dict:
    """Quality checks and exclusion rules once the last answer is in."""
    rank_rows = conn.execute(
        select(trials.c.idx, trials.c.kind, trials.c.repeat_of, answers.c.rt_ms,
               trial_items.c.method, rank_values.c.rank)
        .join(answers, answers.c.trial_id == trials.c.id)
        .join(rank_values, rank_values.c.answer_id == answers.c.id)
        .join(trial_items, and_(trial_items.c.trial_id == trials.c.id,
                                trial_items.c.position == rank_values.c.position))
        .where(trials.c.participant_id == p.id, trials.c.kind.in_((RANKING, REPEAT)))).all()
    rts = {r.idx: r.rt_ms for r in rank_rows if r.kind == RANKING}
    by_idx: dict = {}
    repeat_of = None
    for r in rank_rows:
        by_idx.setdefault(r.idx, {})[r.method] = r.rank
        if r.kind == REPEAT:
            repeat_idx, repeat_of = r.idx, r.repeat_of
    first = by_idx.get(repeat_of) if repeat_of is not None else None
    second = by_idx.get(repeat_idx) if repeat_of is not None else None
    lik = conn.execute(select(likert_values.c.statement, likert_values.c.score)
                       .join(answers, answers.c.id == likert_values.c.answer_id)
                       .where(answers.c.participant_id == p.id)).all()
    scores = [s for st, s in lik if st != ATTENTION_STATEMENT]
    att = [s for st, s in lik if st == ATTENTION_STATEMENT]
    q = assess(study, ranking_rts=list(rts.values()), likert_scores=scores,
               attention_answer=att[0] if att else None,
               first_ranks=first, repeat_ranks=second)
    return dict(status=EXCLUDED if q.excluded else COMPLETED, completed_at=now,
                completion_code=new_code(study), attention_passed=q.attention_passed,
                retest_tau=q.retest_tau, flags=",".join(q.flags),
                excluded_reason="; ".join(q.excluded))


# ------------------------------------------------------------ other steps
def demographics(engine: Engine, study: Study, token: str | None, payload) -> dict:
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
    with write_transaction(engine) as conn:
        p = _participant(conn, study, token, lock=True)
        if p.demographics_done:
            if (p.age, p.gender) == (age, gender):
                return {"status": "duplicate"}
            raise ProtocolError(409, "demographics were already answered; the first answer is kept")
        if p.status != IN_PROGRESS:
            raise ProtocolError(409, f"participant has status {p.status}")
        conn.execute(update(participants).where(participants.c.id == p.id).values(
            age=age, gender=gender, demographics_done=True, last_seen_at=utcnow()))
    return {"status": "stored"}


def withdraw(engine: Engine, study: Study, token: str | None) -> dict:
    with write_transaction(engine) as conn:
        p = _participant(conn, study, token, lock=True)
        if p.status == WITHDRAWN:
            return {"status": "duplicate"}
        if p.status != IN_PROGRESS:
            raise ProtocolError(409, f"participant has status {p.status} and cannot withdraw")
        conn.execute(update(participants).where(participants.c.id == p.id)
                     .values(status=WITHDRAWN, last_seen_at=utcnow()))
    return {"status": "withdrawn"}


def completion(engine: Engine, study: Study, token: str | None) -> dict:
    """The completion code and redirect, only once every answer is stored."""
    with read_transaction(engine) as conn:
        p = _participant(conn, study, token)
    if p.status not in (COMPLETED, EXCLUDED):
        raise ProtocolError(409, f"the study is not finished: {p.progress} of {p.n_trials} "
                                 "pages answered")
    redirect = study.redirect_url.replace("{code}", p.completion_code or "") or None
    return {"participant": p.public_id, "code": p.completion_code, "redirect_url": redirect}
