"""Expression blend targets of anny's data, restricted to the facial mask.

Face-unit targets (``faceunits01/targets/faceunits/*.target``) are plain text,
one ``vertex_id dx dy dz`` line per moved vertex, indexed on anny's base mesh
in decimetres, like the gzipped MakeHuman targets.  Blend targets are linear,
so an expression is the weighted sum of its units' offsets (what MakeHuman
itself does), and the fine mask's offsets are ``S @ coarse offsets``.
"""
from __future__ import annotations

import gzip
from functools import lru_cache
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from generators.expressions import recipes
from generators.faces import anny_data, load_face_model
from generators.faces.face_model import DM_TO_M

FACEUNITS_DIR = ("faceunits01", "targets", "faceunits")


def faceunit_path(name: str) -> Path:
    return anny_data.anny_data_dir().joinpath(*FACEUNITS_DIR) / f"{name}.target"


def read_sparse_target(path: Path, n_vertices: int) -> np.ndarray:
    """A ``.target`` or ``.target.gz`` file as a dense (n_vertices, 3) offset array."""
    path = Path(path)
    if not path.exists():
        raise BadInput(f"blend target {path} does not exist")
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as fh:
        text = fh.read()
    offsets = np.zeros((n_vertices, 3))
    if text.strip():
        rows = np.array(text.split(), dtype=float).reshape(-1, 4)
        offsets[rows[:, 0].astype(int)] = rows[:, 1:4]
    return offsets


@lru_cache(maxsize=1)
def mask_vertex_ids() -> np.ndarray:
    """Base-mesh indices of the built-in mask's coarse vertices (the face model's template)."""
    from generators.faces.mask import cut_facial_mask

    base = anny_data.load_base_mesh()
    labels = anny_data.quad_labels(base)
    cut = cut_facial_mask(base.vertices, base.quads[labels == anny_data.HEAD_LABEL])
    model = load_face_model()
    if len(cut.vertex_ids) != len(model.template) or not np.allclose(base.vertices[cut.vertex_ids],
                                                                     model.template):
        raise RuntimeError("the facial mask cut no longer matches the cached face model; "
                           "delete the cache directory's faces/ folder")
    return cut.vertex_ids


@lru_cache(maxsize=None)
def faceunit_offsets(name: str) -> np.ndarray:
    """(k, 3) coarse-mask offsets of one face unit, decimetres."""
    base = anny_data.load_base_mesh()
    return read_sparse_target(faceunit_path(name), len(base.vertices))[mask_vertex_ids()]


def expression_offsets(expression: str) -> np.ndarray:
    """(k, 3) coarse-mask offsets of an expression at full strength, decimetres."""
    out = np.zeros((len(mask_vertex_ids()), 3))
    for target, weight in recipes.target_weights(expression).items():
        out += weight * faceunit_offsets(target)
    return out


def expression_offsets_fine(expression: str) -> np.ndarray:
    """(n, 3) fine-mask offsets of an expression at full strength, metres."""
    model = load_face_model()
    return DM_TO_M * (model.subdivision @ expression_offsets(expression))
