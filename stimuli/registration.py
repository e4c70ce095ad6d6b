"""Registering a lab's scans to the built-in face set's topology, with renders.

:mod:`generators.registration` fits the template to one scan, given a
renderer for the landmark view; this module supplies that renderer
(:mod:`stimuli.render`), runs a whole folder, and writes the registered face
set (PLY meshes in metres plus the ``faceset.json`` sidecar), the report
``registration.json`` (per face: units, surface distances, landmark error)
and the contact sheet ``registration.png`` (scan | registered | distance
heat map).  ``caristudy faces register`` and ``[build] register = true`` both
call :func:`register_folder`.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from caristudy_common.paths import writable_folder

LANDMARK_RENDER_SIZE = 512   # px: the landmark detector's view of the scan
SHEET_CELL = 256             # px per contact-sheet cell
HEAT_RANGE_FRACTION = 0.005  # heat map saturates at this fraction of the scan's extent (the acceptance figure)
REPORT_NAME = "registration.json"
SHEET_NAME = "registration.png"


class FrontalRenderer:
    """The :data:`generators.registration.RenderFrontal` callable, on :mod:`stimuli.render`.

    Untextured meshes are drawn without cartoonization (plain shading is what
    the landmark correspondence was found on); one GL context serves all calls.
    """

    def __init__(self, size: int = LANDMARK_RENDER_SIZE):
        from stimuli.cartoon import Cartoon
        from stimuli.render import Renderer, RenderSettings

        self._renderer = Renderer(settings=RenderSettings(size=size, yaw=0.0, cartoon=Cartoon.off()))
        self.size = size

    def __call__(self, vertices, faces, vertex_colors=None):
        from generators.registration import PinholeCamera
        from stimuli.render import FIELD_OF_VIEW_DEG, Framing

        framing = Framing.of(vertices, yaw=0.0)
        image = self._renderer.render(vertices, faces, yaw=0.0, framing=framing, vertex_colors=vertex_colors)
        return image, PinholeCamera(framing.centre, framing.camera_distance(), FIELD_OF_VIEW_DEG, self.size)

    def close(self):
        self._renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def builtin_template():
    """The default face set and its registration template."""
    from generators.faces import default_face_set
    from generators.photo.correspondence import load_correspondence
    from generators.registration import template_from_face_set

    face_set = default_face_set()
    return face_set, template_from_face_set(face_set, load_correspondence(face_set))


def read_scan(path: Path) -> tuple:
    """(vertices, faces, colours or None) of a mesh file; BadInput naming it if unreadable."""
    import trimesh

    from generators.faces.meshio import read_mesh

    vertices, faces = read_mesh(path)   # validates and names the file
    colors = None
    mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    visual = getattr(mesh, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        c = np.asarray(visual.vertex_colors)
        if len(c) == len(vertices) and not (c[:, :3] == c[0, :3]).all():
            colors = c[:, :3].astype(np.uint8)
    return vertices, faces, colors


def register_folder(folder, out, *, progress=None) -> dict:
    """Register every scan of ``folder`` into ``out``; returns the report (also written as JSON)."""
    from generators.faces.faceset import SIDECAR_NAME
    from generators.faces.meshio import MESH_SUFFIXES, mesh_files, write_mesh
    from generators.registration import register_scan

    folder = Path(folder)
    files = mesh_files(folder)
    stems = [p.stem for p in files]
    if len(set(stems)) != len(stems):
        dup = next(s for s in stems if stems.count(s) > 1)
        raise BadInput(f"{folder}: two scans are named {dup!r} (a .ply and an .obj); rename one")
    out = writable_folder(out)
    if out.resolve() == folder.resolve():
        raise BadInput(f"--out {out}: must differ from the scan folder")
    # the output is loaded as a face set (every mesh in it): other meshes would join it
    stale = sorted(p.name for p in out.iterdir()
                   if p.suffix.lower() in MESH_SUFFIXES and not (p.suffix == ".ply" and p.stem in stems))
    if stale:
        raise BadInput(f"--out {out}: already holds other meshes ({', '.join(stale[:3])}"
                       f"{', ...' if len(stale) > 3 else ''}), which would join the registered face set; "
                       "use an empty folder")
    face_set, template = builtin_template()
    report, scans, results = {}, [], []
    with FrontalRenderer() as render:
        for path in files:
            start = time.perf_counter()
            v, f, colors = read_scan(path)
            reg = register_scan(v, f, template, render, vertex_colors=colors, name=str(path))
            seconds = time.perf_counter() - start
            report[path.stem] = {"file": path.name, **reg.summary(), "seconds": round(seconds, 2)}
            scans.append((v, f, colors))
            results.append(reg)
            if progress:
                progress(path.stem, report[path.stem])
    for path, reg in zip(files, results):
        write_mesh(out / f"{path.stem}.ply", reg.vertices, face_set.faces, reg.colors)
    (out / SIDECAR_NAME).write_text(json.dumps(
        {"regions": np.round(face_set.regions, 6).tolist(), "border": face_set.border.tolist()}))
    (out / REPORT_NAME).write_text(json.dumps({"template": face_set.description, "faces": report}, indent=1))
    contact_sheet(scans, results, face_set.faces, list(report)).save(out / SHEET_NAME)
    return report


def heat_colors(distance: np.ndarray, limit: float) -> np.ndarray:
    """(m, 3) uint8: white (0) -> yellow -> red (>= limit); blue-grey where NaN (outside the mask)."""
    t = np.clip(np.nan_to_num(distance, nan=0.0) / limit, 0.0, 1.0)
    c = np.column_stack([np.ones_like(t), np.clip(1.0 - t, 0.0, 1.0) ** 0.5, np.clip(1.0 - 2.0 * t, 0.0, 1.0)])
    c = np.where(np.isnan(distance)[:, None], [0.55, 0.6, 0.7], c)
    return np.rint(c * 255).astype(np.uint8)


UNOBSERVED_COLOR = np.array([110, 150, 235])   # the registered face where the scan is silent (the prior's)
OBSERVED_COLOR = np.array([205, 200, 195])     # and where it is not, when the scan has no colours


def observed_colors(reg) -> np.ndarray:
    """(n, 3) uint8 colours of a registered face: its own (or a plain grey) where the scan observes
    it, tinted blue where the scan is silent and the face is the PCA prior's posterior mean."""
    base = OBSERVED_COLOR[None, :] if reg.colors is None else np.asarray(reg.colors, float)
    c = np.broadcast_to(base, (len(reg.vertices), 3)).astype(float)
    c = np.where(reg.observed[:, None], c, 0.35 * c + 0.65 * UNOBSERVED_COLOR)
    return np.clip(np.rint(c), 0, 255).astype(np.uint8)


def contact_sheet(scans, results, faces, names):
    """scan | registered (blue where the scan is silent) | scan coloured by its distance to the
    registered face, one row per face."""
    from stimuli.render import Framing, Renderer, contact_sheet as tile

    images, labels = [], []
    with Renderer(SHEET_CELL * 2) as renderer:
        for (v, f, colors), reg, name in zip(scans, results, names):
            # show the scan in the registered face's frame so the three share one framing
            sv = v @ reg.to_template[:3, :3].T + reg.to_template[:3, 3]
            framing = Framing.of(sv, reg.vertices, yaw=30.0)
            heat = heat_colors(reg.distances, HEAT_RANGE_FRACTION * reg.extent)
            images += [renderer.render(sv, f, framing=framing, vertex_colors=colors),
                       renderer.render(reg.vertices, faces, framing=framing, vertex_colors=observed_colors(reg)),
                       renderer.render(sv, f, framing=framing, vertex_colors=heat)]
            labels += [f"{name}: scan", f"registered, {reg.observed.mean():.0%} seen (blue: prior)",
                       f"distance: white 0, red >= {HEAT_RANGE_FRACTION:.1%} of size"]
    return tile(images, labels, columns=3, cell=SHEET_CELL)
