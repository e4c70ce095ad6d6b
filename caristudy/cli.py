"""The ``caristudy`` command.

The subcommands live in ``caristudy.commands`` (one module per area, above
the four parts it wires together); this module only lists them and loads each
one when it is used, so ``caristudy --help`` stays fast and a missing optional
dependency only affects its own command.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
from dataclasses import dataclass

import click

from caristudy_common.errors import BadInput

@dataclass(frozen=True)
class CommandInfo:
    """One subcommand: where it lives and its short help.

    ``target`` is the ``"module:attribute"`` of a click command or group, imported
    on first use.  ``summary`` is the command's short help (the first sentence of
    its docstring), kept here so that ``caristudy --help`` lists the commands
    without importing them: their modules pull in NumPy, trimesh, Flask... (~2 s).
    tests/caristudy/test_cli.py checks that each summary matches its command.
    """

    target: str
    summary: str


#: name -> CommandInfo: the one table of subcommands (a new command is one row here)
COMMANDS: dict[str, CommandInfo] = {
    "faces": CommandInfo("caristudy.commands.faces:faces",
                         "Face sets: sample built-in identities, validate your own meshes."),
    "generate": CommandInfo("caristudy.commands.generate:generate",
                            "Caricature one mesh (or a face photo) with method M; prints the quality "
                            "flags as JSON."),
    "deep": CommandInfo("caristudy.commands.deep:deep",
                        "The deep method (StarGAN v2 on meshes with SpiralNet++ convolutions)."),
    "stimuli": CommandInfo("caristudy.commands.stimuli:stimuli",
                           "Stimulus images: build the study's blinded set, check it, preview renders."),
    "serve": CommandInfo("caristudy.commands.study:serve",
                         "Run the study server (Granian, a WSGI server with its HTTP layer in Rust) for "
                         "one or more study files."),
    "admin": CommandInfo("caristudy.commands.study:admin",
                         "Administration: the admin password and the database schema."),
    "export": CommandInfo("caristudy.commands.study:export",
                          "Write rankings.csv, likert.csv, participants.csv and datapackage.json."),
    "simulate": CommandInfo("caristudy.commands.analysis:simulate",
                            "Simulated participants answering from a preference model."),
    "analyze": CommandInfo("caristudy.commands.analysis:analyze",
                           "Reproduce the paper's section 5.4 statistics from a study's answers."),
    "power": CommandInfo("caristudy.commands.analysis:power",
                         "Power of the average-rank Friedman test, by simulating studies."),
    "studio": CommandInfo("caristudy.commands.studio:studio",
                          "Tune the caricature methods on any identity in the browser."),
    "expressions": CommandInfo("caristudy.commands.expressions:expressions",
                               "Expressive caricatures: Facial Deformation Tables (Obaid et al."),
    "demo": CommandInfo("caristudy.demo:demo",
                        "Build the default stimulus set and start the study (optionally simulate N "
                        "participants)."),
}


def _available(target: str) -> bool:
    module = target.split(":")[0]
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


def _shorten(text: str, limit: int) -> str:
    """``text`` cut at a word to fit ``limit`` characters, with "..." as click does."""
    if len(text) <= limit:
        return text
    words, out = text.split(), ""
    for word in words:
        if len(out) + len(word) + (1 if out else 0) + 3 > limit:
            break
        out = f"{out} {word}" if out else word
    return out + "..."


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

    def list_commands(self, ctx):
        return sorted(name for name, info in COMMANDS.items() if _available(info.target))

    def format_commands(self, ctx, formatter):
        """The command list from :data:`COMMANDS`' summaries, laid out as click does."""
        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(len(n) for n in names)
        rows = [(n, _shorten(COMMANDS[n].summary, limit)) for n in names]
        with formatter.section("Commands"):
            formatter.write_dl(rows)

    def get_command(self, ctx, name):
        info = COMMANDS.get(name)
        if info is None or not _available(info.target):
            return None
        module_name, attr = info.target.split(":")
        return getattr(importlib.import_module(module_name), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="caricature-study")
def cli():
    """Generate 3D facial caricatures, render them as study stimuli, run the
    ranking + Likert study in the browser and analyse the answers.

    Start with `caristudy demo`; every subcommand explains itself with --help.
    """


def main(argv=None):
    """Entry point: exit 2 with a one-line message on bad input, 1 on failure."""
    try:
        # without standalone mode click returns ctx.exit()'s code instead of exiting
        code = cli.main(args=argv, standalone_mode=False)
    except BadInput as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(1)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        # usage errors (unknown option, missing argument) are bad input too
        exc.show()
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as exc:
        # a long command stopped by a signal, after its clean-up: caristudy.processes.Stopped
        # (looked up, not imported: `caristudy --help` stays light; whoever raised it imported it)
        processes = sys.modules.get("caristudy.processes")
        if processes is None or not isinstance(exc, processes.Stopped):
            raise
        click.echo(f"stopped by {exc}", err=True)
        sys.exit(128 + exc.signum)
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
