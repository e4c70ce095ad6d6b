"""`caristudy studio` stops on SIGINT, SIGTERM and SIGHUP, also when SIGINT was
inherited as ignored (a background job of a script), and frees its port."""
import os
import signal
import subprocess

import pytest

from tests.helpers import CLI, free_port, ignore_sigint, port_open, wait_for_port


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM", "SIGHUP"])
def test_studio_stops_on_every_stop_signal(tmp_path, signame):
    port = free_port()
    proc = subprocess.Popen(CLI + ["studio", "--port", str(port), "--no-warm-up",
                                   "--presets", str(tmp_path / "presets")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, preexec_fn=ignore_sigint)
    try:
        wait_for_port(proc, port, 90, "studio")
        proc.send_signal(getattr(signal, signame))
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
        assert f"studio stopped ({signame})" in out
        assert not port_open(port)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
