"""Admin pages: progress, participants, flagged stimuli, stimulus preview, downloads.

Behind one password (a werkzeug scrypt hash, set with ``caristudy admin
set-password`` or ``CARISTUDY_ADMIN_PASSWORD[_HASH]``; there is no default).
Failed logins are counted per client address in the database (shared by
all server processes) and slowed by a back-off; a browser that logged in
before carries a device cookie (OWASP's "device cookies") and is counted on
its own, so that guessing from the admin's address never delays the admin;
past a global failure budget only such browsers may try.  Every form carries a CSRF
token; the session cookie is HttpOnly, SameSite=Strict and Secure (unless
the server is started with --insecure-cookies) and is valid only for the
current session generation and password (logout and a new password end
every session).
"""
from __future__ import annotations

import hmac
import math
import secrets
from datetime import timedelta
from functools import wraps
from statistics import median

from flask import (Blueprint, Response, abort, current_app, flash, redirect, render_template,
                   request, session, url_for)
from sqlalchemy import delete, func, insert, select, update
from werkzeug.security import check_password_hash

from itsdangerous import BadSignature, URLSafeTimedSerializer

from .constants import (COMPLETED, DEVICE_COOKIE_DAYS, DROPPED_AFTER_S, EXCLUDED, IN_PROGRESS,
                        LIKERT, LOGIN_BACKOFF_BASE_S, LOGIN_BACKOFF_MAX_S, LOGIN_GLOBAL_FAILURES,
                        LOGIN_MAX_FAILURES, LOGIN_WINDOW_S, RANKING, REFERENCE, STATUSES)
from .db import read_transaction, write_transaction
from .export import TABLES, load_tables, to_csv
from .models import (answers, enrol_refusals, likert_values, login_failures, participant_tokens,
                     participants, rank_values, trial_items, trials)
from .settings import revoke_admin_sessions
from .participant import send_image
from .settings import SESSION_HOURS, is_admin_session, session_generation  # noqa: F401
from .protocol import utcnow

bp = Blueprint("admin", __name__, url_prefix="/admin")


def _state():
    return current_app.extensions["caristudy"]


def csrf_token() -> str:
    if "csrf" not in session:
        session["csrf"] = secrets.token_urlsafe(32)
    return session["csrf"]


@bp.app_context_processor
def _inject():
    return {"csrf_token": csrf_token}


@bp.before_request
def _check_csrf():
    if request.method == "POST":
        sent = request.form.get("csrf", "")
        # bytes: compare_digest refuses str with non-ASCII characters (TypeError)
        if not sent or not hmac.compare_digest(sent.encode(), session.get("csrf", "").encode()):
            abort(400, "The form has expired or did not come from this site (CSRF check). "
                       "Reload the page and try again.")


def login_required(view):
    @wraps(view)
    def wrapper(*args, **kwargs):
        if not is_admin_session():
            session.clear()
            return redirect(url_for("admin.login", next=request.path))
        return view(*args, **kwargs)
    return wrapper


def _study_or_404(slug):
    study = _state().study(slug)
    if study is None:
        abort(404, f"no study with slug {slug!r}")
    return study


DEVICE_COOKIE = "caristudy_admin_device"
DEVICE_PREFIX = "device:"


def _device_signer():
    return URLSafeTimedSerializer(current_app.secret_key, salt="caristudy-admin-device")


def _device_id() -> str | None:
    """The device id of this browser's device cookie (set by an earlier
    successful login, signed with the server's secret), if valid."""
    value = request.cookies.get(DEVICE_COOKIE)
    if not value:
        return None
    try:
        device = _device_signer().loads(value, max_age=DEVICE_COOKIE_DAYS * 86400)
    except BadSignature:  # also an expired one (SignatureExpired is a BadSignature)
        return None
    return device if isinstance(device, str) and len(device) <= 40 else None


def _set_device_cookie(response, device: str):
    response.set_cookie(DEVICE_COOKIE, _device_signer().dumps(device),
                        max_age=DEVICE_COOKIE_DAYS * 86400, path="/admin", httponly=True,
                        samesite="Strict", secure=current_app.config["SESSION_COOKIE_SECURE"])
    return response


