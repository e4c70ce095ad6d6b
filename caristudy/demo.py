"""`caristudy demo`: the whole pipeline on the built-in data.

Samples the 12 study identities, generates every method, renders the blinded
stimulus set, starts the study server on 127.0.0.1 and prints the participant
and admin links (the admin password is generated once and kept only in the
demo's instance folder).  ``--simulate N`` then sends N simulated participants
through the live server, exports their answers and writes the analysis report.
Everything is cached: a second run reuses the stimuli and starts in seconds.
"""
from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import click

from caristudy_common.errors import BadInput
from caristudy_common.paths import repo_root

from .processes import Stopped, start_child, stop_child, stop_on_signals

SERVER_START_TIMEOUT_S = 90
PASSWORD_FILE = "admin_password.txt"


@click.command()
@click.option("--out", default="demo", show_default=True, type=click.Path(file_okay=False),
              help="Folder for the stimuli, the study file, the database and the results.")
@click.option("--port", default=8000, show_default=True, type=click.IntRange(1, 65535),
              help="Port of the study server (the next free one if it is taken).")
@click.option("--size", default=768, show_default=True, type=click.IntRange(64, 4096),
              help="Stimulus image size in px.")
@click.option("--simulate", "n_simulated", default=0, type=click.IntRange(0, 100000),
              help="Run N simulated participants through the live server, then export and analyse.")
@click.option("--prefer", default=None,
              help="Simulated participants prefer this method (default: no preference).")
@click.option("--exit", "exit_after", is_flag=True,
              help="Stop the server when done instead of serving until Ctrl+C.")
@click.option("--workers", default=None, type=int, help="Stimulus build worker processes.")
def demo(out, port, size, n_simulated, prefer, exit_after, workers):
    """Build the default stimulus set and start the study (optionally simulate N participants)."""
    # SIGINT (even if inherited as ignored), SIGTERM and SIGHUP stop the demo
    # and its server, within SHUTDOWN_TIMEOUT_S
    with stop_on_signals():
        try:
            _demo(out, port, size, n_simulated, prefer, exit_after, workers)
        except Stopped as exc:
            click.echo(f"\nstopped ({exc})")


def _demo(out, port, size, n_simulated, prefer, exit_after, workers):
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    instance = out / "instance"
    instance.mkdir(exist_ok=True)
    db = instance / "study.db"

    methods = _build_stimuli(out / "stimuli", size, workers)
    study_file = _write_study(out, methods)
    slug = tomllib.loads(study_file.read_text())["slug"]
    password = _admin_password(instance, db)

    port = _free_port(port)
    server = _start_server(study_file, db, port, instance)
    base = f"http://127.0.0.1:{port}"
    stop_with = signal.SIGTERM
    try:
        _wait_until_up(f"{base}/s/{slug}/", server, instance)
        click.echo("")
        click.echo(f"participant link: {base}/s/{slug}/")
        click.echo(f"admin link:       {base}/admin/   (password: {password})")
        click.echo(f"admin password stored in {instance / PASSWORD_FILE}; database {db}")
        if n_simulated:
            _simulate_and_analyse(f"{base}/s/{slug}/", n_simulated, prefer, out, db, slug)
        if exit_after:
            return
        click.echo("")
        click.echo("The study is running. Press Ctrl+C to stop the server.", nl=True)
        sys.stdout.flush()
        server.wait()
        raise RuntimeError(f"the study server exited (code {server.returncode}); "
                           f"see {instance / 'server.log'}")
    except Stopped as exc:
        stop_with = exc.signum  # forwarded: the server handles all three
        click.echo("\nstopping the server")
        raise
    finally:
        stop_child(server, stop_with)


