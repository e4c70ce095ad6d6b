"""`caristudy stimuli ...`: build and check a blinded stimulus set, preview renders."""
from __future__ import annotations

import json
import sys

import click

from caristudy_common.errors import BadInput


@click.group()
def stimuli():
    """Stimulus images: build the study's blinded set, check it, preview renders."""


@stimuli.command("build")
@click.option("--config", "config_path", type=click.Path(dir_okay=False),
              help="Study TOML file; its [build] table holds the build settings.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder of the stimulus set.")
@click.option("--size", type=int, default=None, help="Image size in px (default 768, or [build].size).")
@click.option("--identities", type=int, default=None, help="Number of identities (default 12).")
@click.option("--methods", default=None,
              help="Comma-separated method ids (default edfm,sela,geo1,geo2,deep; original is always built): "
                   "built-ins, installed methods (`caristudy generate --list`) and the --config file's "
                   "[method.<id>] tables.")
@click.option("--workers", type=int, default=None, help="Worker processes (default: the CPU count, at most 4).")
@click.option("--strict", is_flag=True,
              help="Exit non-zero when a method failed or a result tripped the quality flags.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def build(config_path, out, size, identities, methods, workers, strict, quiet):
    """Generate, render and blind N identities x methods (+ originals).

    Writes OUT/images/<id>.png (blinded names), OUT/meshes/<id>.ply,
    OUT/manifest.csv, OUT/methods.json, OUT/contact_sheet.png and OUT/build.json.
    A study's own methods come from its [method.<id>] tables (callable, base,
    meshes, images; docs/stimuli.md) and installed entry points.  A rebuild
    only redoes what changed.  Methods that could not be produced are listed
    at the end and marked `failed` in the manifest.
    """
    from caristudy.processes import stop_on_signals
    from stimuli.build import build_set
    from stimuli.config import load_config

    method_list = None if methods is None else [m.strip() for m in methods.split(",") if m.strip()]
    config = load_config(config_path, size=size, identities=identities, methods=method_list)
    with stop_on_signals():  # SIGTERM / SIGINT / SIGHUP end the worker pool too (build_set)
        report = build_set(config, out, workers=workers, progress=not quiet)
    for line in report.summary():
        click.echo(line)
    click.echo(f"contact sheet: {report.out / 'contact_sheet.png'}")
    if strict and (report.failures or report.flagged):
        problems = len(report.failures) + len(report.flagged)
        message = (f"--strict: {problems} image(s) failed or were flagged "
                   f"({', '.join(sorted({c.method for c in report.failures + report.flagged}))})")
        if report.failures and all(c.error_kind == "bad_input" for c in report.failures) and not report.flagged:
            raise BadInput(message)
        click.echo(f"error: {message}", err=True)
        # SystemExit, not click's Exit: caristudy.cli.main runs click with
        # standalone_mode=False, where an Exit's code is returned, not used
        sys.exit(1)


@stimuli.command("check")
@click.argument("folder", type=click.Path())
@click.option("--methods", default=None, help="Comma-separated methods every identity must have "
                                               "(default: those of the manifest).")
@click.option("--strict", is_flag=True, help="Count flagged images as problems.")
def check(folder, methods, strict):
    """Verify a set: every identity has every method and an original, every file matches its hash."""
    from stimuli.manifest import check_set

    wanted = None if methods is None else [m.strip() for m in methods.split(",") if m.strip()]
    result = check_set(folder, methods=wanted, strict=strict)
    for line in result["warnings"]:
        click.echo(f"warning: {line}")
    for line in result["problems"]:
        click.echo(f"problem: {line}")
    click.echo(json.dumps({k: result[k] for k in ("ok", "folder", "identities", "methods", "images")}))
    if not result["ok"]:
        raise BadInput(f"{folder}: {len(result['problems'])} problem(s); first: {result['problems'][0]}")


def _preview_options(fn):
    fn = click.option("--size", type=int, default=512, show_default=True, help="Image size (px).")(fn)
    fn = click.option("--method", default=None, help="Caricature each input with this method first.")(fn)
    fn = click.option("--set", "assignments", multiple=True, metavar="NAME=VALUE",
                      help="A parameter of --method (repeatable).")(fn)
    fn = click.option("--no-cartoon", is_flag=True, help="Skip the cartoonization step.")(fn)
    return fn


def _settings(size, no_cartoon, yaw=None):
    from stimuli.cartoon import Cartoon
    from stimuli.render import RenderSettings

    settings = RenderSettings(size=size, cartoon=Cartoon.off() if no_cartoon else Cartoon())
    return settings if yaw is None else settings.with_(yaw=yaw)


def _params(assignments) -> dict:
    params = {}
    for item in assignments:
        if "=" not in item:
            raise BadInput(f"--set {item!r}: expected NAME=VALUE")
        name, value = item.split("=", 1)
        params[name.strip()] = value.strip()
    return params


@stimuli.command("render")
@click.argument("inputs", nargs=-1)
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="PNG (a sheet for several).")
@click.option("--view", "views", type=click.Choice(["study", "frontal"]), multiple=True,
              help="study (30 degrees) and/or frontal; repeatable (default study).")
@click.option("--yaw", type=float, default=None, help="Yaw of the study view in degrees (default 30).")
@_preview_options
def render(inputs, out, views, yaw, size, method, assignments, no_cartoon):
    """Preview INPUTS (mesh files or built-in ids such as id03) in the study and/or frontal view."""
    from stimuli.preview import load_inputs, render_views, save_views

    meshes, triangles = load_inputs(inputs, method=method, params=_params(assignments))
    images = render_views(meshes, triangles, views=views or ("study",),
                          settings=_settings(size, no_cartoon, yaw))
    click.echo(f"wrote {save_views(images, out)}")


@stimuli.command("turntable")
@click.argument("input_mesh")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help=".gif or .mp4")
@click.option("--frames", type=int, default=36, show_default=True)
@click.option("--sweep", type=float, default=60.0, show_default=True, help="Yaw range +- degrees.")
@click.option("--fps", type=int, default=12, show_default=True)
@_preview_options
def turntable(input_mesh, out, frames, sweep, fps, size, method, assignments, no_cartoon):
    """A yaw sweep of INPUT_MESH (a mesh file or a built-in id) as a looping GIF or MP4."""
    from stimuli.preview import load_inputs, save_turntable, turntable_frames

    meshes, triangles = load_inputs([input_mesh], method=method, params=_params(assignments))
    images = turntable_frames(meshes[0][1], triangles, frames=frames, sweep=sweep,
                              settings=_settings(size, no_cartoon), look=getattr(meshes[0], "look", None))
    click.echo(f"wrote {save_turntable(images, out, fps=fps)} ({len(images)} frames)")
