"""Helpers shared by the test areas: the `caristudy` command as a process and
free loopback ports.  (Fixtures stay in the conftest files.)"""
from __future__ import annotations

import socket
import subprocess
import sys

#: `caristudy` as a new process of this interpreter, with the tree on sys.path first
CLI = [sys.executable, "-m", "caristudy.cli"]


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
