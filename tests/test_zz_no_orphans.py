"""No process a test started may still be running when the run ends.

``tests/conftest.py`` marks the environment with a run id when pytest starts
(before any test or worker); every process a test starts inherits it, so the
check finds each live process carrying it, even those whose parent died (an
orphan is re-parented and is no longer a child of pytest).  The check runs in
the main pytest process after the whole session, its fixtures and (under
``-n``) its worker processes have ended (``pytest_sessionfinish`` in
tests/conftest.py): whatever still carries the mark then was left behind,
and the run exits 1 naming it.  These tests show that the check can fail.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from tests.helpers import RUN_MARK, alive, marked_processes

ROOT = Path(__file__).resolve().parents[1]


def test_the_check_finds_an_orphan():
    """An orphan (its parent shell exited) carries the run's mark and is found."""
    out = subprocess.run(["bash", "-c", "sleep 60 >/dev/null 2>&1 & echo $!"],
                         capture_output=True, text=True, check=True)
    orphan = int(out.stdout.strip())
    try:
        time.sleep(0.2)
        assert orphan in dict(marked_processes(os.environ[RUN_MARK]))
    finally:
        os.kill(orphan, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while orphan in dict(marked_processes(os.environ[RUN_MARK])) and time.monotonic() < deadline:
        time.sleep(0.05)


PLANTED = '''
import subprocess
def test_leaves_an_orphan(tmp_path):
    out = subprocess.run(["bash", "-c", "sleep 120 >/dev/null 2>&1 & echo $!"],
                         capture_output=True, text=True, check=True)
    open({pidfile!r}, "w").write(out.stdout)
def test_ends_what_it_starts():
    subprocess.run(["sleep", "0.1"], check=True)
'''


def _planted_run(tmp_path, *args):
    """A pytest run of a test file that leaves a ``sleep`` behind, with this
    suite's conftest hooks; returns (result, the orphan's pid)."""
    pidfile = tmp_path / "orphan.pid"
    (tmp_path / "test_planted.py").write_text(PLANTED.format(pidfile=str(pidfile)))
    (tmp_path / "conftest.py").write_text(textwrap.dedent("""
        from tests.conftest import pytest_sessionfinish  # noqa: F401 (the hook; importing it marks the run)
        """))
    env = {k: v for k, v in os.environ.items() if k not in (RUN_MARK, "PYTEST_XDIST_WORKER",
                                                            "PYTEST_XDIST_TESTRUNUID",
                                                            "PYTEST_XDIST_WORKER_COUNT")}
    env["PYTHONPATH"] = str(ROOT)
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "--rootdir", str(tmp_path), *args, str(tmp_path / "test_planted.py")],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    orphan = int(pidfile.read_text().strip())
    return r, orphan


def _check_planted(tmp_path, *args):
    r, orphan = _planted_run(tmp_path, *args)
    try:
        assert alive(orphan), "the planted orphan should still be running"
        assert r.returncode == 1, r.stdout + r.stderr
        assert "2 passed" in r.stdout, r.stdout
        assert "processes started by the tests are still running" in r.stdout, r.stdout
        assert f"{orphan}: sleep 120" in r.stdout, r.stdout
    finally:
        os.kill(orphan, signal.SIGKILL)


def test_a_serial_run_fails_when_a_test_leaves_a_process(tmp_path):
    _check_planted(tmp_path)


def test_a_parallel_run_fails_when_a_test_leaves_a_process(tmp_path):
    """Under ``-n 2`` the controller checks after both workers have ended."""
    _check_planted(tmp_path, "-n", "2")
