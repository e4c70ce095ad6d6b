"""``caristudy serve``, ``caristudy admin ...`` and ``caristudy export``."""
from __future__ import annotations

import os
import socket
import sys

import click

from caristudy_common.errors import BadInput

from caristudy.processes import SHUTDOWN_TIMEOUT_S

from study_app.constants import (ADMIN_PASSWORD_ENV, ADMIN_PASSWORD_HASH_ENV, DATABASE_URL_ENV,
                                 ENROL_LIMIT, ENROL_LIMIT_ENV, ENROL_WINDOW_S,
                                 MIN_PASSWORD_LENGTH, SQLITE_SYNCHRONOUS_ENV, TRUSTED_PROXIES_ENV)

# Granian runs the WSGI app on blocking threads: with one per worker a request
# never waits for another's Python code (the GIL), and on two cores two
# workers x 1 thread served the most answers per second (benchmarks/server.py)
SERVE_THREADS = 1
# Connections the server holds open at once, all workers together.  Granian's
# defaults (backlog 1,024, backpressure = backlog / workers) cap the
# *connections* a worker serves, idle keep-alive ones included: past ~1,000
# participants in browsers, newcomers waited in the accept queue for minutes
# (p99 21 s at 1,500, 322 s at 3,000).  An idle connection costs a worker a
# few kB and no CPU (docs/deployment.md measures 3,000 at once), so the cap is
# the open-file limit's business, not the request queue's.
SERVE_MAX_CONNECTIONS = 16384
# the listen() queue of connections not yet accepted (the kernel caps it at
# net.core.somaxconn): a burst of arrivals waits there, not refused
SERVE_BACKLOG = 4096
FD_SPARE = 256  # open files a worker needs besides its connections (database, images, logs)
DB_HELP = "SQLAlchemy URL or SQLite file path (default: $DATABASE_URL or study.db)"


def _db(db):
    return db or os.environ.get(DATABASE_URL_ENV) or "study.db"


def _env_int(value, env: str, default: int) -> int:
    """An option's value, else the environment variable's, else ``default``."""
    if value is not None:
        return value
    text = os.environ.get(env, "").strip()
    if not text:
        return default
    try:
        number = int(text)
    except ValueError:
        raise BadInput(f"${env} must be a whole number, got {text!r}") from None
    if number < 0:
        raise BadInput(f"${env} must be 0 or more, got {number}")
    return number


def _check_port(host: str, port: int) -> None:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            raise BadInput(f"cannot listen on {host}:{port}: {exc.strerror}") from None


@click.command()
@click.option("--study", "studies", multiple=True, required=True, type=click.Path(),
              help="study TOML file; repeat to run several studies side by side")
@click.option("--db", default=None, help=DB_HELP)
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=8000, show_default=True, type=click.IntRange(1, 65535))
@click.option("--stimuli", default=None, type=click.Path(),
              help="stimulus folder replacing the study file's `stimuli` (one study only)")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(1, 64),
              help="server worker processes")
@click.option("--threads", default=SERVE_THREADS, show_default=True, type=click.IntRange(1, 64),
              help="threads per worker running the app (Granian's blocking threads)")
@click.option("--max-connections", default=SERVE_MAX_CONNECTIONS, show_default=True,
              type=click.IntRange(16, 10**6),
              help="connections held open at once, all workers together (idle keep-alive "
                   "ones included); the open-file limit is raised to fit")
@click.option("--backlog", default=SERVE_BACKLOG, show_default=True,
              type=click.IntRange(128, 65535),
              help="connections waiting to be accepted (capped by net.core.somaxconn)")
@click.option("--secure-cookies/--insecure-cookies", default=True, show_default=True,
              help="Secure flag on the cookies, and HSTS: the site is reached over HTTPS "
                   "(directly or through a TLS proxy). --insecure-cookies for plain-http "
                   "local use only")
@click.option("--trusted-proxies", default=None, type=click.IntRange(0, 10),
              help="how many reverse proxies in front set X-Forwarded-For/-Proto/-Host "
                   f"(default: ${TRUSTED_PROXIES_ENV} or 0: the headers are ignored)")
@click.option("--enrol-limit", default=None, type=click.IntRange(0, 10**6),
              help=f"enrolments per client address per {ENROL_WINDOW_S // 60} minutes "
                   f"(default: ${ENROL_LIMIT_ENV} or {ENROL_LIMIT}; 0: no limit)")
@click.option("--sqlite-synchronous", default=None,
              type=click.Choice(["NORMAL", "FULL", "EXTRA"], case_sensitive=False),
              help="SQLite durability: NORMAL survives a server crash, FULL also a power "
                   f"cut (default: ${SQLITE_SYNCHRONOUS_ENV} or NORMAL)")
@click.option("--instance", default=None, type=click.Path(file_okay=False),
              help="instance folder holding the blinding key (created at the first start; "
                   "default: $CARISTUDY_INSTANCE or the app's instance folder)")
