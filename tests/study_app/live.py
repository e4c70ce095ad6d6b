"""A real server process (``caristudy serve``, Granian) on a free loopback port."""
from __future__ import annotations

import os
import signal
import subprocess
import time
import urllib.request
from pathlib import Path

from tests.helpers import CLI, free_port

ROOT = Path(__file__).resolve().parents[2]


class LiveServer:
    def __init__(self, study, db, port=None, workers=2, threads=1, env=None, args=()):
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        # plain http on loopback, and many simulated participants from one address
        self.cmd = CLI + ["serve", "--study", str(study), "--db", str(db), "--port",
                          str(self.port), "--workers", str(workers), "--threads", str(threads),
                          "--insecure-cookies", "--enrol-limit", "0", *args]
        self.env = dict(os.environ, **(env or {}))
        self.proc = None

    def start(self, timeout=30):
        self.proc = subprocess.Popen(self.cmd, cwd=ROOT, env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.proc.stdout.read().decode()}")
            try:
                with urllib.request.urlopen(self.url + "/api/studies", timeout=1) as r:
                    if r.status == 200:
                        return self
            except OSError:
                time.sleep(0.1)
        raise RuntimeError("server did not start")

    def kill(self):
        """SIGKILL the whole server (Granian's main process and workers) at once."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def stop(self):
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()
