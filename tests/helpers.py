"""Helpers shared by the test areas: the `caristudy` command as a process and
free loopback ports.  (Fixtures stay in the conftest files.)"""
from __future__ import annotations

import socket
import subprocess
import sys

#: `caristudy` as a new process of this interpreter, with the tree on sys.path first
CLI = [sys.executable, "-m", "caristudy.cli"]
#: Debian's chromium, which every browser test drives through Playwright
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def run_cli(*args, timeout=300, **kwargs) -> subprocess.CompletedProcess:
    """Run `caristudy ARGS` as a user would: a new process, its real exit code
    and text output (``kwargs`` go to :func:`subprocess.run`, e.g. ``input``)."""
    return subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the OS picks it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------ processes
def _stat(pid: int):
    """(state, ppid) of a process from /proc, or None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, exited but not reaped, does not count)."""
    st = _stat(pid)
    return st is not None and st[0] not in ("Z", "X")


def descendants(pid: int) -> set:
    """Every live process below ``pid`` (children, their children, ...)."""
    import os

    parents = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            st = _stat(int(name))
            if st is not None and st[0] not in ("Z", "X"):
                parents.setdefault(st[1], []).append(int(name))
    out, todo = set(), [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            if child not in out:
                out.add(child)
                todo.append(child)
    return out


#: environment variable carrying the id of one test run: every process a test
#: starts inherits it, so the end-of-run check finds them, orphans included
RUN_MARK = "CARISTUDY_TEST_RUN"


def marked_processes(run_id: str, exclude=()) -> list:
    """``(pid, cmdline)`` of every live process whose environment carries
    ``RUN_MARK=run_id`` (its parent may be long gone), except the pids in ``exclude``."""
    import os

    needle = f"{RUN_MARK}={run_id}".encode()
    found = []
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) in exclude:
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
            found.append((pid, cmdline))
    return found


def left_running(run_id: str, grace_s: float = 5.0) -> list:
    """The processes of run ``run_id`` still alive after up to ``grace_s`` seconds
    (helpers that end when their parent's pipes close get that moment), other
    than this process and multiprocessing's resource tracker of this process
    (it ends when this interpreter exits)."""
    import os
    import time

    me = os.getpid()

    def left():
        return [(pid, cmd[:200]) for pid, cmd in marked_processes(run_id, exclude={me})
                if not ("multiprocessing.resource_tracker" in cmd and (_stat(pid) or ("", 0))[1] == me)]

    deadline = time.monotonic() + grace_s
    found = left()
    while found and time.monotonic() < deadline:
        time.sleep(0.2)
        found = left()
    return found


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def ignore_sigint():
    """``preexec_fn`` of a child started as a background job of a script: SIGINT
    inherited as ignored (Python then installs no KeyboardInterrupt handler)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def wait_for_port(proc, port: int, timeout: float, what: str) -> None:
    """Wait until ``proc`` (a Popen) listens on ``port``; fail naming ``what`` if it
    exits first or the time runs out."""
    import time

    deadline = time.monotonic() + timeout
    while not port_open(port):
        assert proc.poll() is None and time.monotonic() < deadline, f"{what} did not start"
        time.sleep(0.1)
