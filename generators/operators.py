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
(``L_UU x_U = b_U - L_UB x_B``) from one sparse Cholesky factorization of
``L_UU`` (CHOLMOD, through cholespy; SuperLU's LU where the matrix is not
positive definite), reused for every right-hand side.  :func:`cached` keeps
solvers keyed by the caller's key (topology, fixed set, and the reference
geometry when the matrix depends on it), so a factorization is computed once
per topology, not once per face.
"""
from __future__ import annotations

import hashlib

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from cholespy import CholeskySolverD, MatrixType

from caristudy_common.cache import LRUCache
from caristudy_common.errors import BadInput
from generators.faces.face_model import boundary_vertices  # noqa: F401  (re-exported: meshes' boundary)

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


def turned_over(reference, deformed, faces) -> np.ndarray:
    """Which triangles' normals turned by more than 90 degrees from ``reference`` to ``deformed``.

    Parameters
    ----------
    reference, deformed : (..., n, 3) float arrays, the same meshes before and after
        (leading axes are a batch)
    faces : (f, 3) int array

    Returns
    -------
    (..., f) bool array
    """
    f = np.asarray(faces, dtype=np.int64)

    def cross(m):
        m = np.asarray(m, dtype=np.float64)
        a, b, c = (m[..., f[:, i], :] for i in range(3))
        return np.cross(b - a, c - a)

    return np.einsum("...i,...i->...", cross(reference), cross(deformed)) < 0


def vertex_normals(vertices, faces) -> np.ndarray:
    """Area-weighted unit vertex normals (the sum of the incident triangles' cross products).

    Parameters
    ----------
    vertices : (n, 3) float, faces : (f, 3) int

    Returns
    -------
    (n, 3) float64; a vertex no triangle uses (or whose triangles cancel) gets zeros.

    The sums run corner by corner (every triangle's first corner, then the
    second, then the third), the order the stimuli's renders were made with,
    so that their shading stays bit-identical (trimesh's normals differ in the
    last bits).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    corners = f.T.ravel()
    n = np.column_stack([np.bincount(corners, weights=np.tile(fn[:, d], 3), minlength=len(v))
                         for d in range(3)])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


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
    angles, double_area = corner_angles_t(vertices, np.ascontiguousarray(np.asarray(faces, np.int64).T))
    return angles.T, 0.5 * double_area


def corner_angles_t(vertices, corners_t):
    """Interior angles ``(3, f)`` and twice the areas ``(f,)``, from the
    corner-major triangle array ``corners_t`` (3, f) (``faces.T``, contiguous).

    Coordinate-major arrays and contiguous index rows keep every step a flat
    vectorized loop: fancy indexing with a column of a C-ordered ``(f, 3)``
    array is ~5x slower, and this runs once per caricature.
    """
    vt = np.ascontiguousarray(np.asarray(vertices, np.float64).T)
    a, b, c = (np.take(vt, corners_t[k], axis=1) for k in range(3))
    e0, e1, e2 = b - a, c - b, a - c
    cx = e0[1] * e2[2] - e0[2] * e2[1]
    cy = e0[2] * e2[0] - e0[0] * e2[2]
    cz = e0[0] * e2[1] - e0[1] * e2[0]
    double_area = np.sqrt(cx * cx + cy * cy + cz * cz)  # |sin| |u| |w| is the same at every corner
    angles = np.empty((3, corners_t.shape[1]))
    # theta = pi/2 - arctan(cos / sin) at corners 0 and 1, the third from the
    # angle sum: numpy's arctan is ~2.5x faster than arctan2 (absolute error
    # ~1e-16 either way); a zero-area triangle gets 0 or pi
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, (u, w) in enumerate(((e0, e2), (e1, e0))):
            # the angle at corner k lies between edge k and the reversed edge k - 1
            cos_scaled = -(u[0] * w[0] + u[1] * w[1] + u[2] * w[2])
            np.arctan(np.divide(cos_scaled, double_area), out=angles[k])
    np.subtract(np.pi / 2, angles[:2], out=angles[:2])
    np.nan_to_num(angles[:2], copy=False, nan=0.0)
    np.subtract(np.pi - angles[0], angles[1], out=angles[2])
    return angles, double_area


class WeightedLaplacian:
    """The cotangent Laplacian of a fixed geometry with one weight per
    triangle, ``L_w = G^T diag(A w) G = D diag(w) G`` (each triangle's
    stiffness scaled by ``w_f``), assembled as one sparse product: the data of
    ``L_w`` is ``P @ w`` on the sparsity pattern of ``L``.

    ``laplacian.matrix(w) @ x`` equals ``D @ ((G @ x) * repeat(w, 3))`` for
    the operators of :func:`gradient_operator` / :func:`divergence_operator`
    at a fraction of the cost (one product of ``9f`` entries, then a matrix
    with the Laplacian's nonzeros).
    """

    def __init__(self, vertices, faces):
        f = np.asarray(faces, np.int64)
        n = len(vertices)
        hats, area = _hat_gradients(vertices, f)      # (f, 3 corners, 3 components), (f,)
        stiffness = area[:, None, None] * np.einsum("fpd,fqd->fpq", hats, hats)   # (f, 3, 3)
        rows = np.repeat(f, 3, axis=1).ravel()          # corner p of the (p, q) entry
        cols = np.tile(f, (1, 3)).ravel()               # corner q
        keys = rows * n + cols
        pattern, slot = np.unique(keys, return_inverse=True)
        self.shape = (n, n)
        self.indices = (pattern % n).astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(pattern // n, minlength=n))]).astype(np.int32)
        self.assembly = sp.csr_matrix((stiffness.ravel(), (slot.ravel(), np.repeat(np.arange(len(f)), 9))),
                                      shape=(len(pattern), len(f)))

    def matrix(self, weights) -> sp.csr_matrix:
        """``L_w`` (n, n) for per-triangle ``weights`` (f,)."""
        data = self.assembly @ np.asarray(weights, np.float64)
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


def _hat_gradients(vertices, faces):
    """(f, 3, 3) gradient of the hat function of each corner in its triangle,
    and the triangle areas (f,)."""
    v, f, a, b, c = _corners(vertices, faces)
    normals, area = face_normals_areas(v, f)
    if (area <= 0).any():
        raise BadInput(f"triangle {int(np.flatnonzero(area <= 0)[0])} has zero area")
    inv2a = (1.0 / (2.0 * area))[:, None]
    return np.stack([_cross(normals, c - b) * inv2a, _cross(normals, a - c) * inv2a,
                     _cross(normals, b - a) * inv2a], axis=1), area


def gradient_operator(vertices, faces) -> sp.csr_matrix:
    """Per-face gradient ``G`` (3f, n) of piecewise-linear vertex functions.

    In a triangle (i, j, k) with unit normal N and area A the gradient of the
    hat function of vertex i is ``N x (x_k - x_j) / (2A)``.
    """
    f = np.asarray(faces, dtype=np.int64)
    hats, _ = _hat_gradients(vertices, f)
    grads = [hats[:, k] for k in range(3)]
    nf = len(f)
    rows = (3 * np.arange(nf)[:, None] + np.arange(3)[None, :])       # (f, 3) component rows
    r = np.concatenate([rows.ravel()] * 3)
    cidx = np.concatenate([np.repeat(f[:, k], 3) for k in range(3)])
    vals = np.concatenate([g.ravel() for g in grads])
    return sp.csr_matrix((vals, (r, cidx)), shape=(3 * nf, len(vertices)))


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
    ``M_UU x_U = b_U - M_UB x_B``.  ``M_UU`` is factorized once, every solve
    is then a pair of sparse triangular back-substitutions: CHOLMOD's
    supernodal Cholesky factor (3 right-hand sides of the default mesh in
    ~0.7 ms, against ~2-3 ms for SuperLU's LU of the same matrix), or SuperLU
    when ``M_UU`` turns out not to be positive definite.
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
        M_UU = M[self.free][:, self.free].tocoo()
        try:
            self._cholesky = CholeskySolverD(len(self.free), M_UU.row.astype(np.int32),
                                             M_UU.col.astype(np.int32), M_UU.data.astype(np.float64),
                                             MatrixType.COO)
            self._lu = None
        except ValueError:   # "Matrix is not positive definite!"
            self._cholesky = None
            self._lu = spla.splu(M_UU.tocsc(), permc_spec="MMD_AT_PLUS_A",
                                 options={"SymmetricMode": True})

    @property
    def method(self) -> str:
        """``"cholesky"`` or ``"lu"``: which factorization serves the solves."""
        return "cholesky" if self._cholesky is not None else "lu"

    def solve(self, rhs, fixed_values) -> np.ndarray:
        """Full solution ``(n, k)`` for right-hand sides ``(n, k)`` and the
        values ``(len(fixed), k)`` of the fixed vertices."""
        rhs = np.asarray(rhs, dtype=np.float64)
        xb = np.asarray(fixed_values, dtype=np.float64)
        out = np.empty_like(rhs)
        out[self.fixed] = xb
        b = np.take(rhs, self.free, axis=0)
        if len(self.fixed):
            b -= self._M_UB @ xb
        out[self.free] = self._back_substitute(b)
        return out

    def correction(self, delta_rhs) -> np.ndarray:
        """Change ``(n, k)`` of the solution when the right-hand side changes by
        ``delta_rhs`` and the fixed values do not (zero at fixed vertices)."""
        delta = np.asarray(delta_rhs, dtype=np.float64)
        out = np.zeros_like(delta)
        out[self.free] = self._back_substitute(np.take(delta, self.free, axis=0))
        return out

    def _back_substitute(self, b):
        if self._cholesky is not None:
            b = np.ascontiguousarray(b)
            x = np.empty_like(b)
            self._cholesky.solve(b, x)
            return x
        # SuperLU slows down sharply with many right-hand sides at once (7 s
        # for 477 columns, 0.15 s in Fortran-ordered blocks of 16)
        if b.ndim == 1 or b.shape[1] <= SOLVE_BLOCK:
            return self._lu.solve(np.asfortranarray(b))
        return np.column_stack([self._lu.solve(np.asfortranarray(b[:, i:i + SOLVE_BLOCK]))
                                for i in range(0, b.shape[1], SOLVE_BLOCK)])


_CACHE = LRUCache(SOLVER_CACHE_SIZE)


def cached(key: tuple, build):
    """The factorization (or bundle of operators) stored under ``key``, built
    by ``build()`` on first use; the least recently used are dropped.  Safe
    across threads (the studio's server calls the generators from several)."""
    return _CACHE.get_or_build(key, build)


def array_key(*arrays) -> str:
    """Short content hash of arrays (for cache keys)."""
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
