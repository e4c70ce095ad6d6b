"""Discrete differential operators on triangle meshes, and constrained solves.

Conventions
-----------
Vertices are ``(n, 3)`` float arrays, triangles ``(f, 3)`` int arrays.  A
per-face vector field is stored ``(f, 3)`` (one 3-vector per triangle); the
sparse operators below act on the vertex axis, so applying one to a whole
``(n, 3)`` vertex array gives the field of each coordinate function at once
(``G @ x`` is ``(3f, 3)``: rows ``3*t + a`` hold component ``a`` of the
gradient in triangle ``t``, columns the coordinates x, y, z).

- :func:`gradient_operator` ``G`` (3f, n): gradient of a piecewise-linear
  function, constant in each triangle.
- :func:`divergence_operator` ``D`` (n, 3f): the area-weighted (weak)
  divergence, with the sign chosen so that ``D @ G`` is the cotangent
  Laplacian below (symmetric positive semi-definite).
- :func:`cotangent_laplacian` ``L`` (n, n): the classic cotangent formula,
  ``L_ij = -(cot a_ij + cot b_ij) / 2``; equals ``D @ G``.
- :func:`edge_operator` ``E`` (3f, n): the paper's edge-based gradient, the
  three edge vectors of every triangle (purely combinatorial); ``E.T @ E`` is
  a graph Laplacian.

:class:`ConstrainedSolver` solves ``L x = b`` with some vertices fixed
(``L_UU x_U = b_U - L_UB x_B``) from one sparse LU factorization of ``L_UU``
(SuperLU), reused for every right-hand side.  :func:`cached` keeps
solvers keyed by the caller's key (topology, fixed set, and the reference
geometry when the matrix depends on it), so a factorization is computed once
per topology, not once per face.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from caristudy.errors import BadInput
from generators.faces.builtin import boundary_vertices  # noqa: F401  (re-exported: meshes' boundary)

SOLVER_CACHE_SIZE = 16   # factorizations kept in memory (a few MB each)
SOLVE_BLOCK = 16         # right-hand sides per SuperLU call
MIN_ANGLE_SIN = 1e-12    # guards cotangents of degenerate triangles


def _corners(vertices, faces):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    # np.take is several times faster than fancy indexing here
    return (v, f, np.take(v, f[:, 0], axis=0), np.take(v, f[:, 1], axis=0),
            np.take(v, f[:, 2], axis=0))


def _cross(u, w):
    """Row-wise cross product (np.cross is several times slower on (f, 3))."""
    out = np.empty_like(u)
    out[:, 0] = u[:, 1] * w[:, 2] - u[:, 2] * w[:, 1]
    out[:, 1] = u[:, 2] * w[:, 0] - u[:, 0] * w[:, 2]
    out[:, 2] = u[:, 0] * w[:, 1] - u[:, 1] * w[:, 0]
    return out


def _norm(u):
    return np.sqrt(np.einsum("ij,ij->i", u, u))


def face_normals_areas(vertices, faces):
    """Unit normals ``(f, 3)`` and areas ``(f,)`` of the triangles."""
    _, _, a, b, c = _corners(vertices, faces)
    cross = _cross(b - a, c - a)
    double = _norm(cross)
    normals = cross / np.maximum(double, 1e-300)[:, None]
    return normals, 0.5 * double


def face_areas(vertices, faces) -> np.ndarray:
    return face_normals_areas(vertices, faces)[1]


def vertex_areas(vertices, faces) -> np.ndarray:
    """Barycentric vertex areas ``(n,)`` (a third of each incident triangle)."""
    f = np.asarray(faces, dtype=np.int64)
    area = face_areas(vertices, f)
    return np.bincount(f.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(vertices))


def corner_angles(vertices, faces) -> np.ndarray:
    """Interior angles ``(f, 3)``; column ``k`` is the angle at corner ``k``."""
    return angles_and_areas(vertices, faces)[0]


def angles_and_areas(vertices, faces):
    """Interior angles ``(f, 3)`` (column k at corner k) and areas ``(f,)``,
    from one pass over the triangles."""
    _, _, a, b, c = _corners(vertices, faces)
    ab, bc, ca = b - a, c - b, a - c
    double_area = _norm(_cross(ab, -ca))  # |sin| * |u| |w| is the same at every corner
    dots = np.column_stack([-np.einsum("ij,ij->i", ab, ca), -np.einsum("ij,ij->i", bc, ab),
                            -np.einsum("ij,ij->i", ca, bc)])
    return np.arctan2(double_area[:, None], dots), 0.5 * double_area


def gradient_operator(vertices, faces) -> sp.csr_matrix:
    """Per-face gradient ``G`` (3f, n) of piecewise-linear vertex functions.

    In a triangle (i, j, k) with unit normal N and area A the gradient of the
    hat function of vertex i is ``N x (x_k - x_j) / (2A)``.
    """
    v, f, a, b, c = _corners(vertices, faces)
    normals, area = face_normals_areas(v, f)
    if (area <= 0).any():
        raise BadInput(f"triangle {int(np.flatnonzero(area <= 0)[0])} has zero area")
    inv2a = 1.0 / (2.0 * area)
    # hat-function gradients of the three corners, each (f, 3)
    grads = [_cross(normals, c - b) * inv2a[:, None],
             _cross(normals, a - c) * inv2a[:, None],
             _cross(normals, b - a) * inv2a[:, None]]
    nf = len(f)
    rows = (3 * np.arange(nf)[:, None] + np.arange(3)[None, :])       # (f, 3) component rows
    r = np.concatenate([rows.ravel()] * 3)
    cidx = np.concatenate([np.repeat(f[:, k], 3) for k in range(3)])
    vals = np.concatenate([g.ravel() for g in grads])
    return sp.csr_matrix((vals, (r, cidx)), shape=(3 * nf, len(v)))


def divergence_operator(vertices, faces) -> sp.csr_matrix:
    """Weak divergence ``D = G^T diag(A)`` (n, 3f) of per-face vector fields.

    The sign makes ``D @ G`` the positive semi-definite cotangent Laplacian, so
    Poisson reconstruction of a target field ``X`` reads ``(D G) x = D X``.
    """
    G = gradient_operator(vertices, faces)
    area = np.repeat(face_areas(vertices, faces), 3)
    return (G.T @ sp.diags(area)).tocsr()


def cotangent_laplacian(vertices, faces) -> sp.csr_matrix:
    """Cotangent Laplacian ``L`` (n, n), symmetric positive semi-definite.

    ``L_ij = -(cot a_ij + cot b_ij) / 2`` for an edge (i, j) with opposite
    angles a_ij, b_ij (one of them on a boundary edge), ``L_ii = -sum_j L_ij``.
    """
    v, f, a, b, c = _corners(vertices, faces)
    n = len(v)
    rows, cols, vals = [], [], []
    # the corner opposite edge (q, r) sits at p
    for p, q, r, iq, ir in ((a, b, c, f[:, 1], f[:, 2]), (b, c, a, f[:, 2], f[:, 0]),
                            (c, a, b, f[:, 0], f[:, 1])):
        u, w = q - p, r - p
        sin = np.maximum(_norm(_cross(u, w)), MIN_ANGLE_SIN)
        cot = np.einsum("ij,ij->i", u, w) / sin
        rows += [iq, ir]
        cols += [ir, iq]
        vals += [-0.5 * cot, -0.5 * cot]
    off = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(n, n))
    return (off - sp.diags(np.asarray(off.sum(axis=1)).ravel())).tocsr()


def edge_operator(faces, n_vertices: int) -> sp.csr_matrix:
    """Edge-based gradient ``E`` (3f, n): rows ``3t + e`` give edge e of
    triangle t, ``x_j - x_i`` for the edges (i->j) = (0->1, 1->2, 2->0)."""
    f = np.asarray(faces, dtype=np.int64)
    nf = len(f)
    heads = f[:, [1, 2, 0]].ravel()
    tails = f.ravel()
    r = np.arange(3 * nf)
    return sp.csr_matrix((np.concatenate([np.ones(3 * nf), -np.ones(3 * nf)]),
                          (np.concatenate([r, r]), np.concatenate([heads, tails]))),
                         shape=(3 * nf, int(n_vertices)))


class ConstrainedSolver:
    """Solve ``M x = b`` for the free vertices with the fixed ones prescribed.

    ``M`` (n, n) is symmetric positive (semi-)definite, e.g. a Laplacian
    (definite when no vertex is fixed);
    with ``U`` the free and ``B`` the fixed vertices the solve is
    ``M_UU x_U = b_U - M_UB x_B``.  ``M_UU`` is factorized once (SuperLU,
    minimum-degree ordering on its symmetric pattern); every solve is then a
    pair of sparse triangular back-substitutions.
    """

    def __init__(self, matrix, fixed):
        M = sp.csr_matrix(matrix)
        n = M.shape[0]
        fixed = np.unique(np.asarray(fixed, dtype=np.int64))
        free_mask = np.ones(n, dtype=bool)
        free_mask[fixed] = False
        self.n = n
        self.fixed = fixed
        self.free = np.flatnonzero(free_mask)
        self.M = M
        self._M_UB = M[self.free][:, fixed].tocsr()
        self._lu = spla.splu(M[self.free][:, self.free].tocsc(), permc_spec="MMD_AT_PLUS_A",
                             options={"SymmetricMode": True})

    def solve(self, rhs, fixed_values) -> np.ndarray:
        """Full solution ``(n, k)`` for right-hand sides ``(n, k)`` and the
        values ``(len(fixed), k)`` of the fixed vertices."""
        rhs = np.asarray(rhs, dtype=np.float64)
        xb = np.asarray(fixed_values, dtype=np.float64)
        out = np.empty_like(rhs)
        out[self.fixed] = xb
        out[self.free] = self._back_substitute(rhs[self.free] - self._M_UB @ xb)
        return out

    def correction(self, delta_rhs) -> np.ndarray:
        """Change ``(n, k)`` of the solution when the right-hand side changes by
        ``delta_rhs`` and the fixed values do not (zero at fixed vertices)."""
        delta = np.asarray(delta_rhs, dtype=np.float64)
        out = np.zeros_like(delta)
        out[self.free] = self._back_substitute(delta[self.free])
        return out

    def _back_substitute(self, b):
        # SuperLU slows down sharply with many right-hand sides at once (7 s
        # for 477 columns, 0.15 s in Fortran-ordered blocks of 16)
        if b.ndim == 1 or b.shape[1] <= SOLVE_BLOCK:
            return self._lu.solve(np.asfortranarray(b))
        return np.column_stack([self._lu.solve(np.asfortranarray(b[:, i:i + SOLVE_BLOCK]))
                                for i in range(0, b.shape[1], SOLVE_BLOCK)])


_CACHE: "OrderedDict[tuple, object]" = OrderedDict()


def cached(key: tuple, build):
    """The factorization (or bundle of operators) stored under ``key``, built
    by ``build()`` on first use; the least recently used are dropped."""
    value = _CACHE.get(key)
    if value is None:
        value = build()
        _CACHE[key] = value
        while len(_CACHE) > SOLVER_CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return value


def array_key(*arrays) -> str:
    """Short content hash of arrays (for cache keys)."""
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
