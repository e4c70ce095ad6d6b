"""A stopped build leaves no worker behind (issue 32's review: a test's timeout
killing `caristudy stimuli build` used to orphan its spawn workers).

Real builds, really killed: SIGTERM (and SIGINT) to the build's own process
only, as a timeout or ``kill PID`` sends it, and SIGKILL, which runs no
clean-up at all (the workers then end by the parent-death signal each asks
for on Linux).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers import CLI, alive, descendants

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not sys.platform.startswith("linux"),
                                                   reason="reads /proc")]


def _workers_of(pid: int, count: int, timeout: float = 180.0) -> set:
    """The build's spawn workers, once there are ``count`` of them (a method's
    first caricature runs alone: the second worker starts after it, ~30 s in)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        workers = set()
        for child in descendants(pid):
            try:
                with open(f"/proc/{child}/cmdline", "rb") as f:
                    if b"spawn_main" in f.read():
                        workers.add(child)
            except OSError:
                continue
        if len(workers) >= count:
            return workers
        time.sleep(0.1)
    raise AssertionError(f"the build started no {count} worker(s) in {timeout} s")


def _start_build(tmp_path) -> subprocess.Popen:
    # 12 identities x 3 methods: ~1 min of work on 2 workers, far longer than the test waits
    return subprocess.Popen(CLI + ["stimuli", "build", "--out", str(tmp_path / "set"), "--identities", "12",
                                   "--size", "64", "--methods", "edfm,sela,geo1", "--workers", "2", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_gone(pids, timeout: float) -> set:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and any(alive(p) for p in pids):
        time.sleep(0.05)
    return {p for p in pids if alive(p)}


@pytest.mark.parametrize("signum, count", [
    (signal.SIGTERM, 2),  # as the second worker starts: a worker being spawned is ended too
    (signal.SIGINT, 1),
])
def test_a_stopped_build_ends_its_workers(tmp_path, signum, count):
    proc = _start_build(tmp_path)
    try:
        workers = _workers_of(proc.pid, count)
        everything = descendants(proc.pid)
        proc.send_signal(signum)  # to the build's process only, not its group
        # measured: the build exits 7-9 s after the signal (it waits for the worker
        # being started to take its start-up data); 60 s: a loaded machine
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 128 + signum, err
        assert f"stopped by {signal.Signals(signum).name}" in err and "Traceback" not in err, err
        assert workers <= everything
        assert not _wait_gone(everything, 10.0), "processes outlived the stopped build"  # measured: none left at exit
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for pid in descendants(proc.pid):  # nothing, unless the test failed
            os.kill(pid, signal.SIGKILL)


def test_workers_end_when_the_build_is_killed(tmp_path):
    """SIGKILL runs no clean-up: each worker asked for SIGTERM on its parent's death."""
    proc, workers = _start_build(tmp_path), set()
    try:
        workers = _workers_of(proc.pid, 1)
        proc.kill()
        proc.communicate(timeout=30)
        # measured: gone 7.4 s after the kill (a worker still starting ends when it
        # reaches its initializer); 30 s for a loaded machine
        assert not _wait_gone(workers, 30.0), "workers outlived their killed build"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in workers:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