def _reserve_attempt(db, key: str, *, trusted_device: bool = False) -> tuple:
    """Count this login attempt as a failure until it succeeds, in one write
    transaction with the checks (so parallel attempts cannot all pass), after
    pruning old rows.  ``key``: the client address, or ``device:<id>`` for a
    browser with a valid device cookie.  Returns ``(None, 0)``, or
    ``("key" | "global", seconds to wait)`` (nothing is recorded then):
    past :data:`LOGIN_GLOBAL_FAILURES` failures of all clients in the window
    only a trusted device may try."""
    now = utcnow()
    since = now - timedelta(seconds=LOGIN_WINDOW_S)
    f = login_failures.c
    with write_transaction(db) as conn:
        conn.execute(delete(login_failures).where(f.address == key, f.at < since))
        if not trusted_device:
            total, oldest = conn.execute(select(func.count(), func.min(f.at))
                                         .where(f.at >= since)).one()
            if total >= LOGIN_GLOBAL_FAILURES:
                return "global", max(1.0, LOGIN_WINDOW_S - (now - oldest).total_seconds())
        failures, last = conn.execute(select(func.count(), func.max(f.at))
                                      .where(f.address == key)).one()
        if failures >= LOGIN_MAX_FAILURES:
            backoff = min(LOGIN_BACKOFF_BASE_S * 2.0 ** (failures - LOGIN_MAX_FAILURES),
                          LOGIN_BACKOFF_MAX_S)
            wait = backoff - (now - last).total_seconds()
            if wait > 0:
                return "key", wait
        conn.execute(insert(login_failures).values(address=key, at=now))
        if secrets.randbelow(100) == 0:  # other addresses' old rows, now and then
            conn.execute(delete(login_failures).where(f.at < since))
    return None, 0.0


@bp.route("/login", methods=["GET", "POST"])
def login():
    hashed = _state().admin_hash()
    error = None
    status = 200
    headers = {}
    if request.method == "POST":
        db = _state().db
        device = _device_id()
        # a browser that logged in before is counted on its own: failures from
        # its address (an attacker beside the admin) never delay it
        key = DEVICE_PREFIX + device if device else (request.remote_addr or "?")[:64]
        which, wait = _reserve_attempt(db, key, trusted_device=device is not None)
        if which:
            seconds = max(1, math.ceil(wait))
            if which == "global":
                error = (f"Too many failed admin logins on this server (at least "
                         f"{LOGIN_GLOBAL_FAILURES} in {LOGIN_WINDOW_S // 60} minutes): logins "
                         f"from browsers that have not logged in here before are paused for "
                         f"{seconds} seconds. A browser that logged in before can log in now; "
                         "`caristudy admin set-password` sets a new password.")
            else:
                error = (f"Too many failed logins from this "
                         f"{'browser' if device else 'address'}; try again in "
                         f"{seconds} seconds.")
            status, headers = 429, {"Retry-After": str(seconds)}
        elif hashed and check_password_hash(hashed, request.form.get("password", "")):
            nxt = request.args.get("next") or ""
            session.clear()
            session["admin"] = True
            session["admin_at"] = utcnow().timestamp()
            session["admin_gen"] = session_generation(db, hashed)
            csrf_token()
            with write_transaction(db) as conn:
                conn.execute(delete(login_failures).where(login_failures.c.address == key))
            # only local paths, never an open redirect
            response = redirect(nxt if nxt.startswith("/admin") else url_for("admin.dashboard"))
            return _set_device_cookie(response, device or secrets.token_urlsafe(16))
        else:
            error = "Wrong password." if hashed else "No admin password is set."
            status = 401
    return render_template("admin/login.html", error=error, no_password=not hashed), status, headers


@bp.post("/logout")
def logout():
    if session.get("admin"):
        revoke_admin_sessions(_state().db)
    session.clear()
    return redirect(url_for("admin.login"))


