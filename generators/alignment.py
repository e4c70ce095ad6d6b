"""Rigid and similarity alignment of point sets: the one home of Procrustes / Kabsch / Umeyama.

:func:`procrustes` is the weighted least-squares alignment ``s R source + t ~
target`` with flags for reflection, translation and scale (trimesh's
``procrustes`` has the same flags); :func:`kabsch` is its rotation-only case
(no scale) and :func:`umeyama` its similarity case, both with weights.  The
photo fit, the photo calibration and scan registration use them.

:func:`fit_rigid` is the unweighted Kabsch fit as a :class:`RigidTransform`
(apply / invert), on BLAS products: the stimuli's bytes depend on its
rounding, so it keeps its own arithmetic (it agrees with :func:`kabsch` to
rounding; a test checks that).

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


def procrustes(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None, *,
               reflection: bool = False, translation: bool = True, scale: bool = True) -> tuple:
    """Weighted least-squares alignment of ``source`` onto ``target``.

    Minimises ``sum_i w_i |s R source_i + t - target_i|^2`` (Umeyama 1991).

    Parameters
    ----------
    source, target : (k, d) float, corresponding points
    weights : (k,) float >= 0 or None (all 1); only their ratios matter
    reflection : bool, allow ``det R = -1`` (else R is a proper rotation)
    translation : bool, fit ``t`` (else ``t = 0``: no centring)
    scale : bool, fit ``s`` (else ``s = 1``)

    Returns
    -------
    s : float, R : (d, d) float64, t : (d,) float64

    Examples
    --------
    >>> import numpy as np
    >>> x = np.array([[0., 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    >>> s, r, t = procrustes(x, 2.0 * x + [1.0, 0, 0])
    >>> round(s, 6), np.allclose(r, np.eye(3)), np.round(t, 6).tolist()
    (2.0, True, [1.0, 0.0, 0.0])
    """
    src = np.asarray(source, dtype=float)
    tgt = np.asarray(target, dtype=float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    if translation:
        mu_s, mu_t = w @ src, w @ tgt
        xs, xt = src - mu_s, tgt - mu_t
    else:
        mu_s, mu_t = np.zeros(src.shape[1]), np.zeros(tgt.shape[1])
        xs, xt = src, tgt
    u, d, vt = np.linalg.svd((w[:, None] * xt).T @ xs)
    sign = np.ones(len(d))
    if not reflection:
        # a degenerate (planar or collinear) set has det 0: keep the rotation proper
        sign[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    sign = np.diag(sign)
    rot = u @ sign @ vt
    if not scale:
        return 1.0, rot, mu_t - rot @ mu_s
    s = float(np.trace(np.diag(d) @ sign) / (w * (xs ** 2).sum(axis=1)).sum())
    return s, rot, mu_t - s * rot @ mu_s


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> tuple:
    """Weighted rotation and translation (R, t) minimising ``sum w |R source + t - target|^2``
    (det R = +1): :func:`procrustes` without scale."""
    _, rot, t = procrustes(source, target, weights, scale=False)
    return rot, t


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> tuple:
    """Weighted similarity (s, R, t) minimising ``sum w |s R source + t - target|^2``
    (det R = +1): :func:`procrustes` with its defaults."""
    return procrustes(source, target, weights)


def fit_rigid(points: np.ndarray, reference: np.ndarray) -> RigidTransform:
    """Least-squares rotation + translation taking ``points`` onto ``reference`` (unweighted
    :func:`kabsch`, as a transform; its own arithmetic, see the module docstring)."""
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
