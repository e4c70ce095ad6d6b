"""Shared helpers: simulated studies written as real export CSVs, and the CLI."""
import contextlib
import io
import subprocess
import sys

import pytest

from analysis.preference import PreferenceModel
from analysis.synthetic import simulate_tables, write_tables
from caristudy.cli import main


def run_process(*args, timeout=120):
    """Run `caristudy ...` as a user would (a new process, real exit code)."""
    return subprocess.run([sys.executable, "-m", "caristudy.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def run_cli(*args):
    """The same entry point (caristudy.cli.main) in this process: exit code and output.

    Saves the ~2 s interpreter start-up of each call; one test per command
    also runs it as a real process (run_process).
    """
    out, err = io.StringIO(), io.StringIO()
    code = 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            main([str(a) for a in args])
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


@pytest.fixture
def study_dir(tmp_path):
    """A small simulated study (20 participants, no preference) as CSV files."""
    folder = tmp_path / "data"
    write_tables(simulate_tables(PreferenceModel.uniform(), participants=20, seed=11), folder)
    return folder


@pytest.fixture
def tables():
    return simulate_tables(PreferenceModel.uniform(), participants=8, seed=3)
