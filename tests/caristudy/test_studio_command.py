"""`caristudy studio` stops on SIGINT, SIGTERM and SIGHUP, also when SIGINT was
inherited as ignored (a background job of a script), and frees its port."""
import os
import signal
import subprocess
import time

import pytest

from tests.helpers import CLI, free_port, port_open


def _ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_studio_stops_on_every_stop_signal(tmp_path, signame):
    port = free_port()
    proc = subprocess.Popen(CLI + ["studio", "--port", str(port), "--no-warm-up",
                                   "--presets", str(tmp_path / "presets")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, preexec_fn=_ignore_sigint)
    try:
        deadline = time.monotonic() + 90
        while not port_open(port):
            assert proc.poll() is None and time.monotonic() < deadline, "studio did not start"
            time.sleep(0.1)
        proc.send_signal(getattr(signal, signame))
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        assert f"studio stopped ({signame})" in out
        assert not port_open(port)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