def study_summary(db, study) -> dict:
    """Counts by status, dropped, median duration and per-page median times."""
    p = participants.c
    now = _now()
    with read_transaction(db) as conn:
        rows = conn.execute(select(p.status, p.started_at, p.completed_at, p.last_seen_at,
                                   p.flags, p.pilot, p.condition, p.study_version)
                            .where(p.study == study.slug)).all()
        life = _lifecycle(conn, study, rows, now)
        rows = [r for r in rows if not r.pilot]  # the counts below are of real participants
        timing = conn.execute(
            select(trials.c.kind, trials.c.number, answers.c.rt_ms)
            .join(answers, answers.c.trial_id == trials.c.id)
            .join(participants, participants.c.id == trials.c.participant_id)
            .where(p.study == study.slug, trials.c.kind.in_((RANKING, LIKERT)))).all()
    counts = {s: 0 for s in STATUSES}
    dropped, durations, flags = 0, [], {}
    for r in rows:
        counts[r.status] = counts.get(r.status, 0) + 1
        if r.status == IN_PROGRESS and (now - r.last_seen_at).total_seconds() > DROPPED_AFTER_S:
            dropped += 1
        if r.completed_at is not None:
            durations.append((r.completed_at - r.started_at).total_seconds())
        for f in filter(None, (r.flags or "").split(",")):
            flags[f] = flags.get(f, 0) + 1
    per_page: dict = {}
    for kind, number, rt in timing:
        per_page.setdefault((kind, number), []).append(rt)
    pages = [{"part": 1 if kind == RANKING else 2, "number": number, "n": len(v),
              "median_s": median(v) / 1000} for (kind, number), v in sorted(
                  per_page.items(), key=lambda kv: (kv[0][0] != RANKING, kv[0][1]))]
    return {"study": study, "started": len(rows), "counts": counts, "dropped": dropped,
            "life": life,
            "median_duration_min": median(durations) / 60 if durations else None,
            "flags": flags, "pages": pages, "flagged_images": flagged_images(study)}


def _now():
    clock = getattr(_state(), "now", None)
    return clock() if clock is not None else utcnow()


def _lifecycle(conn, study, rows, now) -> dict:
    """Versions, pilots, conditions and places of a study at a glance."""
    from .protocol import PLACE_STATUSES
    from .versions import recorded_versions

    cut = (now - timedelta(minutes=study.session_timeout_min)
           if study.session_timeout_min is not None else None)

    def holds(r):
        return not r.pilot and (r.status in PLACE_STATUSES[:2] or (
            r.status == IN_PROGRESS and (cut is None or r.last_seen_at >= cut)))
    taken = sum(holds(r) for r in rows)
    by_version: dict = {}
    for r in rows:
        if not r.pilot:
            by_version[r.study_version] = by_version.get(r.study_version, 0) + 1
    versions = [{"version": v["version"], "created_at": v["created_at"],
                 "participants": by_version.get(v["version"], 0)}
                for v in recorded_versions(_state().db, study.slug)]
    conditions = [{"name": c.name, "methods": ", ".join(c.study.methods),
                   "places": sum(holds(r) and r.condition == c.name for r in rows),
                   "completed": sum(not r.pilot and r.condition == c.name
                                    and r.status == COMPLETED for r in rows)}
                  for c in study.conditions]
    return {"version": _state().versions.get(study.slug), "versions": versions,
            "pilots": sum(bool(r.pilot) for r in rows), "taken": taken,
            "places_left": (None if study.max_participants is None
                            else max(0, study.max_participants - taken)),
            "conditions": conditions,
            "timed_out": sum(r.status == "timed_out" and not r.pilot for r in rows)}


def flagged_images(study) -> list:
    """The stimulus set's flagged images of the study's identities and methods:
    dicts with identity, method, image_id, why (the quality figures) and
    shown (whether participants see it, under the study's ``flagged`` key)."""
    used = set(study.methods) | {REFERENCE}
    left_out = dict(study.left_out)
    return [{"identity": img.identity, "method": img.method, "image_id": img.image_id,
             "why": img.flag_reason(), "shown": img.image_id not in study.hidden,
             "identity_left_out": left_out.get(img.identity)}
            for img in study.stimuli.flagged if img.method in used]


