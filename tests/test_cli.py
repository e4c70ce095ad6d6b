"""The `caristudy` entry point: help works, bad usage exits 2."""
from tests.helpers import run_cli as run


def test_help_lists_itself():
    result = run("--help")
    assert result.returncode == 0
    assert "caristudy" in result.stdout or "Usage" in result.stdout


def test_unknown_subcommand_is_usage_error():
    result = run("no-such-command")
    assert result.returncode == 2
    assert "No such command" in result.stderr
    assert "Traceback" not in result.stderr
