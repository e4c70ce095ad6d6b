"""``caristudy serve``, ``caristudy admin ...`` and ``caristudy export``."""
from __future__ import annotations

import ipaddress
import os
import socket
import sys

import click

from caristudy_common.errors import BadInput

from study_app.constants import DATABASE_URL_ENV, MIN_PASSWORD_LENGTH

# Granian runs the WSGI app on blocking threads: with one per worker a request
# never waits for another's Python code (the GIL), and on two cores two
# workers x 1 thread served the most answers per second (benchmarks/server.py)
SERVE_THREADS = 1
DB_HELP = "SQLAlchemy URL or SQLite file path (default: $DATABASE_URL or study.db)"


def _db(db):
    return db or os.environ.get(DATABASE_URL_ENV) or "study.db"


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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
@click.option("--secure-cookies/--insecure-cookies", default=None,
              help="Secure flag on cookies (default: on, except on a loopback address, "
                   "where the site is reached over plain http)")
@click.option("--dev", is_flag=True, help="Flask's single-process development server instead of Granian")
def serve(studies, db, host, port, stimuli, workers, threads, secure_cookies, dev):
    """Run the study server (Granian, a WSGI server with its HTTP layer in
    Rust) for one or more study files."""
    from study_app.app import load_studies
    from study_app.db import make_engine, upgrade

    url = _db(db)
    loaded = load_studies(studies, stimuli)  # BadInput before anything starts
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    _check_port(host, port)
    secure = (not _loopback(host)) if secure_cookies is None else secure_cookies
    config = {"DATABASE_URL": url, "STUDIES": list(loaded.values()), "MIGRATE": False,
              "SESSION_COOKIE_SECURE": secure}
    for slug, study in loaded.items():
        click.echo(f"study {study.title!r}: http://{host}:{port}/s/{slug}/ "
                   f"({len(study.stimuli.images)} images from {study.stimuli.root})")
    click.echo(f"admin: http://{host}:{port}/admin/   database: {url}")
    from study_app.app import config_environment, create_app

    if dev:
        create_app(config).run(host=host, port=port, threaded=True)
        return
    # the workers build the same app with serve_app() (create_app()) from the environment
    from study_app.db import database_url

    os.environ.update(config_environment(database_url(url), studies, stimuli, MIGRATE=False,
                                         SESSION_COOKIE_SECURE=secure))
    from granian import Granian
    from granian.constants import Interfaces, RuntimeModes

    Granian("study_app.app:serve_app", factory=True, interface=Interfaces.WSGI, address=host,
            port=port, workers=workers, blocking_threads=threads,
            runtime_mode=RuntimeModes.st, respawn_failed_workers=True,
            log_access=False).serve()


@click.group()
def admin():
    """Administration: the admin password and the database schema."""


@admin.command("set-password")
@click.option("--db", default=None, help=DB_HELP)
@click.option("--password-stdin", is_flag=True, help="read the password from standard input")
def set_password(db, password_stdin):
    """Set the password of the admin pages (stored as a scrypt hash)."""
    from werkzeug.security import generate_password_hash

    from study_app.app import PASSWORD_SETTING, set_setting
    from study_app.db import make_engine, upgrade

    if password_stdin:
        password = sys.stdin.readline().rstrip("\r\n")
    else:
        password = click.prompt("New admin password", hide_input=True,
                                confirmation_prompt=True)
    if len(password) < MIN_PASSWORD_LENGTH:
        raise BadInput(f"the password must have at least {MIN_PASSWORD_LENGTH} characters")
    engine = make_engine(_db(db))
    upgrade(engine)
    set_setting(engine, PASSWORD_SETTING, generate_password_hash(password))
    click.echo("admin password set; running servers pick it up at the next login")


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
              help="also participants in progress, withdrawn or excluded")
@click.option("--study", default=None, help="only this study slug")
def export(db, out, include_all, study):
    """Write rankings.csv, likert.csv and participants.csv."""
    from study_app.export import load_tables, write_csvs

    tables = load_tables(db, include_all=include_all, study=study)
    paths = write_csvs(tables, out)
    for name, path in paths.items():
        click.echo(f"{path}: {len(tables[name])} rows")
