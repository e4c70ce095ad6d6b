"""The `caristudy` entry point: help works, bad usage exits 2."""
import subprocess
import sys

from tests.helpers import run_cli as run

#: `caristudy --help` (a new interpreter included) took 2.0 s when it imported
#: every command; the target is 0.3 s, with room for a loaded machine
HELP_BUDGET_S = 0.6


def test_help_lists_itself():
    result = run("--help")
    assert result.returncode == 0
    assert "caristudy" in result.stdout or "Usage" in result.stdout


def test_unknown_subcommand_is_usage_error():
    result = run("no-such-command")
    assert result.returncode == 2
    assert "No such command" in result.stderr
    assert "Traceback" not in result.stderr


def test_help_lists_every_command_without_importing_them():
    """`caristudy --help` must stay fast: the short help is kept in cli.py's COMMANDS table
    (checked here against the commands themselves) and nothing heavy loads."""
    import click

    from caristudy.cli import COMMANDS, cli

    ctx = click.Context(cli)
    for name in cli.list_commands(ctx):
        assert COMMANDS[name].summary == cli.get_command(ctx, name).get_short_help_str(10**6), name
    result = run("--help")
    for name in cli.list_commands(ctx):
        assert f"  {name} " in result.stdout
    probe = ("import sys, runpy; sys.argv = ['caristudy', '--help']\n"
             "try:\n    runpy.run_module('caristudy.cli', run_name='__main__')\n"
             "except SystemExit:\n    pass\n"
             "heavy = [m for m in ('numpy', 'flask', 'sqlalchemy', 'trimesh', 'pandas', 'study_app',"
             " 'generators', 'analysis', 'stimuli') if m in sys.modules]\n"
             "print('HEAVY', heavy, file=sys.stderr)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert "HEAVY []" in out.stderr, out.stderr


def test_help_takes_well_under_a_second():
    import time

    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        assert run("--help").returncode == 0
        best = min(best, time.perf_counter() - start)
    assert best < HELP_BUDGET_S, f"caristudy --help took {best:.2f} s"
