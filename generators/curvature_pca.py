"""The curvature exaggeration module of the paper's rule-based method (sec. 3.3):
EDFM on the PCA scores of standardized mesh gradients, one PCA per region.

Offline, for every face of the population, the edge-based gradient
``g = E x`` (the three edge vectors of each triangle: 15,040 x 3 x 3 values
on the default mesh) is standardized per entry, ``g_std = (g - g_mean) / sd``,
and a PCA is fitted on ``w_r * g_std`` for the full face (w = 1) and for each
region r (w = the triangle's region weight).  At run time the input's scores
``t`` are scaled, ``t' = t * max(f * sigma_c, 1)`` with
``sigma_c = sqrt(lambda_c / lambda_max)``, the exaggerated gradients are
``g + sd * ((t' - t) W^T)`` and the mesh is rebuilt from them in the
least-squares sense with the border vertices fixed (``E^T E x = E^T g'``).

Two exact simplifications make a face cost two small dense products and one
back-substitution:

- Only components that some allowed weight can change are kept: ``sigma_c >=
  1 / MAX_FACTOR``; the others have ``max(f sigma_c, 1) = 1`` for every
  ``f <= MAX_FACTOR`` and drop out of the formula.
- Everything linear is folded into the vertex domain once: the scores are
  ``t = P x - p0`` and the change of the right-hand side is ``Q (t' - t)``
  with ``P = (E^T (w W / sd))^T`` and ``Q = E^T (sd W)``, stored as float32
  (~270 by 3 x 7,664 on the default mesh).  The reconstruction of each
  component's ``Q`` is solved once too (:func:`reconstruction_shifts`).

The residual of the input outside the PCA subspace is kept (the paper
rebuilds from the projection alone): weights 0 then return the input
exactly, and the exaggeration still only amplifies the principal
components, which is what removes the noise in the paper's Figure 3.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from generators import operators as op

MAX_FACTOR = 10.0          # largest factor f accepted (Table 1's largest is 8)


@dataclass(frozen=True)
class CurvatureModel:
    """Per-region gradient PCAs folded into the vertex domain.

    For region ``r`` (``names``) the rows ``starts[r]:starts[r+1]`` of
    ``project`` / ``lift`` belong to its components, ordered by decreasing
    ``sigma`` (normalised standard deviation, 1 for the first).
    """

    names: tuple
    starts: np.ndarray       # (len(names) + 1,) int
    sigma: np.ndarray        # (c,) float64
    project: np.ndarray      # (c, 3n) float32: t = project @ x.ravel() - offset
    offset: np.ndarray       # (c,) float64
    lift: np.ndarray         # (c, 3n) float32: delta rhs = dt @ lift

    def arrays(self) -> dict:
        return {"names": np.array(self.names), "starts": self.starts, "sigma": self.sigma,
                "project": self.project, "offset": self.offset, "lift": self.lift}

    @classmethod
    def from_arrays(cls, d) -> "CurvatureModel":
        return cls(tuple(d["names"].tolist()), d["starts"], d["sigma"], d["project"],
                   d["offset"], d["lift"])

    def coefficients(self, vertices: np.ndarray, weights: dict) -> list:
        """``[(rows, dt)]``: the components each region's weight changes and
        their score changes ``t' - t = (f sigma - 1) t`` (empty if none)."""
        flat = np.asarray(vertices, float).ravel().astype(np.float32)
        out = []
        for j, name in enumerate(self.names):
            f = float(weights.get(name, 0.0))
            lo, hi = int(self.starts[j]), int(self.starts[j + 1])
            sigma = self.sigma[lo:hi]
            used = int(np.count_nonzero(f * sigma > 1.0))  # sigma decreases
            if used:
                rows = slice(lo, lo + used)
                t = (self.project[rows] @ flat).astype(np.float64) - self.offset[rows]
                out.append((rows, ((f * sigma[:used] - 1.0) * t).astype(np.float32)))
        return out

    def rhs_change(self, vertices: np.ndarray, weights: dict) -> np.ndarray | None:
        """Change ``(n, 3)`` of ``E^T g`` for the given region weights (None if
        no weight changes anything)."""
        terms = self.coefficients(vertices, weights)
        if not terms:
            return None
        total = sum(dt @ self.lift[rows] for rows, dt in terms)
        return total.astype(np.float64).reshape(np.shape(vertices))


