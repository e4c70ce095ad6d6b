"""The application factory.

``create_app(config)`` builds a Flask app serving one or more studies (each
under ``/s/<slug>/``) and the admin pages (``/admin/``) on one database.
Without ``config`` it reads the environment, so that a WSGI server can run
it directly; ``serve_app()`` does that and also takes what start-up built out
of the garbage collector's sight (this is what ``caristudy serve`` runs, with
Granian)::

    DATABASE_URL=study.db CARISTUDY_STUDY=examples/study.toml \\
        granian --interface wsgi --factory --workers 2 study_app.app:serve_app
"""
from __future__ import annotations

import gc
import os
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from flask import Flask, Response, jsonify, render_template, request
from flask.sessions import SecureCookieSessionInterface
from sqlalchemy import insert, select
from sqlalchemy.exc import IntegrityError
from werkzeug.exceptions import HTTPException

from caristudy_common.errors import BadInput

from .constants import (ADMIN_PASSWORD_ENV, ADMIN_PASSWORD_HASH_ENV, DATABASE_URL_ENV,
                        MAX_BODY_BYTES, MIGRATE_ENV, SECURE_COOKIES_ENV, STIMULI_ENV, STUDY_ENV)
from .db import Database, check_schema, read_transaction, upgrade, write_transaction
from .layout import LayoutCache
from .models import settings
from .protocol import ProtocolError
from .study import Study, load_study

SECRET_SETTING = "secret_key"
PASSWORD_SETTING = "admin_password_hash"


@dataclass
class AppState:
    """What the blueprints need and every resource the app holds, kept in
    ``app.extensions["caristudy"]``: the database (engine, SQLite write
    lock, checkpoint thread, kept connections) and the layout cache.
    ``close()`` (also :func:`close_app`) releases them."""

    db: Database
    studies: dict
    admin_hash_override: str | None = None
    layouts: LayoutCache = field(default_factory=LayoutCache)

    @property
    def engine(self):
        return self.db.engine

    def study(self, slug: str) -> Study | None:
        return self.studies.get(slug)

    def admin_hash(self) -> str | None:
        if self.admin_hash_override:
            return self.admin_hash_override
        return get_setting(self.db, PASSWORD_SETTING)

    def close(self) -> None:
        self.layouts.clear()
        self.db.close()


def close_app(app: Flask) -> None:
    """Release what :func:`create_app` opened (threads, files, connections)."""
    state = app.extensions.get("caristudy")
    if state is not None:
        state.close()


def get_setting(db, key: str) -> str | None:
    """``db``: a :class:`~study_app.db.Database` or an engine."""
    with read_transaction(db) as conn:
        return conn.execute(select(settings.c.value).where(settings.c.key == key)).scalar()


def set_setting(db, key: str, value: str) -> None:
    with write_transaction(db) as conn:
        if conn.execute(select(settings.c.key).where(settings.c.key == key)).first():
            conn.execute(settings.update().where(settings.c.key == key).values(value=value))
        else:
            conn.execute(insert(settings).values(key=key, value=value))


def _shared_secret(db) -> str:
    """One secret key for all server processes, kept in the database."""
    value = get_setting(db, SECRET_SETTING)
    if value:
        return value
    try:
        with write_transaction(db) as conn:
            conn.execute(insert(settings).values(key=SECRET_SETTING, value=secrets.token_hex(32)))
    except IntegrityError:
        pass  # another worker created it first
    return get_setting(db, SECRET_SETTING)


_FLAG_ENVS = (("SESSION_COOKIE_SECURE", SECURE_COOKIES_ENV), ("MIGRATE", MIGRATE_ENV))


def _config_from_env() -> dict:
    studies = [s for s in os.environ.get(STUDY_ENV, "").split(os.pathsep) if s]
    config = {"DATABASE_URL": os.environ.get(DATABASE_URL_ENV, "study.db"), "STUDIES": studies,
              "STIMULI": os.environ.get(STIMULI_ENV) or None}
    for key, env in _FLAG_ENVS:
        if os.environ.get(env):
            config[key] = os.environ[env] not in ("0", "false", "no", "off")
    return config


def config_environment(database_url: str, studies, stimuli=None, **flags) -> dict:
    """The environment from which ``create_app()`` (no argument) builds the
    app of this configuration: what a WSGI server's workers read.

    ``studies`` are study-file paths; ``flags`` are ``SESSION_COOKIE_SECURE``
    and ``MIGRATE`` (booleans).  Paths are made absolute.
    """
    env = {DATABASE_URL_ENV: database_url,
           STUDY_ENV: os.pathsep.join(str(Path(p).resolve()) for p in studies)}
    if stimuli is not None:
        env[STIMULI_ENV] = str(Path(stimuli).resolve())
    for key, name in _FLAG_ENVS:
        if key in flags:
            env[name] = "1" if flags[key] else "0"
    return env


def load_studies(entries, stimuli=None) -> dict:
    """``{slug: Study}`` from Study objects or TOML paths; slugs must be unique."""
    entries = list(entries or [])
    if not entries:
        raise BadInput("no study given: pass --study study.toml (or set CARISTUDY_STUDY)")
    if stimuli is not None and len(entries) > 1:
        raise BadInput("--stimuli replaces the stimulus folder of one study only; "
                       f"{len(entries)} studies were given")
    out = {}
    for entry in entries:
        study = entry if isinstance(entry, Study) else load_study(entry, stimuli=stimuli)
        if study.slug in out:
            raise BadInput(f"two studies use the slug {study.slug!r}: give each its own")
        out[study.slug] = study
    return out