def _build_stimuli(folder: Path, size: int, workers) -> list:
    from stimuli.build import build_set
    from stimuli.config import load_config

    click.echo(f"building the stimulus set in {folder} (cached: a rebuild only redoes what changed)")
    # the example study file's [build] table is the demo's stimulus configuration
    config = load_config(repo_root() / "examples" / "study.toml", size=size)
    report = build_set(config, folder, workers=workers, progress=True)
    for line in report.summary():
        click.echo(line)
    identities = {c.identity for c in report.cells}
    usable = [m for m in config.methods
              if m != "original" and all(any(c.identity == i and c.method == m and c.file and
                                             c.status != "failed" for c in report.cells)
                                         for i in identities)]
    if not usable:
        raise BadInput("no caricature method produced images for every identity; see above")
    missing = [m for m in config.methods if m not in usable and m != "original"]
    if missing:
        click.echo(f"the study runs without {', '.join(missing)} (not produced for every identity)")
    return usable


def _write_study(out: Path, methods: list) -> Path:
    import tomli_w

    example = repo_root() / "examples" / "study.toml"
    data = tomllib.loads(example.read_text())
    data["stimuli"] = "stimuli"
    data["methods"] = methods
    path = out / "study.toml"
    path.write_text("# written by `caristudy demo` from examples/study.toml\n" + tomli_w.dumps(data))
    return path


def _admin_password(instance: Path, db: Path) -> str:
    from werkzeug.security import generate_password_hash

    from study_app.db import make_engine, upgrade
    from study_app.settings import set_admin_password_hash

    pw_file = instance / PASSWORD_FILE
    if pw_file.exists():
        password = pw_file.read_text().strip()
    else:
        password = secrets.token_urlsafe(12)
        pw_file.write_text(password + "\n")
        pw_file.chmod(0o600)
    engine = make_engine(str(db))
    upgrade(engine)
    set_admin_password_hash(engine, generate_password_hash(password))
    engine.dispose()
    return password


def _free_port(port: int) -> int:
    for candidate in range(port, min(port + 50, 65536)):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", candidate))
                return candidate
            except OSError:
                continue
    raise BadInput(f"no free port on 127.0.0.1 between {port} and {port + 49}")


def _start_server(study_file: Path, db: Path, port: int, instance: Path) -> subprocess.Popen:
    """``caristudy serve`` in a process group of its own, stopped when the demo is."""
    # plain http on 127.0.0.1 (so no Secure cookies), and the simulated
    # participants all come from this one address (so no enrolment limit)
    cmd = [sys.executable, "-m", "caristudy.cli", "serve", "--study", str(study_file),
           "--db", str(db), "--host", "127.0.0.1", "--port", str(port), "--workers", "2",
           "--threads", "4", "--insecure-cookies", "--enrol-limit", "0"]
    with open(instance / "server.log", "ab") as log:
        return start_child(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ))


def _wait_until_up(url: str, server: subprocess.Popen, instance: Path) -> None:
    import requests

    deadline = time.monotonic() + SERVER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            tail = (instance / "server.log").read_text(errors="replace")[-2000:]
            raise RuntimeError(f"the study server exited (code {server.returncode}):\n{tail}")
        try:
            if requests.get(url, timeout=2).status_code == 200:
                return
        except requests.RequestException:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"the study server did not answer at {url} within {SERVER_START_TIMEOUT_S} s")


def _simulate_and_analyse(url: str, n: int, prefer, out: Path, db: Path, slug: str) -> None:
    from analysis.pipeline import analyze
    from analysis.preference import PreferenceModel
    from study_app.export import export
    from caristudy.simulator import run

    model = PreferenceModel.planted(prefer) if prefer else PreferenceModel.uniform()
    click.echo(f"simulating {n} participants through {url} ...")
    summary = run(url, participants=n, concurrency=min(8, n), seed=0, model=model,
                  stimuli=out / "stimuli", progress=True)
    click.echo(f"{summary['completed']} participants completed, "
               f"{summary['answers_acknowledged']} answers stored")
    results = out / "results"
    export(str(db), results / "export", study=slug)
    analyze(data_dir=results / "export", out=results / "report")
    click.echo(f"exported answers: {results / 'export'}")
    click.echo(f"report: {results / 'report' / 'report.html'}  (statistics: {results / 'report' / 'stats.json'})")