@bp.get("/")
@login_required
def dashboard():
    db = _state().db
    summaries = [study_summary(db, s) for s in _state().studies.values()]
    return render_template("admin/dashboard.html", summaries=summaries, tables=TABLES)


@bp.get("/<slug>/participants")
@login_required
def participant_list(slug):
    study = _study_or_404(slug)
    with read_transaction(_state().db) as conn:
        rows = conn.execute(select(participants).where(participants.c.study == slug)
                            .order_by(participants.c.seq)).all()
        resumes = dict(conn.execute(
            select(participant_tokens.c.participant_id, func.count())
            .join(participants, participants.c.id == participant_tokens.c.participant_id)
            .where(participants.c.study == slug)
            .group_by(participant_tokens.c.participant_id)).all())
        refusals = dict(conn.execute(
            select(enrol_refusals.c.participant_id, func.count())
            .join(participants, participants.c.id == enrol_refusals.c.participant_id)
            .where(participants.c.study == slug)
            .group_by(enrol_refusals.c.participant_id)).all())
    return render_template("admin/participants.html", study=study, rows=rows, now=utcnow(),
                           dropped_after=DROPPED_AFTER_S, resumes=resumes, refusals=refusals)


@bp.get("/<slug>/participants/<public_id>")
@login_required
def participant_detail(slug, public_id):
    study = _study_or_404(slug)
    with read_transaction(_state().db) as conn:
        p = conn.execute(select(participants).where(participants.c.study == slug,
                                                    participants.c.public_id == public_id)).first()
        if p is None:
            abort(404, f"no participant {public_id!r} in {slug!r}")
        trows = conn.execute(select(trials).where(trials.c.participant_id == p.id)
                             .order_by(trials.c.idx)).all()
        items = conn.execute(select(trial_items).join(trials, trials.c.id == trial_items.c.trial_id)
                             .where(trials.c.participant_id == p.id)
                             .order_by(trial_items.c.position)).all()
        arows = conn.execute(select(answers).where(answers.c.participant_id == p.id)).all()
        resumes = conn.execute(select(participant_tokens)
                               .where(participant_tokens.c.participant_id == p.id)
                               .order_by(participant_tokens.c.id)).all()
        refused = conn.execute(select(enrol_refusals)
                               .where(enrol_refusals.c.participant_id == p.id)
                               .order_by(enrol_refusals.c.id)).all()
        ranks = conn.execute(select(rank_values).join(answers, answers.c.id == rank_values.c.answer_id)
                             .where(answers.c.participant_id == p.id)).all()
        scores = conn.execute(select(likert_values)
                              .join(answers, answers.c.id == likert_values.c.answer_id)
                              .where(answers.c.participant_id == p.id)).all()
    by_trial = {}
    for it in items:
        by_trial.setdefault(it.trial_id, []).append(it)
    answer_of = {a.trial_id: a for a in arows}
    rank_of = {}
    for r in ranks:
        rank_of.setdefault(r.answer_id, {})[r.position] = r.rank
    score_of = {}
    for s in scores:
        score_of.setdefault(s.answer_id, {})[s.statement] = s.score
    pages = []
    for t in trows:
        a = answer_of.get(t.id)
        its = by_trial.get(t.id, [])
        pages.append({"trial": t, "layout": its, "answer": a,
                      "ranks": rank_of.get(a.id, {}) if a else {},
                      "scores": score_of.get(a.id, {}) if a else {}})
    return render_template("admin/participant.html", study=study, p=p, pages=pages,
                           reference=REFERENCE, resumes=resumes, refused=refused)


@bp.post("/<slug>/participants/<public_id>/status")
@login_required
def set_status(slug, public_id):
    _study_or_404(slug)
    new = request.form.get("status")
    if new not in (COMPLETED, EXCLUDED):
        abort(400, f"status must be {COMPLETED} or {EXCLUDED}, got {new!r}")
    reason = (request.form.get("reason") or "").strip()[:200]
    with write_transaction(_state().db) as conn:
        p = conn.execute(select(participants).where(participants.c.study == slug,
                                                    participants.c.public_id == public_id)).first()
        if p is None:
            abort(404, f"no participant {public_id!r}")
        if p.status not in (COMPLETED, EXCLUDED):
            abort(409, f"only finished participants can be excluded or reinstated "
                       f"(status is {p.status})")
        values = {"status": new}
        if new == EXCLUDED:
            values["excluded_reason"] = reason or "excluded by the experimenter"
        else:
            values["excluded_reason"] = ""
        conn.execute(update(participants).where(participants.c.id == p.id).values(**values))
    flash(f"{public_id} is now {new}.")
    return redirect(url_for("admin.participant_detail", slug=slug, public_id=public_id))


