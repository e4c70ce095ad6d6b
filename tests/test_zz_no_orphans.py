"""Runs last (``zz``): no process a test started may still be running.

At collection (before any test runs) this module marks the environment with
a run id that every process a test starts inherits; the check at the end
finds each live process carrying it, even those whose parent died (an
orphan is re-parented and is no longer a child of pytest).  Processes of
session-wide fixtures that are torn down after this test (the Playwright
driver, the test PostgreSQL server) are expected and not counted.
"""
from __future__ import annotations

import os
import uuid

from tests.helpers import alive

MARK = "CARISTUDY_TEST_RUN"
RUN_ID = os.environ.setdefault(MARK, uuid.uuid4().hex)
#: programs of session fixtures, ended after this test by their fixtures
SESSION_FIXTURE_PROGRAMS = ("postgres", "playwright", "/node ", "chrom")


def _marked_processes():
    needle = f"{MARK}={RUN_ID}".encode()
    me = os.getpid()
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) == me:
            continue
        pid = int(name)
        try:
            with open(f"/proc/{pid}/environ", "rb") as f:
                environ = f.read()
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if needle in environ.split(b"\0") and alive(pid):
            yield pid, cmdline


def test_the_check_finds_an_orphan():
    """The check can fail: an orphan (its parent shell exited) is found."""
    import signal
    import subprocess
    import time

    out = subprocess.run(["bash", "-c", "sleep 60 >/dev/null 2>&1 & echo $!"],
                         capture_output=True, text=True, check=True)
    orphan = int(out.stdout.strip())
    try:
        time.sleep(0.2)
        assert orphan in dict(_marked_processes())
    finally:
        os.kill(orphan, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while orphan in dict(_marked_processes()) and time.monotonic() < deadline:
        time.sleep(0.05)


def test_no_process_started_by_the_tests_is_still_running():
    left = [(pid, cmd[:160]) for pid, cmd in _marked_processes()
            if not any(p in cmd for p in SESSION_FIXTURE_PROGRAMS)]
    assert not left, f"processes started by the tests are still running: {left}"
