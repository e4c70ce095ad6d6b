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
import hashlib
import os
import re
import secrets
from dataclasses import dataclass, field
from pathlib import Path

from flask import Flask, Response, jsonify, render_template, request
from flask.sessions import SecureCookieSessionInterface
from sqlalchemy import insert
from sqlalchemy.exc import IntegrityError
from werkzeug.exceptions import HTTPException

from caristudy_common.errors import BadInput

from .constants import (ADMIN_PASSWORD_ENV, ADMIN_PASSWORD_HASH_ENV, DATABASE_URL_ENV,
                        ENROL_LIMIT, ENROL_LIMIT_ENV, ENROL_WINDOW_S, MAX_BODY_BYTES,
                        MIGRATE_ENV, SECURE_COOKIES_ENV, SQLITE_SYNCHRONOUS_ENV, STIMULI_ENV,
                        STUDY_ENV, TRUSTED_PROXIES_ENV)
from .blinding import INSTANCE_ENV, ImageNames, default_instance_path, load_key, pad_lengths
from .constants import SESSION_PARAM_PATTERN
from .db import Database, check_schema, upgrade, write_transaction
from .layout import LayoutCache
from .models import settings
from .protocol import ProtocolError
# re-exported: callers import the settings helpers from the app module too
from .settings import (PASSWORD_SETTING, SECRET_SETTING, TIMEOUT_SETTING,  # noqa: F401
                       get_setting, set_admin_password_hash, set_setting,
                       set_setting_if_changed)
from .export import record_designs
from .versions import record_version
from .study import Study, load_study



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
    enrol_limit: int = ENROL_LIMIT
    enrol_window_s: float = ENROL_WINDOW_S
    etags: dict = field(default_factory=dict)
    #: the blinding key of the instance folder (study_app.blinding)
    blinding_key: bytes | None = None
    image_names: ImageNames | None = None
    #: per study slug, {mimetype: the length its images are served at}
    pad_lengths: dict = field(default_factory=dict)
    #: per study slug, the design version new participants get (study_app.versions)
    versions: dict = field(default_factory=dict)
    #: the clock (naive UTC datetime): the ``NOW`` setting, for tests of time-outs
    now: object = None
    #: per asap study slug, its study_app.pairwise.AsapScheduler
    asap: dict = field(default_factory=dict)

    @property
    def engine(self):
        return self.db.engine

    def study(self, slug: str) -> Study | None:
        return self.studies.get(slug)

    def admin_hash(self) -> str | None:
        if self.admin_hash_override:
            return self.admin_hash_override
        return get_setting(self.db, PASSWORD_SETTING)

    def image_digest(self, image_id: str, path) -> str:
        """A hash of a stimulus image's bytes (read once): the admin preview's
        ETag, and what a participant URL's ETag is derived from."""
        key = (image_id, str(path))  # conditions' folders may reuse an image id
        digest = self.etags.get(key)
        if digest is None:
            with open(path, "rb") as f:
                digest = self.etags[key] = hashlib.file_digest(f, "sha256").hexdigest()[:32]
        return digest

    def close(self) -> None:
        for scheduler in self.asap.values():
            scheduler.close()
        self.asap.clear()
        self.layouts.clear()
        self.etags.clear()
        if self.image_names is not None:
            self.image_names.clear()
        self.db.close()


def close_app(app: Flask) -> None:
    """Release what :func:`create_app` opened (threads, files, connections)."""
    state = app.extensions.get("caristudy")
    if state is not None:
        state.close()


def _record_timeout(db, slug: str, minutes) -> None:
    """Keep the study's ``session_timeout_min`` where the export reads it."""
    set_setting_if_changed(db, TIMEOUT_SETTING.format(slug=slug),
                           "" if minutes is None else repr(float(minutes)))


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
_VALUE_ENVS = (("ENROL_LIMIT", ENROL_LIMIT_ENV), ("TRUSTED_PROXIES", TRUSTED_PROXIES_ENV),
               ("SQLITE_SYNCHRONOUS", SQLITE_SYNCHRONOUS_ENV), ("INSTANCE_PATH", INSTANCE_ENV))


def _config_from_env() -> dict:
    studies = [s for s in os.environ.get(STUDY_ENV, "").split(os.pathsep) if s]
    config = {"DATABASE_URL": os.environ.get(DATABASE_URL_ENV, "study.db"), "STUDIES": studies,
              "STIMULI": os.environ.get(STIMULI_ENV) or None}
    for key, env in _FLAG_ENVS:
        if os.environ.get(env):
            config[key] = os.environ[env] not in ("0", "false", "no", "off")
    for key, env in _VALUE_ENVS:
        if os.environ.get(env):
            config[key] = os.environ[env]
    return config