@bp.post("/<slug>/participants/<public_id>/release")
@login_required
def release(slug, public_id):
    """Free a recruiter id that someone else enrolled with first (the admin
    page shows the real person's refused session beside it): the participation
    is excluded and keeps its rows, and the id may enrol afresh."""
    _study_or_404(slug)
    with write_transaction(_state().db) as conn:
        p = conn.execute(select(participants).where(participants.c.study == slug,
                                                    participants.c.public_id == public_id)).first()
        if p is None:
            abort(404, f"no participant {public_id!r}")
        if not p.external_id:
            abort(409, f"{public_id} has no recruiter id to release")
        conn.execute(update(participants).where(participants.c.id == p.id).values(
            external_id=None, status=EXCLUDED,
            excluded_reason=f"recruiter id {p.external_id} released by the experimenter "
                            "(enrolled with a session the recruiter does not list)"))
    flash(f"{p.external_id} is released: {public_id} is excluded, and the id may enrol again.")
    return redirect(url_for("admin.participant_detail", slug=slug, public_id=public_id))


@bp.get("/<slug>/stimuli")
@login_required
def stimuli(slug):
    study = _study_or_404(slug)
    methods = (REFERENCE,) + tuple(study.methods)
    grid = [(ident, [study.stimuli.by_cell.get((ident, m)) for m in methods])
            for ident in study.stimuli.identities]
    return render_template("admin/stimuli.html", study=study, methods=methods, grid=grid,
                           flagged=flagged_images(study))


@bp.get("/<slug>/img/<image_id>")
@login_required
def image(slug, image_id):
    """Any image of the set, hidden (flagged) ones included: the preview's
    (``condition=<name>``: of that condition's stimulus set)."""
    study = _view_or_404(_study_or_404(slug))
    img = study.stimuli.images.get(image_id)
    if img is None:
        abort(404, "no such image")
    return send_image(img)


def _view_or_404(study):
    name = request.args.get("condition") or None
    if name is not None and name not in study.condition_names:
        abort(404, f"study {study.slug!r} has no condition {name!r}")
    return study.for_condition(name)


@bp.get("/<slug>/preview")
@login_required
def preview(slug):
    """One page of a participant's plan, as participant number ``participant``
    (0 = the first) of the study (or of ``condition``) would get it, without
    storing anything: ``?participant=K&page=N`` (N from 1)."""
    from .design import plan_participant

    study = _view_or_404(_study_or_404(slug))
    try:
        seq = int(request.args.get("participant", "0"))
        number = int(request.args.get("page", "1"))
    except ValueError:
        abort(400, "participant and page must be whole numbers")
    if seq < 0:
        abort(400, "participant must be 0 or more")
    plan = plan_participant(study, seq, _state().blinding_key)
    if not 1 <= number <= len(plan.trials):
        abort(404, f"the plan has pages 1..{len(plan.trials)}, not {number}")
    trial = plan.trials[number - 1]
    return render_template("admin/preview.html", study=study, trial=trial, seq=seq,
                           number=number, total=len(plan.trials),
                           condition=request.args.get("condition") or None)


@bp.get("/export/<name>.csv")
@login_required
def download(name):
    if name not in TABLES:
        abort(404, f"no table {name!r}")
    slug = request.args.get("study") or None
    if slug is not None:
        _study_or_404(slug)
    table = load_tables(_state().db, include_all=request.args.get("all") == "1",
                        study=slug)[name]
    return Response(to_csv(table), mimetype="text/csv", headers={
        "Content-Disposition": f"attachment; filename={name}.csv"})