def reconstruction_shifts(model: CurvatureModel, solver: op.ConstrainedSolver) -> np.ndarray:
    """(c, 3n) float32: the least-squares reconstruction's displacement for a
    unit score change of each component (``solver.correction`` of its lift),
    so that a face costs a product instead of a back-substitution."""
    c, n3 = model.lift.shape
    rhs = model.lift.astype(np.float64).reshape(c, n3 // 3, 3).transpose(1, 0, 2).reshape(n3 // 3, -1)
    shift = solver.correction(rhs)                                    # (n, 3c)
    return shift.reshape(n3 // 3, c, 3).transpose(1, 0, 2).reshape(c, n3).astype(np.float32)


def edge_endpoints(faces):
    """(3f,) tails and heads of the edge rows of :func:`operators.edge_operator`."""
    f = np.asarray(faces, np.int64)
    return f.ravel(), f[:, [1, 2, 0]].ravel()


def fit_curvature_model(population, faces, region_weights: dict, *, progress=True) -> CurvatureModel:
    """Fit the per-region gradient PCAs.

    Parameters
    ----------
    population : (m, n, 3) aligned faces
    faces : (f, 3) triangles
    region_weights : {name: (f,) triangle weights}; use ones for the full face

    Notes
    -----
    The standardized, weighted gradients are linear in the vertices,
    ``Z_r = Xc H_r`` with ``Xc`` the centred population (m, 3n) and ``H_r``
    sparse (the edge operator scaled by ``w / sd``).  So the Gram matrix is
    ``Xc (H_r H_r^T) Xc^T`` and the vertex-domain matrices ``P`` and ``Q``
    follow from ``Xc^T U`` without forming the (m, 9f) gradient matrix:
    ``P_r = (H_r H_r^T) Xc^T U S^-1`` and ``Q_r = (E^T diag(w) E) Xc^T U S^-1``.
    """
    X = np.asarray(population, np.float64)
    m, n, _ = X.shape
    mean = X.mean(axis=0)
    xc = (X - mean).reshape(m, 3 * n)
    xc32 = xc.astype(np.float32)       # the dense products run in float32 (2x faster)
    tails, heads = edge_endpoints(faces)
    sd = _edge_sd(xc.reshape(m, n, 3), tails, heads)                # (3f, 3)
    names = tuple(region_weights)
    sigmas, starts, projects, lifts = [], [0], [], []
    for r in tqdm(names, desc="gradient PCA", disable=not progress, leave=False):
        w = np.repeat(np.asarray(region_weights[r], np.float64), 3)   # per edge row
        score_metric = _interleaved(tails, heads, (w[:, None] / sd) ** 2, n)
        lift_metric = _interleaved(tails, heads, np.repeat(w[:, None], 3, axis=1), n)
        y = (score_metric @ xc.T).astype(np.float32)                   # (3n, m)
        lam, u = _top_eigen(xc32 @ y)
        sigma = np.sqrt(lam / lam[0])
        u = u / np.sqrt(lam)
        projects.append((y @ u).T)                                     # (c, 3n)
        lifts.append((lift_metric @ (xc32.T @ u).astype(np.float64)).T)
        sigmas.append(sigma)
        starts.append(starts[-1] + len(lam))
    project = np.concatenate(projects).astype(np.float32)
    return CurvatureModel(names, np.array(starts), np.concatenate(sigmas), project,
                          project.astype(np.float64) @ mean.ravel(),
                          np.concatenate(lifts).astype(np.float32))


def _top_eigen(gram):
    """Eigenpairs of a symmetric Gram matrix with sigma >= 1 / MAX_FACTOR,
    decreasing (only those can be exaggerated)."""
    lam, u = np.linalg.eigh(0.5 * (gram + gram.T).astype(np.float64))
    lam, u = lam[::-1], u[:, ::-1]
    c = int(np.count_nonzero(lam >= lam[0] / MAX_FACTOR ** 2))
    return lam[:c], u[:, :c]


def _edge_sd(xc, tails, heads, block: int = 8192) -> np.ndarray:
    """Per-entry standard deviation (3f, 3) of the population's edge vectors
    (computed once per undirected edge: both directions have the same sd)."""
    pairs = np.sort(np.column_stack([tails, heads]), axis=1)
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    out = np.empty((len(edges), 3))
    for s in range(0, len(edges), block):
        e = edges[s:s + block]
        d = xc[:, e[:, 1]] - xc[:, e[:, 0]]                           # (m, b, 3), centred
        out[s:s + block] = np.sqrt(np.einsum("mbk,mbk->bk", d, d) / (len(xc) - 1))
    return np.where(out > 0, out, 1.0)[inverse.ravel()]


def _interleaved(tails, heads, weight, n) -> sp.csr_matrix:
    """(3n, 3n) ``sum_rows weight[row, k] (e_h - e_t)(e_h - e_t)^T`` in coordinate k,
    coordinates interleaved (index 3 * vertex + k): ``E^T diag(weight_k) E`` per k."""
    rows, cols, vals = [], [], []
    for k in range(3):
        wk = weight[:, k]
        h, t = 3 * heads + k, 3 * tails + k
        rows += [h, t, h, t]
        cols += [h, t, t, h]
        vals += [wk, wk, -wk, -wk]
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(3 * n, 3 * n))


def graph_laplacian_solver(faces, n_vertices, fixed) -> op.ConstrainedSolver:
    """Least-squares reconstruction from edge vectors: ``E^T E`` with ``fixed``."""
    E = op.edge_operator(faces, n_vertices)
    return op.ConstrainedSolver((E.T @ E).tocsr(), fixed)


def exaggerate_curvature(vertices, model: CurvatureModel, solver: op.ConstrainedSolver,
                         weights: dict, shifts: np.ndarray | None = None) -> np.ndarray:
    """Curvature-exaggerated copy of aligned ``vertices`` (n, 3): the
    least-squares reconstruction with the solver's fixed vertices, through the
    precomputed ``shifts`` (:func:`reconstruction_shifts`) when given, else
    one back-substitution."""
    x = np.asarray(vertices, float)
    if shifts is None:
        change = model.rhs_change(x, weights)
        return x.copy() if change is None else x + solver.correction(change)
    terms = model.coefficients(x, weights)
    if not terms:
        return x.copy()
    move = sum(dt @ shifts[rows] for rows, dt in terms)
    return x + move.astype(np.float64).reshape(x.shape)