def _int_setting(config: dict, key: str, default: int) -> int:
    value = config.get(key, default)
    try:
        value = int(value)
    except (TypeError, ValueError):
        raise BadInput(f"{key} must be a whole number, got {value!r}") from None
    if value < 0:
        raise BadInput(f"{key} must be 0 or more, got {value}")
    return value


def config_environment(database_url: str, studies, stimuli=None, **flags) -> dict:
    """The environment from which ``create_app()`` (no argument) builds the
    app of this configuration: what a WSGI server's workers read.

    ``studies`` are study-file paths; ``flags`` are ``SESSION_COOKIE_SECURE``
    and ``MIGRATE`` (booleans), ``ENROL_LIMIT``, ``TRUSTED_PROXIES``,
    ``SQLITE_SYNCHRONOUS`` and ``INSTANCE_PATH``.  Paths are made absolute.
    """
    env = {DATABASE_URL_ENV: database_url,
           STUDY_ENV: os.pathsep.join(str(Path(p).resolve()) for p in studies)}
    if stimuli is not None:
        env[STIMULI_ENV] = str(Path(stimuli).resolve())
    for key, name in _FLAG_ENVS:
        if key in flags:
            env[name] = "1" if flags[key] else "0"
    for key, name in _VALUE_ENVS:
        if flags.get(key) is not None:
            env[name] = str(flags[key])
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
        if study.session_param and not re.fullmatch(SESSION_PARAM_PATTERN, study.session_param):
            raise BadInput(f"{study.source or study.slug}: session_param "
                           f"{study.session_param!r} must be a query parameter name "
                           "(a letter, then up to 39 letters, digits or _)")
        if study.slug in out:
            raise BadInput(f"two studies use the slug {study.slug!r}: give each its own")
        out[study.slug] = study
    return out


#: The pages load scripts and styles from /static only (no inline script nor
#: event handler); a few admin elements carry inline style attributes.
CONTENT_SECURITY_POLICY = ("default-src 'self'; script-src 'self'; style-src 'self' "
                           "'unsafe-inline'; img-src 'self' data:; object-src 'none'; "
                           "base-uri 'none'; frame-ancestors 'none'; form-action 'self'")
SECURITY_HEADERS = (("X-Content-Type-Options", "nosniff"), ("Referrer-Policy", "same-origin"),
                    ("X-Frame-Options", "DENY"),
                    ("Content-Security-Policy", CONTENT_SECURITY_POLICY))
HSTS = ("Strict-Transport-Security", "max-age=31536000")
NO_STORE = ("Cache-Control", "no-store")


def _private(path: str) -> bool:
    """Admin pages, CSV downloads, every API reply and the participant pages
    that show a participant's own state (``/run``, ``/done`` with the
    completion code): never kept by a cache."""
    return (path.startswith("/admin") or path.startswith("/api/") or "/api/" in path
            or (path.startswith("/s/") and path.endswith(("/run", "/done"))))


