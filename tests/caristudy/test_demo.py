"""The whole pipeline as a new user runs it: `caristudy demo` on the built-in
data (small images), one participant in a real browser, simulated ones over
HTTP, then export and analysis; the report's counts must equal the number of
participants who finished.  The demo's folder starts with a copy of the run's
one cold build of its stimulus set at another size (tests/caristudy/conftest.py:
the cold build is checked there), so the first run reuses the 60 caricatures
and renders its 72 images.  A second run reuses the cached stimuli.  The
demo stops with its server on SIGINT (also when SIGINT was inherited as
ignored), SIGTERM and SIGHUP.

``python -m tests.caristudy.test_demo --loop 20 [--out DIR]`` runs the
shutdown check 20 times in a row for each signal and start mode (#20).
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pandas as pd
import pytest
import requests

from tests.helpers import CLI, alive, descendants, free_port, port_open
from tests.helpers import CHROMIUM, ignore_sigint
from tests.caristudy.conftest import COLD_BUILD_TIMEOUT_S, seed_stimuli
from tests.study_app.test_browser import Journey, consent_and_demographics, run_pages

SIZE = "160"
pytestmark = [pytest.mark.slow, pytest.mark.browser,
              pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs /usr/bin/chromium")]


class DemoJourney(Journey):
    def start(self, params=""):
        self.page.goto(f"{self.server['link']}{params}")


def read_until_links(proc, timeout=900):
    """Lines the demo prints until it says the study is running."""
    lines, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                raise AssertionError("demo exited early:\n" + "".join(lines))
            continue
        lines.append(line)
        if "Press Ctrl+C" in line:
            return "".join(lines)
    raise AssertionError("demo did not start in time:\n" + "".join(lines))


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory, study_set):
    """The demo's folder, its stimuli starting as a copy of the run's one cold
    build of examples/study.toml at another size (tests/caristudy/conftest.py)."""
    folder = tmp_path_factory.mktemp("demo") / "demo"
    seed_stimuli(study_set, folder / "stimuli")
    return folder


@pytest.mark.timeout(COLD_BUILD_TIMEOUT_S + 600)  # may wait for the run's cold build
def test_demo_serves_the_study_and_the_report_counts_finishers(demo_dir, tmp_path, chromium):
    port = free_port()
    proc = subprocess.Popen(CLI + ["demo", "--out", str(demo_dir), "--size", SIZE, "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out = read_until_links(proc)
        # the 60 caricatures of the seeded set are reused, the 72 images rendered at SIZE
        assert "generated 0, rendered 72, reused 0" in out, out
        link = re.search(r"participant link: (\S+)", out).group(1)
        admin, password = re.search(r"admin link:\s+(\S+)\s+\(password: (\S+)\)", out).groups()
        assert link.startswith(f"http://127.0.0.1:{port}/s/")
        assert (demo_dir / "instance" / "admin_password.txt").read_text().strip() == password

        # one participant in a real browser, by drag and drop
        db = demo_dir / "instance" / "study.db"
        server = {"link": link, "db": db, "stimuli": demo_dir / "stimuli",
                  "url": link.rsplit("/s/", 1)[0]}
        context = chromium.new_context(viewport={"width": 1280, "height": 900})
        page = context.new_page()
        page.set_default_timeout(20000)
        j = DemoJourney(page, server)
        consent_and_demographics(j, "browser1")
        run_pages(j, "drag", screenshots=True)
        assert page.locator("#completion-code").is_visible()
        # the admin page takes the printed password
        page.goto(admin)
        page.fill("input[name=password]", password)
        page.click("button[type=submit]")
        page.wait_for_load_state()
        assert "login" not in page.url
        context.close()

        # two simulated participants through the live server
        r = subprocess.run(CLI + ["simulate", "--url", link, "--participants", "2", "--seed", "3"],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["completed"] == 2
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    assert proc.returncode == 0
    with pytest.raises(requests.RequestException):
        requests.get(link, timeout=2)  # the demo stopped its server

    exported = tmp_path / "export"
    r = subprocess.run(CLI + ["export", "--db", str(db), "--out", str(exported)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = tmp_path / "report"
    r = subprocess.run(CLI + ["analyze", "--data", str(exported), "--out", str(report)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    people = pd.read_csv(exported / "participants.csv")
    finished = int((people.status == "completed").sum())
    stats = json.loads((report / "stats.json").read_text())
    assert finished == 3 == stats["n_participants"]
    assert len(pd.read_csv(exported / "rankings.csv")) == 3 * 12 * len(stats["methods"])
    assert "3 participants entered the analysis" in (report / "report.html").read_text()


def test_second_run_reuses_the_stimuli_and_simulates(demo_dir):
    r = subprocess.run(CLI + ["demo", "--out", str(demo_dir), "--size", SIZE, "--port", str(free_port()),
                              "--simulate", "4", "--exit"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"generated 0, rendered 0", r.stdout), r.stdout
    report = re.search(r"report: (\S+report\.html)", r.stdout).group(1)
    stats = json.loads((Path(report).parent / "stats.json").read_text())
    assert stats["n_participants"] == 3 + 4  # the earlier run's participants are still in the database


# ------------------------------------------------------------------ shutdown
STOP_CASES = [(signal.SIGINT, False), (signal.SIGINT, True), (signal.SIGTERM, True),
              (signal.SIGHUP, False)]
DEMO_STOP_S = 20  # the demo's bound is 10 s for its server; a loaded machine gets more
EXIT_GRACE_S = 3


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")[:200]
    except OSError:
        return "?"


def demo_stops_cleanly(demo_dir, signum, sigint_ignored, to_group=False):
    """Start the demo (stimuli cached), send ``signum`` once it serves, and
    check that it exits 0 within DEMO_STOP_S leaving no process behind."""
    port = free_port()
    proc = subprocess.Popen(CLI + ["demo", "--out", str(demo_dir), "--size", SIZE, "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True,
                            preexec_fn=ignore_sigint if sigint_ignored else None)
    try:
        read_until_links(proc)
        below = descendants(proc.pid)
        assert below and port_open(port), "the demo's server is not running"
        if to_group:
            os.killpg(proc.pid, signum)
        else:
            proc.send_signal(signum)
        code = proc.wait(timeout=DEMO_STOP_S)
        out = proc.stdout.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
    assert code == 0, (signum, sigint_ignored, code, out)
    # helpers that end when the demo's pipes close (multiprocessing's resource
    # tracker) get a moment; a server or worker would keep running
    deadline = time.monotonic() + EXIT_GRACE_S
    while any(alive(pid) for pid in below) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [(pid, _cmdline(pid)) for pid in below if alive(pid)]
    assert not left, f"processes left after {signal.Signals(signum).name}: {left}"
    assert not port_open(port)


@pytest.mark.parametrize("signum,sigint_ignored", STOP_CASES,
                         ids=["SIGINT", "SIGINT-ignored-at-start", "SIGTERM", "SIGHUP"])
def test_demo_stops_with_its_server_on_every_stop_signal(demo_dir, signum, sigint_ignored):
    demo_stops_cleanly(demo_dir, signum, sigint_ignored)


def test_demo_stops_when_its_process_group_is_signalled(demo_dir):
    for _ in range(2):
        demo_stops_cleanly(demo_dir, signal.SIGINT, True, to_group=True)


def _loop(argv=None):
    import argparse
    import tempfile

    parser = argparse.ArgumentParser(description="the demo shutdown check, N times per case")
    parser.add_argument("--loop", type=int, default=20)
    parser.add_argument("--out", default=None, help="demo folder (stimuli are built once)")
    args = parser.parse_args(argv)
    folder = Path(args.out or tempfile.mkdtemp(prefix="caristudy-demo-loop-")) / "demo"
    for signum, ignored in STOP_CASES:
        name = signal.Signals(signum).name + (" (SIGINT ignored at start)" if ignored else "")
        start = time.monotonic()
        for i in range(args.loop):
            demo_stops_cleanly(folder, signum, ignored, to_group=bool(i % 2))
        print(f"{name}: {args.loop} clean stops in a row, {time.monotonic() - start:.0f} s",
              flush=True)


if __name__ == "__main__":
    _loop()