@click.option("--new-version", is_flag=True,
              help="a study whose design differs from the one recorded in the database "
                   "starts a new design version (without it, such a restart is refused, "
                   "naming what changed)")
@click.option("--dev", is_flag=True, help="Flask's single-process development server instead of Granian")
def serve(studies, db, host, port, stimuli, workers, threads, max_connections, backlog,
          secure_cookies, trusted_proxies, enrol_limit, sqlite_synchronous, instance, new_version,
          dev):
    """Run the study server (Granian, a WSGI server with its HTTP layer in
    Rust) for one or more study files.  SIGINT, SIGTERM and SIGHUP stop it
    and its workers."""
    url = _db(db)
    loaded, instance, versions = _prepare(url, studies, stimuli, instance, new_version)
    _check_port(host, port)
    values = {"TRUSTED_PROXIES": _env_int(trusted_proxies, TRUSTED_PROXIES_ENV, 0),
              "ENROL_LIMIT": _env_int(enrol_limit, ENROL_LIMIT_ENV, ENROL_LIMIT),
              "SQLITE_SYNCHRONOUS": (sqlite_synchronous or os.environ.get(SQLITE_SYNCHRONOUS_ENV)
                                     or "NORMAL").upper(),
              "INSTANCE_PATH": instance}
    _hash_admin_password()
    config = {"DATABASE_URL": url, "STUDIES": list(loaded.values()), "MIGRATE": False,
              "SESSION_COOKIE_SECURE": secure_cookies, **values}
    _announce(loaded, versions, host, port, url, instance)
    from study_app.app import config_environment, create_app

    if dev:
        _serve_dev(create_app(config), host, port)
        return
    # the workers build the same app with serve_app() (create_app()) from the environment
    from study_app.db import database_url

    os.environ.update(config_environment(database_url(url), studies, stimuli, MIGRATE=False,
                                         SESSION_COOKIE_SECURE=secure_cookies, **values))
    _serve_granian(host, port, workers, threads, max_connections, backlog)


def _prepare(url: str, studies, stimuli, instance, new_version: bool):
    """(slug -> study, the instance folder, slug -> design version): the study
    files loaded, the blinding key made and the database upgraded, before
    anything starts (BadInput for a bad study file or a refused design change)."""
    from study_app.app import load_studies
    from study_app.blinding import default_instance_path, load_key
    from study_app.db import make_engine, upgrade

    loaded = load_studies(studies, stimuli)  # BadInput before anything starts
    instance = os.path.abspath(instance) if instance else str(default_instance_path())
    load_key(instance)  # made here once, read by every worker
    engine = make_engine(url)
    upgrade(engine)
    try:
        versions = _record_versions(engine, loaded.values(), new_version)
    finally:
        engine.dispose()
    return loaded, instance, versions


def _hash_admin_password() -> None:
    """$CARISTUDY_ADMIN_PASSWORD replaced by its hash, for every worker to read."""
    if os.environ.get(ADMIN_PASSWORD_ENV) and not os.environ.get(ADMIN_PASSWORD_HASH_ENV):
        # hashed once, here: every worker gets the same hash (each hashing the
        # password would salt it its own way, and an admin session, which is
        # bound to the hash, would be valid in one worker only: random logouts)
        from werkzeug.security import generate_password_hash

        os.environ[ADMIN_PASSWORD_HASH_ENV] = generate_password_hash(
            os.environ.pop(ADMIN_PASSWORD_ENV))


def _announce(loaded: dict, versions: dict, host: str, port: int, url: str,
              instance: str) -> None:
    """Where each study, the admin pages, the database and the blinding key are."""
    from study_app.blinding import KEY_FILE

    for slug, study in loaded.items():
        click.echo(f"study {study.title!r}: http://{host}:{port}/s/{slug}/ "
                   f"({len(study.stimuli.images)} images from {study.stimuli.root}; "
                   f"design version {versions[slug]})")
    click.echo(f"admin: http://{host}:{port}/admin/   database: {url}")
    click.echo(f"blinding key: {os.path.join(instance, KEY_FILE)} (keep it with the database: "
               "with it, the database reproduces every participant's plan)")


def _serve_granian(host: str, port: int, workers: int, threads: int, max_connections: int,
                   backlog: int) -> None:
    """Granian serving the app the environment describes until SIGINT, SIGTERM or SIGHUP."""
    from granian import Granian
    from granian.constants import Interfaces, RuntimeModes

    per_worker = _connection_budget(max_connections, workers)
    # backpressure: in Granian 2.8 the connections a worker serves at once
    server = Granian("study_app.app:serve_app", factory=True, interface=Interfaces.WSGI,
                     address=host, port=port, workers=workers, blocking_threads=threads,
                     runtime_mode=RuntimeModes.st, respawn_failed_workers=True,
                     backlog=backlog, backpressure=per_worker,
                     log_access=False, workers_kill_timeout=int(SHUTDOWN_TIMEOUT_S))
    # Granian stops on SIGINT and SIGTERM (its own handlers, installed even when
    # SIGINT was inherited as ignored) and kills workers that do not stop in
    # time; SIGHUP would respawn the workers: here it stops the server too
    server.signal_handler_reload = server.signal_handler_interrupt
    server.serve()


