"""Fixtures of the study app tests: a stimulus set, study files, an app."""
from __future__ import annotations

import textwrap

import pytest

from study_app import create_app
from study_app.app import close_app

from .stimuli_factory import build_set


@pytest.fixture(scope="session")
def stimulus_dir(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("stimuli"))


def write_study(folder, stimuli, *, slug="pilot", extra="", attention=True):
    att = textwrap.dedent("""
        [attention]
        instructed_item = true
        instructed_answer = 2
        repeat_trial = true
        """) if attention else ""
    text = textwrap.dedent(f"""
        slug = "{slug}"
        title = "Caricature pilot"
        description = "Rank and rate caricatures."
        stimuli = "{stimuli}"
        {"" if "trials =" in extra else "trials = 12"}
        {"" if "seed =" in extra else "seed = 7"}
        {extra}

        [consent]
        text = "Do you agree?"

        [[statements]]
        id = "identity"
        text = "They preserve the identity of the person"
        [[statements]]
        id = "expected"
        text = "They correspond to what would be expected of a caricature"
        [[statements]]
        id = "like"
        text = "I like the results"
        """) + att
    path = folder / f"{slug}.toml"
    path.write_text(text)
    return path


@pytest.fixture
def study_file(tmp_path, stimulus_dir):
    return write_study(tmp_path, stimulus_dir)


@pytest.fixture
def db_path(tmp_path):
    return tmp_path / "study.db"


@pytest.fixture
def make_app():
    """``create_app`` whose apps are closed (threads, files, connections) after the test."""
    made = []

    def make(config):
        made.append(create_app(config))
        return made[-1]

    yield make
    for app in made:
        close_app(app)


@pytest.fixture
def app(study_file, db_path, make_app):
    return make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                     "TESTING": True, "SESSION_COOKIE_SECURE": False})


@pytest.fixture
def client(app):
    return app.test_client()


# ------------------------------------------------------------------ PostgreSQL
PG_BIN = "/usr/lib/postgresql/15/bin"


@pytest.fixture(scope="session")
def postgres_server():
    """A throw-away PostgreSQL 15 server on 127.0.0.1 (skips without the binaries)."""
    import os
    import shutil
    import subprocess
    import tempfile
    from pathlib import Path

    from tests.helpers import free_port

    if not Path(PG_BIN, "initdb").exists():
        pytest.skip(f"PostgreSQL binaries not found in {PG_BIN} (apt-get install postgresql)")
    as_root = os.geteuid() == 0
    if as_root and not shutil.which("runuser"):
        pytest.skip("running as root needs runuser to start PostgreSQL as user postgres")
    prefix = ["runuser", "-u", "postgres", "--"] if as_root else []
    # not under pytest's tmp folder: that one is private to root
    data = Path(tempfile.mkdtemp(prefix="caristudy-pg-"))
    if as_root:
        shutil.chown(data, "postgres", "postgres")
    port = free_port()
    subprocess.run(prefix + [f"{PG_BIN}/initdb", "-D", str(data / "db"), "-A", "trust",
                             "-U", "postgres", "-E", "UTF8", "--no-sync"],
                   check=True, capture_output=True)
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {data} -c fsync=off -c max_connections=200"
    subprocess.run(prefix + [f"{PG_BIN}/pg_ctl", "-D", str(data / "db"), "-o", opts, "-w",
                             "-l", str(data / "server.log"), "start"],
                   check=True, capture_output=True)
    try:
        yield {"host": "127.0.0.1", "port": port}
    finally:
        subprocess.run(prefix + [f"{PG_BIN}/pg_ctl", "-D", str(data / "db"), "-m", "immediate",
                                 "-w", "stop"], capture_output=True)
        shutil.rmtree(data, ignore_errors=True)


@pytest.fixture
def postgres_url(postgres_server):
    """A fresh, empty database on the test server."""
    import uuid

    import psycopg

    name = f"t_{uuid.uuid4().hex[:12]}"
    admin = f"host={postgres_server['host']} port={postgres_server['port']} user=postgres dbname=postgres"
    with psycopg.connect(admin, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"postgresql://postgres@{postgres_server['host']}:{postgres_server['port']}/{name}"
