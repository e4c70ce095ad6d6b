"""Rigid alignment of a mesh onto a reference (rotation + translation, no scale).

The population statistics describe faces in the face set's frame (its members
are Procrustes-aligned).  Methods that use them (EDFM, the gradient-PCA +
kNN method, the distinctiveness measures) therefore align the input onto the
population mean, work there and map the result back, which makes them
equivariant under rotations and translations of the input.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RigidTransform:
    """``y = (x - source_centre) @ rotation.T + target_centre``."""

    rotation: np.ndarray
    source_centre: np.ndarray
    target_centre: np.ndarray

    # one product and one broadcast add each (a face per call: ~0.1 ms)
    def apply(self, points: np.ndarray) -> np.ndarray:
        return (np.ascontiguousarray(points, dtype=float) @ self.rotation.T
                + (self.target_centre - self.source_centre @ self.rotation.T))

    def invert(self, points: np.ndarray) -> np.ndarray:
        return (np.ascontiguousarray(points, dtype=float) @ self.rotation
                + (self.source_centre - self.target_centre @ self.rotation))


def fit_rigid(points: np.ndarray, reference: np.ndarray) -> RigidTransform:
    """Least-squares rotation + translation taking ``points`` onto ``reference`` (Kabsch)."""
    # contiguous copies: the BLAS kernels (and their rounding) then do not
    # depend on the caller's memory layout
    p = np.ascontiguousarray(points, dtype=float)
    r = np.ascontiguousarray(reference, dtype=float)
    # centroids and cross-covariance as BLAS products: numpy's axis-0 mean of
    # an (n, 3) array is ~20x slower than ones @ p
    ones = np.full(len(p), 1.0 / len(p))
    pc, rc = ones @ p, ones @ r
    h = p.T @ r - len(p) * np.outer(pc, rc)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return RigidTransform(rot, pc, rc)


def in_frame(vertices: np.ndarray, reference: np.ndarray, edit) -> np.ndarray:
    """Apply ``edit`` to ``vertices`` aligned onto ``reference``; return the
    result in the input's own frame."""
    transform = fit_rigid(vertices, reference)
    return transform.invert(edit(transform.apply(vertices)))
