"""The deployment of docs/deployment.md, run for real: nginx (deploy/nginx.conf)
in front of two ``caristudy serve`` processes on one PostgreSQL server.  One
app server is SIGKILLed mid-run; the participants carry on through the other
and every acknowledged answer is stored once."""
from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import text

from caristudy.simulator import run
from study_app import make_engine
from tests.helpers import free_port

from .live import LiveServer

ROOT = Path(__file__).resolve().parents[2]
TEMPLATE = ROOT / "deploy" / "nginx.conf"
NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)

pytestmark = pytest.mark.postgres


def render_nginx_conf(prefix: Path, listen: str, upstream_ports) -> str:
    """deploy/nginx.conf with its placeholders filled."""
    upstreams = "\n".join(f"        server 127.0.0.1:{p} max_fails=1 fail_timeout=5s;"
                          for p in upstream_ports)
    conf = (TEMPLATE.read_text().replace("@PREFIX@", str(prefix))
            .replace("@LISTEN@", listen).replace("@UPSTREAMS@", upstreams))
    left = re.findall(r"@[A-Z_]+@", conf)
    if left:
        raise ValueError(f"deploy/nginx.conf has placeholders this test does not fill: {left}")
    return conf


class Nginx:
    """nginx in the foreground (``daemon off``) on a free loopback port, its
    prefix, logs and temp folders under ``folder``; no root-owned path."""

    def __init__(self, folder: Path, upstream_ports):
        self.prefix = folder
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.conf = folder / "nginx.conf"
        folder.mkdir(parents=True, exist_ok=True)
        self.conf.write_text(render_nginx_conf(folder, f"127.0.0.1:{self.port}", upstream_ports))
        self.proc = None

    def start(self, timeout=15):
        # -e: the error log before the config is read (else a root-owned default path)
        self.proc = subprocess.Popen([NGINX, "-p", str(self.prefix), "-c", str(self.conf),
                                      "-e", str(self.prefix / "error.log")],
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                log = (self.prefix / "error.log").read_text(errors="replace") \
                    if (self.prefix / "error.log").exists() else ""
                raise RuntimeError(f"nginx exited: {self.proc.stdout.read().decode()}{log}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1):
                    return self
            except OSError:
                time.sleep(0.05)
        self.stop()
        raise RuntimeError("nginx did not start")

    def stop(self):
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)  # fast shutdown, workers included
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()

    def upstream_log(self):
        """``(status, upstream_addr)`` of every request nginx logged."""
        out = []
        for line in (self.prefix / "access.log").read_text().splitlines():
            status = int(line.split('" ', 1)[1].split()[0])
            out.append((status, line.split("upstream=", 1)[1].split(" upstream_status=")[0]))
        return out


def stored(url):
    with make_engine(url).connect() as conn:
        return [tuple(r) for r in conn.execute(text(
            "select p.public_id, a.trial_id, a.submission_id from answers a "
            "join participants p on p.id = a.participant_id")).all()]


@pytest.mark.skipif(NGINX is None, reason="nginx not installed (scripts/setup.sh installs "
                                          "nginx-light)")
def test_nginx_two_app_servers_one_postgres_survive_a_killed_server(
        tmp_path, study_file, postgres_url):
    servers = [LiveServer(study_file, postgres_url, workers=1,
                          args=("--trusted-proxies", "1")) for _ in range(2)]
    nginx = None
    try:
        for s in servers:  # one after the other: the first migrates the schema
            s.start()
        nginx = Nginx(tmp_path / "nginx", [s.port for s in servers]).start()
        n, answers_each = 60, 19
        result = {}
        sim = threading.Thread(target=lambda: result.update(run(
            nginx.url + "/s/pilot/", participants=n, arrival_rate=15, think=(0.05, 0.15),
            seed=19, retry_for=30)))
        sim.start()
        deadline = time.monotonic() + 60
        while len(stored(postgres_url)) < n * answers_each // 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        killed, survivor = servers
        before = len(nginx.upstream_log())
        killed.kill()  # SIGKILL, Granian's main process and its worker: replies in flight lost
        sim.join(120)
        assert not sim.is_alive()
        log = nginx.upstream_log()
    finally:
        if nginx:
            nginx.stop()
        for s in servers:
            s.stop()
    assert result["errors"] == [] and result["completed"] == n
    rows = stored(postgres_url)
    assert len(rows) == n * answers_each == result["answers_acknowledged"]
    assert sorted(rows) == sorted(result["acknowledged"])  # 0 lost, 0 duplicated
    dead, alive = f"127.0.0.1:{killed.port}", f"127.0.0.1:{survivor.port}"
    served_by = [u.split(", ")[-1] for _, u in log]  # the upstream that answered
    assert served_by[:before].count(dead) > 20 and served_by[:before].count(alive) > 20
    # after the kill the survivor answered every request: nginx tried the dead
    # one at most until it was marked failed, then went on to the other
    # (at most one request per participant was in flight at the kill)
    after = log[before + 2 * n:]
    assert len(after) > n and all(u.split(", ")[-1] == alive for _, u in after)
    assert all(status < 500 for status, _ in after)
    # nor did an app server fail a request (concurrent enrolments on two
    # servers raced for a participant number: psycopg's IntegrityError was a 500)
    assert [status for status, _ in log if status == 500] == []
    # the participants waiting on the killed server were sent on: its address
    # then another in one request's upstream list
    assert any(u.startswith(dead + ", ") for _, u in log[before:])


ASAP_STUDY = """slug = "asap"
title = "Which caricature is better?"
stimuli = "{stimuli}"
seed = 4
demographics = false
statements = []

[part1]
task = "pairwise"
design = "asap"
pairs = {pairs}
"""


@pytest.mark.skipif(NGINX is None, reason="nginx not installed (scripts/setup.sh installs "
                                          "nginx-light)")
def test_nginx_two_app_servers_one_postgres_serve_one_asap_study(
        tmp_path, stimulus_dir, postgres_url):
    """Issue #34: an asap pairwise study behind nginx on two app servers and one
    PostgreSQL: every trial gets exactly one pair from the shared slot counter,
    no answer is lost or duplicated, and the state both servers serve from is
    the one the stored answers give (a server started afresh rebuilds it)."""
    from study_app.db import Database
    from study_app.pairwise import AsapScheduler
    from study_app.study import load_study

    n, pairs = 30, 8
    study_file = tmp_path / "asap.toml"
    study_file.write_text(ASAP_STUDY.format(stimuli=stimulus_dir, pairs=pairs))
    servers = [LiveServer(study_file, postgres_url, workers=1,
                          args=("--trusted-proxies", "1")) for _ in range(2)]
    nginx = None
    try:
        for s in servers:
            s.start()
        nginx = Nginx(tmp_path / "nginx", [s.port for s in servers]).start()
        result = run(nginx.url + "/s/asap/", participants=n, arrival_rate=20,
                     think=(0.05, 0.15), seed=34, retry_for=30)
        log = nginx.upstream_log()
    finally:
        if nginx:
            nginx.stop()
        for s in servers:
            s.stop()
    assert result["errors"] == [] and result["completed"] == n
    rows = stored(postgres_url)
    assert len(rows) == n * pairs == result["answers_acknowledged"]
    assert sorted(rows) == sorted(result["acknowledged"])  # 0 lost, 0 duplicated
    served_by = {u.split(", ")[-1] for _, u in log}
    assert served_by == {f"127.0.0.1:{s.port}" for s in servers}
    with make_engine(postgres_url).connect() as conn:
        slots = conn.execute(text("select next from pairwise_slots where study = 'asap'")).scalar()
        items = conn.execute(text(
            "select t.id, count(*) from trials t join trial_items i on i.trial_id = t.id "
            "join participants p on p.id = t.participant_id where p.study = 'asap' "
            "and i.position > 0 group by t.id")).all()
    # one slot per assigned trial, across both servers; each trial exactly one pair
    assert slots == n * pairs and len(items) == n * pairs
    assert {c for _, c in items} == {2}
    study = load_study(study_file)
    with Database.open(postgres_url) as db:
        a, b = AsapScheduler(db, study, start=False), AsapScheduler(db, study, start=False)
    assert a.posterior_now.n_answers == n * pairs and a.batch == b.batch