class StudyResponse(Response):
    """Flask's response with two changes for the server's sake.

    * The security headers every reply carries (and ``Cache-Control:
      no-store`` on the admin pages, downloads and the API) are added to the
      WSGI header list in one pass (``Headers.setdefault`` scans the headers
      per call).  ``create_app`` subclasses it with the app's header set
      (HSTS when cookies are Secure, i.e. the site is served over HTTPS).
    * A body already in memory (JSON, rendered pages) goes to the WSGI server
      as a one-item list, which Granian sends in one call; an iterator makes it
      call back into Python for every chunk.  Files and streams are unchanged.
    """

    security_headers = SECURITY_HEADERS

    def __call__(self, environ, start_response):
        app_iter, status, headers = self.get_wsgi_response(environ)
        present = {name.lower() for name, _ in headers}
        headers.extend(h for h in self.security_headers if h[0].lower() not in present)
        if _private(environ.get("PATH_INFO", "")):
            if "cache-control" in present:
                headers[:] = [h for h in headers if h[0].lower() != "cache-control"]
            headers.append(NO_STORE)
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
        ``ADMIN_PASSWORD_HASH``, ``INSTANCE_PATH`` (the instance folder
        holding the blinding key, :mod:`study_app.blinding`; default
        ``$CARISTUDY_INSTANCE`` or Flask's instance folder),
        ``SESSION_COOKIE_SECURE`` (default True:
        the participant and admin cookies are Secure and replies carry
        HSTS), ``TRUSTED_PROXIES`` (how many reverse proxies set
        X-Forwarded-*; default 0, the headers are ignored), ``ENROL_LIMIT``
        and ``ENROL_WINDOW_S`` (enrolments per client address; 0: no
        limit), ``SQLITE_SYNCHRONOUS``, ``NEW_VERSION`` (record a changed design as a
        new version instead of refusing it), ``NOW`` (a callable giving the
        time, naive UTC: tests of time-outs) and any Flask setting.  Read from
        the environment when omitted.
    """
    config = dict(_config_from_env() if config is None else config)
    enrol_limit = _int_setting(config, "ENROL_LIMIT", ENROL_LIMIT)
    try:
        enrol_window_s = float(config.get("ENROL_WINDOW_S", ENROL_WINDOW_S))
    except (TypeError, ValueError):
        raise BadInput(f"ENROL_WINDOW_S must be a number, got {config['ENROL_WINDOW_S']!r}") from None
    proxies = _int_setting(config, "TRUSTED_PROXIES", 0)
    app = Flask(__name__)
    app.session_interface = _LazySessionInterface()
    app.config.update(
        MAX_CONTENT_LENGTH=MAX_BODY_BYTES, SESSION_COOKIE_HTTPONLY=True,
        SESSION_COOKIE_SAMESITE="Strict", SESSION_COOKIE_SECURE=True,
        SESSION_COOKIE_NAME="caristudy_admin")
    app.json.sort_keys = False
    app.config.update({k: v for k, v in config.items()
                       if k not in ("STUDIES", "DATABASE_URL", "STIMULI", "NOW")})
    headers = SECURITY_HEADERS + ((HSTS,) if app.config["SESSION_COOKIE_SECURE"] else ())
    app.response_class = type("StudyResponse", (StudyResponse,), {"security_headers": headers})
    if proxies:
        from werkzeug.middleware.proxy_fix import ProxyFix

        # the client address, scheme and host as the last `proxies` proxies saw them
        app.wsgi_app = ProxyFix(app.wsgi_app, x_for=proxies, x_proto=proxies, x_host=proxies)
    app.extensions["caristudy"] = _open_state(app, config, enrol_limit, enrol_window_s)
    from . import admin, participant

    participant.init_app(app)
    admin.init_app(app)
    _init_routes(app)
    return app


def _open_state(app: Flask, config: dict, enrol_limit: int, enrol_window_s: float) -> AppState:
    """The app's resources: the database (migrated or checked), the studies
    and their design versions, the session secret, the blinding key and the
    admin password hash; the database is closed again if any step fails."""
    db = Database.open(config.get("DATABASE_URL") or "study.db",
                       sqlite_synchronous=config.get("SQLITE_SYNCHRONOUS", "NORMAL"))
    try:
        if config.get("MIGRATE", True):
            upgrade(db.engine)
        else:
            check_schema(db.engine)
        studies = load_studies(config.get("STUDIES"), config.get("STIMULI"))
        versions = {}  # first: a refused design records nothing
        for slug, study in studies.items():
            versions[slug], note = record_version(db, study,
                                                  new_version=bool(config.get("NEW_VERSION")))
            if note:
                app.logger.warning(note)
        record_designs(db, studies.values())  # for the export's datapackage.json
        for slug, study in studies.items():
            _record_timeout(db, slug, study.session_timeout_min)
        if not app.config.get("SECRET_KEY"):
            app.config["SECRET_KEY"] = _shared_secret(db)
    except BaseException:
        db.close()
        raise
    try:
        key = load_key(config.get("INSTANCE_PATH") or default_instance_path())
        lengths = {slug: pad_lengths([img for view in (s, *(c.study for c in s.conditions))
                                      for img in view.stimuli.images.values()])
                   for slug, s in studies.items()}
    except BaseException:
        db.close()
        raise
    override = config.get("ADMIN_PASSWORD_HASH") or os.environ.get(ADMIN_PASSWORD_HASH_ENV)
    if not override and os.environ.get(ADMIN_PASSWORD_ENV):
        # one process (--dev, tests): `caristudy serve` hashes the password once
        # and hands the hash to every worker (each hashing it would salt it its
        # own way, and the admin session, which includes the hash, would be
        # valid in one worker only)
        from werkzeug.security import generate_password_hash

        override = generate_password_hash(os.environ[ADMIN_PASSWORD_ENV])
    state = AppState(
        db=db, studies=studies, admin_hash_override=override or None,
        enrol_limit=enrol_limit, enrol_window_s=enrol_window_s,
        blinding_key=key, image_names=ImageNames(key),
        pad_lengths=lengths, versions=versions, now=config.get("NOW"))
    try:
        from .pairwise import start_schedulers
        state.asap.update(start_schedulers(db, studies.values()))
    except BaseException:
        state.close()  # the database and any scheduler already started
        raise
    return state



def _init_routes(app: Flask) -> None:
    """The site's own pages (the study list) and the error replies."""
    studies = app.extensions["caristudy"].studies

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
