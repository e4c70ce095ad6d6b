"""Contact sheets of caricatures: the original and each method, per identity.

``python -m generators.preview --out docs/generators_contact_sheet.png``
renders the study's view (30 degrees of yaw) of the first identities of the
study with the methods' default parameters; one row per identity, all
images of a row framed alike so that sizes compare.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

DEFAULT_METHODS = ("edfm", "sela", "geo1", "geo2")
DEFAULT_IDENTITIES = (0, 3, 1, 5)   # id01, id04, id02, id06: two men and two women


def render_rows(rows, faces, labels, *, size: int = 512, cell: int = 300):
    """A contact sheet (PIL image) of ``rows`` (lists of (n, 3) vertex arrays)."""
    from stimuli.render import Framing, Renderer, contact_sheet

    images = []
    with Renderer(size) as renderer:
        for row in tqdm(rows, desc="rendering", unit="row", leave=False):
            framing = Framing.of(*row)
            images += [renderer.render(v, faces, framing=framing) for v in row]
    return contact_sheet(images, labels, columns=len(rows[0]), cell=cell)


def method_sheet(identities=DEFAULT_IDENTITIES, methods=DEFAULT_METHODS, *, face_set=None,
                 params: dict | None = None, size: int = 512, cell: int = 300):
    """Contact sheet of the study identities ``identities`` (indices) under ``methods``."""
    from generators.faces import default_face_set, study_faces
    from generators.quality import quality_flags
    from generators.registry import caricaturize, keeps_fixed_vertices, resolve_params

    face_set = face_set or default_face_set()
    names, vertices, _ = study_faces()          # the study's 12 (the sample depends on n)
    params = params or {}
    rows, labels = [], []
    for i in identities:
        x = vertices[i]
        row, lab = [x], [f"{names[i]} original"]
        for m in methods:
            y = caricaturize(m, x, face_set=face_set, **params.get(m, {}))
            flags = quality_flags(x, y, face_set,
                                  expect_fixed=keeps_fixed_vertices(m, resolve_params(m, params.get(m))))
            row.append(y)
            lab.append(f"{names[i]} {m}  flipped {flags['flipped_triangles']}"
                       f"{'' if flags['ok'] else '  (not ok)'}")
        rows.append(row)
        labels += lab
    return render_rows(rows, face_set.faces, labels, size=size, cell=cell)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="PNG file to write")
    parser.add_argument("--identities", type=int, nargs="+", default=list(DEFAULT_IDENTITIES),
                        help="indices into the study's identities (0 = id01)")
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    parser.add_argument("--cell", type=int, default=300, help="pixels per image")
    args = parser.parse_args(argv)
    sheet = method_sheet(args.identities, args.methods, cell=args.cell)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
