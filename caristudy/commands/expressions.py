"""Commands for expressive caricatures: ``expressions animate | sheet | fit | list``.

``animate_command`` and ``sheet_command`` also work on their own (register
them under any name).  Input is a mesh file of the face set's topology, or one
of the built-in study identities (``--identity id01``).
"""
from __future__ import annotations

from pathlib import Path

import click

from caristudy_common.errors import BadInput
from generators.expressions.sweep import DEFAULT_FRAMES, DEFAULT_T_MAX
from stimuli.animation import DEFAULT_FPS, STYLES


def load_input(input_path: str | None, identity: str | None, face_set_dir: str | None):
    """(vertices, faces, face_set) from --input / --identity / --face-set."""
    import numpy as np

    from generators.faces import FaceSet, load_face_model, read_mesh, study_faces

    face_set = FaceSet.from_folder(face_set_dir) if face_set_dir else None
    if input_path and identity:
        raise BadInput("give either --input or --identity, not both")
    if input_path:
        vertices, faces = read_mesh(input_path)
        if face_set is not None:
            if not np.array_equal(faces, face_set.faces):
                raise BadInput(f"{input_path}: its triangles differ from the face set's")
        else:
            model = load_face_model()
            if len(vertices) != model.n_vertices or not np.array_equal(faces, model.faces):
                raise BadInput(f"{input_path}: not the built-in mask topology ({len(vertices)} vertices, "
                               f"built-in has {model.n_vertices}); pass its folder with --face-set")
        return vertices, faces, face_set
    if face_set is not None:
        name = identity or face_set.names[0]
        if name not in face_set.names:
            raise BadInput(f"--identity {name!r} is not in {face_set_dir} (it has {', '.join(face_set.names[:5])}...)")
        return face_set.vertices[face_set.names.index(name)], face_set.faces, face_set
    names, vertices, _ = study_faces()
    name = identity or names[0]
    if name not in names:
        raise BadInput(f"--identity {name!r} is not a built-in study identity ({names[0]}..{names[-1]})")
    return vertices[names.index(name)], load_face_model().faces, None


_input_options = [
    click.option("--input", "input_path", type=click.Path(dir_okay=False), default=None,
                 help="Mesh (PLY/OBJ) of the face set's topology, e.g. a generated caricature."),
    click.option("--identity", default=None, help="Built-in study identity (id01..id12), default id01."),
    click.option("--face-set", "face_set_dir", type=click.Path(file_okay=False), default=None,
                 help="Folder of your own face set (default: the built-in one)."),
]


def _with_inputs(func):
    for option in reversed(_input_options):
        func = option(func)
    return func


@click.command("animate")
@click.option("--expression", required=True, help="happy (smile), sad, fear, surprise, anger or disgust.")
@click.option("--out", "out", type=click.Path(dir_okay=False), required=True, help="Output .gif (or .mp4).")
@click.option("--t-max", type=float, default=DEFAULT_T_MAX, show_default=True,
              help="Largest strength of the sweep (1 = the expression, more exaggerates).")
@click.option("--frames", type=int, default=DEFAULT_FRAMES, show_default=True, help="Frames from t = 0 to t-max.")
@click.option("--style", type=click.Choice(STYLES), default="shaded", show_default=True)
@click.option("--size", type=int, default=384, show_default=True, help="Frame size in pixels.")
@click.option("--yaw", type=float, default=None, help="View angle in degrees (default: the study's 30).")
@click.option("--fps", type=float, default=DEFAULT_FPS, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the sketch strokes.")
@_with_inputs
def animate_command(expression, out, t_max, frames, style, size, yaw, fps, seed, input_path, identity,
                    face_set_dir):
    """Animate an expression: t sweeps from 0 (neutral) to t-max and back (paper Fig. 11)."""
    from stimuli.animation import animate

    vertices, faces, face_set = load_input(input_path, identity, face_set_dir)
    path = animate(vertices, faces, expression, Path(out), t_max=t_max, n_frames=frames, style=style,
                   size=size, yaw=yaw, fps=fps, seed=seed, face_set=face_set)
    click.echo(f"wrote {path}")


@click.command("sheet")
@click.option("--out", "out", type=click.Path(dir_okay=False), required=True, help="Output PNG.")
@click.option("--strengths", default="0.5,1,1.5", show_default=True, help="Comma-separated strengths t.")
@click.option("--style", type=click.Choice(STYLES), default="shaded", show_default=True)
@click.option("--size", type=int, default=256, show_default=True, help="Cell size in pixels.")
@click.option("--seed", type=int, default=0, show_default=True)
@_with_inputs
def sheet_command(out, strengths, style, size, seed, input_path, identity, face_set_dir):
    """Contact sheet of the six expressions at several strengths."""
    from stimuli.animation import expression_sheet

    try:
        ts = [float(s) for s in strengths.split(",") if s.strip()]
    except ValueError:
        raise BadInput(f"--strengths must be comma-separated numbers, got {strengths!r}") from None
    if not out.lower().endswith(".png"):
        raise BadInput(f"--out must be a .png file, got {out}")
    vertices, faces, face_set = load_input(input_path, identity, face_set_dir)
    expression_sheet(vertices, faces, strengths=ts, style=style, size=size, seed=seed,
                     face_set=face_set).save(out)
    click.echo(f"wrote {out}")


@click.command("fit")
def fit_command():
    """Refit the Facial Deformation Tables from anny's face-unit targets (rewrites the stored data)."""
    from generators.expressions.fit import fit_and_save

    tables = fit_and_save()
    for name, entry in tables.meta["expressions"].items():
        r = entry["residual"]
        click.echo(f"{name:9s} relative RMS residual: template {r['template']['relative_rms']:.3f}, "
                   f"held-out identities {r['heldout']['relative_rms']:.3f} "
                   f"(max error {r['heldout']['max_error_mm']:.1f} mm)")


@click.command("list")
def list_command():
    """The expressions, their action units and blend targets."""
    from generators.expressions import recipes

    for name in recipes.EXPRESSIONS:
        click.echo(recipes.describe(name))
        click.echo("    targets: " + ", ".join(f"{t} {w:g}" for t, w in recipes.target_weights(name).items()))


@click.group("expressions")
def expressions():
    """Expressive caricatures: Facial Deformation Tables (Obaid et al. 2010)."""


for _cmd in (animate_command, sheet_command, fit_command, list_command):
    expressions.add_command(_cmd)
