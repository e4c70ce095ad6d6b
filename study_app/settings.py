"""Settings shared by every server process, kept in the ``settings`` table:
the session secret, the admin password hash and the admin session generation."""
from __future__ import annotations

import hashlib

from sqlalchemy import insert, select, update
from sqlalchemy.exc import IntegrityError

from .db import read_transaction, write_transaction
from .models import settings

SECRET_SETTING = "secret_key"
PASSWORD_SETTING = "admin_password_hash"
#: bumped by a logout or a password change: every admin session signed for an
#: older generation is refused
GENERATION_SETTING = "admin_session_generation"
#: a study's ``session_timeout_min`` as the server last started it ("" none),
#: so that an export sees a session past it as timed out before any later
#: enrolment marks the row (study_app.export)
TIMEOUT_SETTING = "session_timeout_min:{slug}"
#: how long an admin login lasts
SESSION_HOURS = 8


def get_setting(db, key: str) -> str | None:
    """``db``: a :class:`~study_app.db.Database` or an engine."""
    with read_transaction(db) as conn:
        return conn.execute(select(settings.c.value).where(settings.c.key == key)).scalar()


def set_setting(db, key: str, value: str) -> None:
    with write_transaction(db) as conn:
        _put(conn, key, value)


def set_setting_if_changed(db, key: str, value: str) -> None:
    """Write ``value`` unless the table holds it already (what every server
    process does at start).  Two processes starting at once may both find the
    key missing: the second one's insert fails and becomes an update."""
    if get_setting(db, key) == value:
        return
    try:
        set_setting(db, key, value)
    except IntegrityError:  # another server process inserted the key at the same moment
        set_setting(db, key, value)


def _put(conn, key: str, value: str) -> None:
    if conn.execute(select(settings.c.key).where(settings.c.key == key)).first():
        conn.execute(settings.update().where(settings.c.key == key).values(value=value))
    else:
        conn.execute(insert(settings).values(key=key, value=value))


def revoke_admin_sessions(db, conn=None) -> None:
    """End every admin session (logout, password change), in all server processes."""
    if conn is None:
        with write_transaction(db) as conn:
            return revoke_admin_sessions(db, conn)
    s = settings.c
    row = conn.execute(select(s.value).where(s.key == GENERATION_SETTING)).first()
    if row is None:
        conn.execute(insert(settings).values(key=GENERATION_SETTING, value="1"))
    else:
        conn.execute(update(settings).where(s.key == GENERATION_SETTING)
                     .values(value=str(int(row[0]) + 1)))


def set_admin_password_hash(db, hashed: str) -> None:
    """Store a new admin password hash and end the sessions of the old one."""
    with write_transaction(db) as conn:
        _put(conn, PASSWORD_SETTING, hashed)
        revoke_admin_sessions(db, conn)


def session_generation(db, hashed: str | None) -> str:
    """What an admin session must match to stay valid: the generation counter
    kept in the database (logout bumps it) and the password hash (a new
    password ends every session).  Stateless cookies alone survive both."""
    gen = get_setting(db, GENERATION_SETTING) or "0"
    return f"{gen}:{hashlib.sha256((hashed or '').encode()).hexdigest()[:16]}"


def is_admin_session() -> bool:
    """Whether the request carries a valid admin session: the admin pages'
    check, also read by the participant pages (an admin's ``?pilot=1``)."""
    from datetime import datetime, timezone

    from flask import current_app, session

    state = current_app.extensions["caristudy"]
    at = session.get("admin_at")
    now = datetime.now(timezone.utc).replace(tzinfo=None).timestamp()
    return bool(session.get("admin")) and at is not None and (
        now - at <= SESSION_HOURS * 3600) and (
        session.get("admin_gen") == session_generation(state.db, state.admin_hash()))
