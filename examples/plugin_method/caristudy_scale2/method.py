"""Method ``scale2``: the face's deviation from the population's mean face, scaled.

The input is rigidly aligned onto the mean face (rotation and translation,
least squares), its difference from the mean is multiplied by ``factor``,
and the result is moved back into the input's own frame.  ``factor = 1``
returns the input, ``0`` the mean face, ``2`` doubles every difference.
Unlike EDFM, the whole difference is scaled, not only its part in the
population's PCA space.

A caricature method is a function
``caricaturize(vertices, *, face_set, **params) -> (n, 3) array``; its module
may declare ``PARAMS`` (a tuple of ``generators.params.Param``, checked and
shown by caristudy) and ``SUMMARY`` (one line for ``caristudy generate --list``).
"""
from __future__ import annotations

import numpy as np

from generators.params import Param

SUMMARY = "the deviation from the population's mean face, scaled by a factor (example plugin)"

PARAMS = (
    Param("factor", 2.0, 0.0, 4.0, help="scale of the difference from the mean face (1 = the input)"),
)


def _rigid(points: np.ndarray, reference: np.ndarray):
    """Rotation r and translation t with points @ r.T + t ~ reference (Kabsch)."""
    pc, rc = points.mean(axis=0), reference.mean(axis=0)
    u, _, vt = np.linalg.svd((points - pc).T @ (reference - rc))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, rc - pc @ r.T


def caricaturize(vertices, *, face_set, factor: float = 2.0) -> np.ndarray:
    """Scale the difference between ``vertices`` (n, 3, the face set's topology)
    and the face set's mean face by ``factor``."""
    v = np.asarray(vertices, dtype=np.float64)
    mean = np.asarray(face_set.stats.mean, dtype=np.float64)
    r, t = _rigid(v, mean)
    aligned = v @ r.T + t
    scaled = mean + factor * (aligned - mean)
    return (scaled - t) @ r
