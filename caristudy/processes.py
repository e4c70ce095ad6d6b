"""Long-running commands and the processes they start.

Every long-running command (``serve``, ``demo``; ``studio`` can use the same)
handles SIGINT, SIGTERM and SIGHUP itself: Python installs no
KeyboardInterrupt handler when SIGINT was inherited as ignored (a command
started in the background of a non-interactive shell), and SIGTERM and SIGHUP
end a process without running its ``finally`` clauses.  Children are started
in a process group of their own, told to stop with the signal the parent got,
and killed (the whole group, workers included) when they do not stop within
``SHUTDOWN_TIMEOUT_S``; on Linux a child also gets SIGTERM when its parent
dies without cleaning up (SIGKILL).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: how long a child may take to stop before its process group is killed
SHUTDOWN_TIMEOUT_S = 10.0
_PR_SET_PDEATHSIG = 1


class Stopped(Exception):
    """Raised in the main thread when a stop signal arrives."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def stop_on_signals():
    """Within the block, the first SIGINT, SIGTERM or SIGHUP raises
    :class:`Stopped`; later ones are ignored, so that they cannot interrupt
    the (bounded) clean-up."""
    stopping = []

    def handler(signum, _frame):
        if not stopping:
            stopping.append(signum)
            raise Stopped(signum)

    old = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _child_setup(parent: int):
    def setup():
        if sys.platform.startswith("linux"):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
            if os.getppid() != parent:  # the parent died before prctl took effect
                os._exit(1)
        # the child decides for itself; nothing ignored is inherited
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_DFL)
    return setup


def start_child(cmd, **kwargs) -> subprocess.Popen:
    """``Popen(cmd)`` in a process group of its own (so that its whole group
    can be killed), stopped by SIGTERM if this process dies."""
    return subprocess.Popen(cmd, process_group=0, preexec_fn=_child_setup(os.getpid()),
                            **kwargs)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


def stop_child(proc: subprocess.Popen, signum: int = signal.SIGTERM,
               timeout: float = SHUTDOWN_TIMEOUT_S) -> None:
    """Send ``signum`` to the child, wait up to ``timeout`` for it and anything
    left in its process group, then SIGKILL the group."""
    deadline = time.monotonic() + timeout
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signum)
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    while _group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.05)  # the child's workers, finishing after it
    if _group_alive(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def serve_until_stopped(make_server, on_ready=None) -> str | None:
    """Create a werkzeug server with ``make_server()`` and run it until SIGINT,
    SIGTERM or SIGHUP.

    The handlers are installed before the server binds its port, so a signal
    that arrives as soon as the port answers still stops it cleanly.  The signal
    shuts the server down from another thread (``serve_forever``'s own way to
    end: raising inside the handler could hang at exit); the listening socket is
    closed either way.  ``on_ready(server)`` runs once it listens (e.g. to print
    its address).  Returns the signal's name, or None when the server ended by itself.
    """
    import threading

    got, servers = [], []

    def stop(signum, _frame):
        if not got:
            got.append(signal.Signals(signum).name)
            for server in servers:
                threading.Thread(target=server.shutdown, daemon=True).start()

    old = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
    try:
        server = make_server()
        servers.append(server)
        try:
            if on_ready is not None:
                on_ready(server)
            if not got:
                server.serve_forever()
        finally:
            server.server_close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return got[0] if got else None
