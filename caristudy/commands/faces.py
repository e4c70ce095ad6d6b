"""`caristudy faces ...`: sample the built-in identities, check a user folder."""
from __future__ import annotations

import json
from pathlib import Path

import click

from caristudy_common.errors import BadInput
from caristudy_common.paths import writable_folder


@click.group()
def faces():
    """Face sets: sample built-in identities, validate your own meshes."""


@faces.command("sample")
@click.option("--n", "n", type=int, default=12, show_default=True, help="Number of identities.")
@click.option("--seed", type=int, default=0, show_default=True, help="Sampling seed.")
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Folder for the PLY meshes, identities.json and contact_sheet.png.")
@click.option("--females", type=int, default=None,
              help="How many are female (default: a third, as in the study's 4 of 12).")
@click.option("--size", type=int, default=256, show_default=True, help="Contact-sheet cell size (px).")
def sample(n, seed, out, females, size):
    """Sample N identities of the built-in face set (seeded) and write them as PLY."""
    import numpy as np

    from generators.faces import face_model, sampling
    from generators.faces.faceset import SIDECAR_NAME
    from generators.faces.meshio import write_mesh

    if n < 1:
        raise BadInput(f"--n must be at least 1, got {n}")
    out = writable_folder(out)
    model = face_model.load_face_model()
    if females is None:
        identities = sampling.study_identities(model, seed=seed, n=n)
    else:
        identities = sampling.sample_identities(model, n, seed, females=females)
    vertices = sampling.identity_vertices(identities, model)
    names = [f"id{i + 1:02d}" for i in range(n)]
    for name, v in zip(names, vertices):
        write_mesh(out / f"{name}.ply", v, model.faces)
    (out / "identities.json").write_text(json.dumps(
        {"seed": seed, "identities": {nm: i.as_dict(model) for nm, i in zip(names, identities)}},
        indent=1))
    # the sidecar carries the built-in regions and fixed vertices (nostrils
    # included), so loading this folder as a face set gives the same ones
    (out / SIDECAR_NAME).write_text(json.dumps(
        {"regions": np.round(model.regions, 6).tolist(), "border": model.border.tolist()}))
    sheet = out / "contact_sheet.png"
    _contact_sheet(vertices, model.faces, names, size).save(sheet)
    click.echo(f"wrote {n} identities to {out} (contact sheet: {sheet})")


@faces.command("check")
@click.argument("folder", type=click.Path())
def check(folder):
    """Validate a folder of OBJ/PLY face meshes (one topology); exit 2 naming the bad file."""
    from generators.faces.faceset import FaceSet

    fs = FaceSet.from_folder(folder)
    click.echo(json.dumps({"folder": str(folder), "meshes": len(fs), "vertices": fs.n_vertices,
                           "triangles": int(len(fs.faces)), "fixed_vertices": int(len(fs.border)),
                           "ok": True}))


@faces.command("build")
def build():
    """Build (or load) the built-in population, caricature set and statistics cache."""
    import time

    from generators.faces.builtin_sets import default_face_set

    start = time.perf_counter()
    fs = default_face_set()
    stats = fs.stats
    click.echo(f"{fs.description}: {len(fs)} faces, {fs.n_vertices} vertices, "
               f"{len(fs.caricatures)} caricatures, {len(stats.eigenvalues)} PCA components "
               f"({time.perf_counter() - start:.1f} s)")


def _contact_sheet(vertices, faces, names, size):
    from stimuli.render import Framing, Renderer, contact_sheet

    framing = Framing.of(*vertices)
    with Renderer(size * 2) as renderer:
        images = [renderer.render(v, faces, framing=framing) for v in vertices]
    return contact_sheet(images, names, columns=min(len(images), 6), cell=size)


# `caristudy faces from-photo` lives with the photo pipeline (MediaPipe is imported only when it runs)
from caristudy.commands.photo import from_photo  # noqa: E402
faces.add_command(from_photo)

# `caristudy faces register` brings scans of any topology into the built-in one
from caristudy.commands.register import register  # noqa: E402
faces.add_command(register)
