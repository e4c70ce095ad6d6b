"""Every command the README shows is run here, in order, in a fresh folder,
so the README cannot go stale.

Commands are the lines of its ```sh blocks.  Servers (`serve`, `studio`, and
`demo` without --exit) are started, must answer, and are then stopped.  The
PostgreSQL lines get $DATABASE_URL from the test server the fixtures start.
`make test` is this suite itself and `make demo` runs `caristudy demo`, which
runs here too; `make bench` runs the benchmarks (not tests).

The two stimulus folders the README's commands build (``demo/stimuli`` and
``stimuli``, both examples/study.toml) start as copies of the run's one cold
build of that set at another size (tests/caristudy/conftest.py, which checks
the cold build): the commands run as written, reuse its 60 caricatures and
render their images at their own sizes (checked for `stimuli build`).
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import requests

from tests.helpers import alive, descendants, port_open
from tests.caristudy.conftest import COLD_BUILD_TIMEOUT_S, seed_stimuli
from tests.study_app.conftest import postgres_server, postgres_url  # noqa: F401 (fixtures)

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
NOT_RUN_HERE = {"make test", "make demo", "make bench"}
SERVER_TIMEOUT_S = 900
COMMAND_TIMEOUT_S = 900
STOP_TIMEOUT_S = 30

pytestmark = pytest.mark.slow


def readme_commands() -> list:
    text = README.read_text()
    lines = []
    for block in re.findall(r"```sh\n(.*?)```", text, re.S):
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def test_readme_shows_both_make_commands():
    commands = readme_commands()
    assert "make demo" in commands and "make test" in commands
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci


def _server_url(line: str):
    """The URL a server command answers on, or None if the line is not a server."""
    if line.startswith("caristudy serve"):
        port = re.search(r"--port (\d+)", line)
        return f"http://127.0.0.1:{port.group(1) if port else 8000}/s/caricatures/"
    if line.startswith("caristudy studio"):
        port = re.search(r"--port (\d+)", line)
        return f"http://127.0.0.1:{port.group(1) if port else 5077}/"
    if line.startswith("caristudy demo") and "--exit" not in line:
        return "Press Ctrl+C"
    return None


def _port_of(line: str):
    m = re.search(r"--port (\d+)", line)
    if m:
        return int(m.group(1))
    return {"caristudy serve": 8000, "caristudy studio": 5077, "caristudy demo": 8000}.get(
        " ".join(line.split()[:2]))


def _run_server(line, cwd, env, marker):
    """Start a server line, wait until it answers, then stop it and everything
    it started (SIGINT to its process group, SIGKILL after STOP_TIMEOUT_S);
    the port must be free before and after, so no earlier server can stand in."""
    port = _port_of(line)
    if port and not line.startswith("caristudy demo"):  # demo takes the next free port
        assert not port_open(port), f"port {port} is taken before {line!r} starts"
    proc = subprocess.Popen(["bash", "-c", f"exec {line}"], cwd=cwd, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    output = []
    try:
        deadline = time.monotonic() + SERVER_TIMEOUT_S
        if marker.startswith("http"):
            while time.monotonic() < deadline:
                assert proc.poll() is None, f"{line!r} exited:\n{proc.stdout.read()}"
                try:
                    if requests.get(marker, timeout=2).status_code == 200:
                        return
                except requests.RequestException:
                    time.sleep(0.5)
        else:
            for out in proc.stdout:
                output.append(out)
                if marker in out:
                    return
        raise AssertionError(f"{line!r} did not come up:\n{''.join(output)}")
    finally:
        below = descendants(proc.pid) | {proc.pid}
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        proc.stdout.close()
        deadline = time.monotonic() + STOP_TIMEOUT_S
        while any(alive(pid) for pid in below) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [pid for pid in below if alive(pid)]
        for pid in left:  # never leave them running, but fail
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        assert not left, f"{line!r} left processes {left} running after SIGINT"
        if port and not line.startswith("caristudy demo"):
            assert not port_open(port), f"{line!r} still serves port {port} after it stopped"


# the README's demo builds 72 images at 768 px; the run's cold build may be waited for
@pytest.mark.timeout(COLD_BUILD_TIMEOUT_S + 1800)
def test_every_readme_command_runs(tmp_path, postgres_url, study_set):  # noqa: F811
    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(ROOT / "examples", work / "examples")
    seed_stimuli(study_set, work / "demo" / "stimuli")
    seed_stimuli(study_set, work / "stimuli")
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}",
               DATABASE_URL=postgres_url)
    ran = 0
    for line in readme_commands():
        if line in NOT_RUN_HERE:
            continue
        marker = _server_url(line)
        if marker:
            _run_server(line, work, env, marker)
        else:
            r = subprocess.run(["bash", "-c", line], cwd=work, env=env, capture_output=True,
                               text=True, timeout=COMMAND_TIMEOUT_S)
            assert r.returncode == 0, f"README command failed: {line}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
            if line.startswith("caristudy stimuli build"):
                assert re.search(r"generated 0, rendered [1-9]", r.stdout + r.stderr), r.stdout[-2000:]
        ran += 1
    assert ran >= 20