def _record_versions(engine, studies, new_version: bool) -> dict:
    """slug -> the design version each study is served as (study_app.versions);
    a changed design without ``new_version`` raises BadInput naming what changed."""
    from study_app.versions import record_version

    out = {}
    for study in studies:
        out[study.slug], note = record_version(engine, study, new_version=new_version)
        if note:
            click.echo(note, err=True)
    return out


def _connection_budget(max_connections: int, workers: int) -> int:
    """Connections per worker; lifts the soft open-file limit (inherited by
    the workers) to hold them, and says so when the hard limit is lower."""
    import resource

    per_worker = -(-max_connections // workers)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = per_worker + FD_SPARE
    if soft != resource.RLIM_INFINITY and soft < want:
        new = want if hard == resource.RLIM_INFINITY else min(want, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        if new < want:
            per_worker = max(16, new - FD_SPARE)
            click.echo(f"open-file limit {hard} (ulimit -Hn): at most {per_worker} connections "
                       f"per worker", err=True)
    return per_worker


def _serve_dev(app, host: str, port: int) -> None:
    """Werkzeug's development server until SIGINT, SIGTERM or SIGHUP."""
    from werkzeug.serving import make_server

    from caristudy.processes import serve_until_stopped

    try:
        got = serve_until_stopped(
            lambda: make_server(host, port, app, threaded=True),
            on_ready=lambda _: click.echo(f" * development server on http://{host}:{port} (Ctrl+C to stop)"))
    finally:
        app.extensions["caristudy"].close()
    click.echo(f"stopped ({got or 'server ended'})")


@click.group()
def admin():
    """Administration: the admin password and the database schema."""


@admin.command("set-password")
@click.option("--db", default=None, help=DB_HELP)
@click.option("--password-stdin", is_flag=True, help="read the password from standard input")
def set_password(db, password_stdin):
    """Set the password of the admin pages (stored as a scrypt hash)."""
    from werkzeug.security import generate_password_hash

    from study_app.db import make_engine, upgrade
    from study_app.settings import set_admin_password_hash

    if password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        password = click.prompt("New admin password", hide_input=True,
                                confirmation_prompt=True)
    if len(password) < MIN_PASSWORD_LENGTH:
        raise BadInput(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    engine = make_engine(_db(db))
    upgrade(engine)
    set_admin_password_hash(engine, generate_password_hash(password))
    engine.dispose()
    click.echo("admin password set; running servers pick it up at once "
               "(sessions of the old password end)")


@admin.command("migrate")
@click.option("--db", default=None, help=DB_HELP)
def migrate(db):
    """Create or upgrade the database schema (Alembic)."""
    from study_app.db import current_revision, make_engine, upgrade

    engine = make_engine(_db(db))
    upgrade(engine)
    click.echo(f"database at revision {current_revision(engine)}")


@click.command()
@click.option("--db", required=True, help="SQLAlchemy URL or SQLite file path")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="output folder")
@click.option("--all", "include_all", is_flag=True,
              help="also participants in progress, withdrawn, excluded or timed out")
@click.option("--include-pilot", is_flag=True,
              help="also the admins' pilot walks through the study (participants.csv: pilot)")
@click.option("--study", default=None, help="only this study slug")
def export(db, out, include_all, include_pilot, study):
    """Write rankings.csv, likert.csv, participants.csv and datapackage.json.

    datapackage.json (a Frictionless Data Package) gives each CSV's table
    schema and, under "design", the study's methods, statements and scale,
    as the server recorded them when it started; "versions" each design
    version's, "conditions" the between-subject conditions.  Every CSV has
    study_version (and condition, for a study with conditions) after the
    contract's columns."""
    from study_app.export import load_tables, recorded_designs, write_csvs, write_datapackage
    from study_app.versions import recorded_versions

    tables = load_tables(db, include_all=include_all, study=study, include_pilot=include_pilot)
    paths = write_csvs(tables, out)
    for name, path in paths.items():
        click.echo(f"{path}: {len(tables[name])} rows")
    designs = recorded_designs(db)
    from study_app.db import make_engine

    engine = make_engine(db)
    try:
        versions = recorded_versions(engine)
    finally:
        engine.dispose()
    package = write_datapackage(tables, out, designs, study, versions=versions)
    slugs = [study] if study else sorted(set(tables["participants"]["study"])) or sorted(designs)
    missing = [s for s in slugs if s not in designs]
    note = (f" (no design recorded for {', '.join(missing)}: serve the study with this "
            "version once to record it)" if missing else "")
    click.echo(f"{package}: data package{note}")