SECURITY_HEADERS = (("X-Content-Type-Options", "nosniff"), ("Referrer-Policy", "same-origin"),
                    ("X-Frame-Options", "DENY"))


class StudyResponse(Response):
    """Flask's response with two changes for the server's sake.

    * The security headers every reply carries are added to the WSGI header
      list in one pass (``Headers.setdefault`` scans the headers per call).
    * A body already in memory (JSON, rendered pages) goes to the WSGI server
      as a one-item list, which Granian sends in one call; an iterator makes it
      call back into Python for every chunk.  Files and streams are unchanged.
    """

    def __call__(self, environ, start_response):
        app_iter, status, headers = self.get_wsgi_response(environ)
        present = {name.lower() for name, _ in headers}
        headers.extend(h for h in SECURITY_HEADERS if h[0].lower() not in present)
        start_response(status, headers)
        return app_iter

    def get_app_iter(self, environ):
        if self.direct_passthrough or not self.is_sequence:
            return super().get_app_iter(environ)
        status = self.status_code
        if environ["REQUEST_METHOD"] == "HEAD" or 100 <= status < 200 or status in (204, 304):
            body = []
        else:
            body = [b"".join(self.iter_encoded())]
        self.close()  # a list has no close() for the server to call
        return body


class _LazySessionInterface(SecureCookieSessionInterface):
    """Flask's signed-cookie session, without parsing cookies or building
    the signer for requests that carry no session cookie (every participant
    request: only the admin pages use the session)."""

    def open_session(self, app, request):
        # a substring test of the raw header first: Werkzeug's cookie parsing
        # walks the whole WSGI environ
        if self.get_cookie_name(app) not in request.environ.get("HTTP_COOKIE", ""):
            return self.session_class()
        return super().open_session(app, request)


def create_app(config: dict | None = None) -> Flask:
    """Build the app.

    Parameters
    ----------
    config : dict, optional
        ``DATABASE_URL`` (URL or SQLite path), ``STUDIES`` (Study objects or
        TOML paths), ``STIMULI`` (stimulus folder replacing the study's),
        ``MIGRATE`` (upgrade the schema at start, default True),
        ``ADMIN_PASSWORD_HASH``, ``SESSION_COOKIE_SECURE`` (default True),
        ``SQLITE_SYNCHRONOUS`` and any Flask setting.  Read from the
        environment when omitted.
    """
    config = dict(_config_from_env() if config is None else config)
    app = Flask(__name__)
    app.response_class = StudyResponse
    app.session_interface = _LazySessionInterface()
    app.config.update(
        MAX_CONTENT_LENGTH=MAX_BODY_BYTES, SESSION_COOKIE_HTTPONLY=True,
        SESSION_COOKIE_SAMESITE="Strict", SESSION_COOKIE_SECURE=True,
        SESSION_COOKIE_NAME="caristudy_admin")
    app.json.sort_keys = False
    app.config.update({k: v for k, v in config.items()
                       if k not in ("STUDIES", "DATABASE_URL", "STIMULI")})
    db = Database.open(config.get("DATABASE_URL") or "study.db",
                       sqlite_synchronous=config.get("SQLITE_SYNCHRONOUS", "NORMAL"))
    try:
        if config.get("MIGRATE", True):
            upgrade(db.engine)
        else:
            check_schema(db.engine)
        studies = load_studies(config.get("STUDIES"), config.get("STIMULI"))
        if not app.config.get("SECRET_KEY"):
            app.config["SECRET_KEY"] = _shared_secret(db)
    except BaseException:
        db.close()
        raise
    override = config.get("ADMIN_PASSWORD_HASH") or os.environ.get(ADMIN_PASSWORD_HASH_ENV)
    if not override and os.environ.get(ADMIN_PASSWORD_ENV):
        from werkzeug.security import generate_password_hash

        override = generate_password_hash(os.environ[ADMIN_PASSWORD_ENV])
    app.extensions["caristudy"] = AppState(db=db, studies=studies,
                                           admin_hash_override=override or None)

    from . import admin, participant

    app.register_blueprint(participant.bp)
    app.register_blueprint(participant.api)
    app.register_blueprint(admin.bp)

    @app.get("/")
    def index():
        return render_template("index.html", studies=list(studies.values()))

    @app.get("/api/studies")
    def study_list():
        return jsonify(studies=list(studies))

    @app.errorhandler(ProtocolError)
    def _protocol_error(exc: ProtocolError):
        return jsonify(error=exc.message, **exc.extra), exc.status

    @app.errorhandler(HTTPException)
    def _http_error(exc: HTTPException):
        if "/api/" in request.path:
            message = exc.description if exc.code != 413 else (
                f"request body is larger than {MAX_BODY_BYTES} bytes")
            return jsonify(error=message), exc.code
        return render_template("error.html", code=exc.code, message=exc.description), exc.code

    return app


def serve_app() -> Flask:
    """The app of a server worker: :func:`create_app` from the environment.

    Start-up leaves ~125,000 long-lived objects (Flask, SQLAlchemy, NumPy,
    the study), and every full collection of the garbage collector walks them
    all: ~100 ms during which the worker answers nobody.  Frozen here, after
    start-up, they are never walked again; what requests allocate is
    collected as before.
    """
    app = create_app()
    gc.collect()
    gc.freeze()
    return app
