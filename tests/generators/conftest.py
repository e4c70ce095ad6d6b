"""Fixtures of the generator tests: the built-in face set and study faces,
and small meshes for checks against dense reference computations."""
from __future__ import annotations

import numpy as np
import pytest

from generators.faces import default_face_set, study_faces


@pytest.fixture(scope="session")
def face_set():
    return default_face_set()


@pytest.fixture(scope="session")
def faces_of_study():
    """(names, vertices (12, n, 3)) of the study's identities."""
    names, vertices, _ = study_faces()
    return names, vertices


def bumpy_grid(n: int = 9, seed: int = 0):
    """A height field over [0, 1]^2 with two bumps and a dip, plus noise:
    (vertices, faces) with one boundary loop and curvature of both signs."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    z = (0.35 * np.exp(-((u - 0.35) ** 2 + (v - 0.4) ** 2) / 0.03)
         + 0.25 * np.exp(-((u - 0.7) ** 2 + (v - 0.65) ** 2) / 0.02)
         - 0.2 * np.exp(-((u - 0.65) ** 2 + (v - 0.25) ** 2) / 0.02))
    verts = np.column_stack([u.ravel(), v.ravel(), z.ravel()])
    verts[:, :2] += rng.normal(0, 0.01, size=(n * n, 2))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return verts, faces


def random_rotation(seed: int = 0) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q
