"""Sela, Aflalo & Kimmel (2015), "Computational caricaturization of surfaces".

The gradient field of the surface is scaled in every triangle by a power of
its absolute Gaussian curvature, and the surface is rebuilt from the scaled
field by a Poisson solve with fixed vertices::

    s_f   = |K_f| ** gamma_f,     gamma_f = gamma + beta * log(a_f / a_f_ref)
    x     = argmin  sum_f A_f |grad_f x - s_f grad_f x0|^2,   x_B = x0_B
    i.e.  L_UU x_U = (D (s * G x0))_U - L_UB x_B

The paper gives no parameters.  The default is the **unit-free reading** of
Sela et al.'s formula: ``normalize = true`` (``s`` divided by its
area-weighted mean, so the unit of ``|K|`` cancels and the surface is not
inflated as a whole) and ``metric = "input"`` (the least-squares weights,
``L``, ``G`` and ``D``, are the input's own, the paper's form; a rigid motion
of the input moves the output rigidly), ``gamma`` 0.3.  The public C++ port
(ycjungSubhuman/computational-caricaturization) rescales the right-hand side
instead, its counterpart.  ``normalize = false`` is the **unit-area reading**
(``|K|`` measured on the mesh scaled to unit total area, no rescaling: the
previous default, :data:`UNIT_AREA`), which inflates and folds the built-in
faces.  The choices where the paper leaves something open
(docs/generators.md, "Fidelity", lists each):

- Gaussian curvature: the angle defect of each interior vertex over its
  barycentric area, averaged onto the faces (mean of a face's interior
  corners).  The angle defect means nothing at a boundary vertex, so boundary
  corners are left out; a face with no interior corner keeps its gradient
  (``s_f = 1``; with ``smoothing`` every face has a value): all its vertices are then fixed, so it only matters on a mesh
  whose fixed set is not its boundary.
- Units: curvature is measured on the mesh scaled to unit total area
  (``K * area``, dimensionless), so the result does not depend on the input's
  units (a mesh in millimetres and in metres get the same caricature); with
  ``normalize`` (the default) the unit cancels anyway.
- ``|K|`` is clamped at ``TINY_CURVATURE`` only to keep ``0 ** negative``
  finite when ``beta`` makes an exponent negative.
- Reference variant (``beta``): areas are compared after normalising both
  meshes to unit total area, ``a_f = A_f / sum A``.  **Sign convention:**
  ``beta > 0`` exaggerates the difference from the reference where
  ``|K| > 1``; the public C++ port negates beta.  ``gamma`` and ``beta``
  combine (``gamma_f = gamma + beta * log ratio``).
- Fixed vertices: the caller's (the face set's four boundary loops and the
  nostril pits, as the paper's Sela keeps "the eyes, the nostrils, the inner
  lips and the contour"); by default every boundary vertex, or vertex 0 on a
  closed mesh.
- Metric: ``metric="input"`` (the default, the paper's form) builds the
  operators and the factorization from the input; :func:`input_operators`
  keeps the last ``INPUT_CACHE_SIZE`` inputs' operators, so that a face seen
  again (the studio's sliders, the benchmark's rounds) costs a right-hand
  side and a solve.  ``metric="mean"`` takes the cotangent weights from the
  face set's mean face (one factorization per topology; an approximation:
  the per-face target and the curvature are still the input's).

Three regularisations, each off by default (they were on in earlier versions):

- ``smoothing`` (length / sqrt(area), e.g. 0.025 ~ 5 mm): the curvature is
  averaged over a neighbourhood by one implicit heat-diffusion step of both
  measures (angle defect and area), which removes the spikes at lip corners
  and eyelid margins;
- ``clip_percentile`` (< 100): ``|K|`` clipped at that percentile of the faces;
- ``curvature_floor`` (> 0): ``|K| * area`` floored there (1: a sphere whose
  radius is sqrt(area), flatter than any facial feature), so ``s_f >= 1``.
"""
from __future__ import annotations

import weakref

import numpy as np
import scipy.sparse as sp

from caristudy_common.cache import LRUCache
from caristudy_common.errors import BadInput
from generators import operators as op
from caristudy_common.params import Param
from caristudy_common.threads import one_blas_thread

SUMMARY = "gradients scaled by |Gaussian curvature|^gamma, Poisson rebuild (Sela et al. 2015)"
DEFAULT_GAMMA = 0.3
MAX_GAMMA = 0.5        # 0.6 folds the built-in faces (thousands of flipped triangles)
MAX_ABS_BETA = 0.5
MAX_SMOOTHING = 0.2    # smoothing length / sqrt(area)
TINY_CURVATURE = 1e-12  # |K| * area clamp: keeps 0 ** (negative exponent) finite
# the values the regularisations had when they were on by default
SUGGESTED = {"smoothing": 0.025, "clip_percentile": 95.0, "curvature_floor": 1.0, "normalize": True}
METRICS = ("input", "mean")
INPUT_CACHE_SIZE = 16  # inputs whose operators (and factorization) are kept: ~8 MB each (measured)
# the named option of the previous default: Sela's formula on the unit-area mesh, unnormalised
UNIT_AREA = {"normalize": False}

PARAMS = (
    Param("gamma", DEFAULT_GAMMA, 0.0, MAX_GAMMA,
          help="exponent of |Gaussian curvature| scaling the gradients (0 = the input)"),
    Param("beta", 0.0, -MAX_ABS_BETA, MAX_ABS_BETA,
          help="reference variant: exponent += beta * log(area / mean face's area); "
               ">0 exaggerates the difference from the mean face where |K| * area > 1"),
    Param("smoothing", 0.0, 0.0, MAX_SMOOTHING,
          help="regularisation, off at 0: average the curvature over this length / sqrt(area) "
               "(0.025 ~ 5 mm on a face)"),
    Param("clip_percentile", 100.0, 50.0, 100.0,
          help="regularisation, off at 100: clip |K| at this percentile of the faces"),
    Param("curvature_floor", 0.0, 0.0, 100.0,
          help="regularisation, off at 0: floor of |K| * area (1 makes every scale >= 1)"),
    Param("normalize", True, kind=bool,
          help="divide the scale field by its area-weighted mean (the unit-free reading, default); "
               "false: the unit-area reading, unnormalised"),
    Param("metric", "input", kind=str, choices=METRICS,
          help="geometry of the least-squares weights: the input itself (the paper's form, "
               "default) or the face set's mean face (one factorization per topology)"),
)


class SelaOperators:
    """What Sela needs from one (metric) geometry, built once: the Poisson
    solver with the fixed vertices, the face-weighted Laplacian that assembles
    the right-hand side, the corner bookkeeping of the curvature measures, and
    (on first use, per length) the factorized curvature smoother.

    The method is ``(D G) x = D (s * G x0)`` with the gradient ``G`` and
    divergence ``D`` of :mod:`generators.operators`; ``weighted.matrix(s)``
    is ``D diag(s) G`` in one sparse product, and with ``s = 1`` the
    cotangent Laplacian ``D G`` of the solver and smoother.
    """

    def __init__(self, metric, faces, fixed):
        metric = np.asarray(metric, float)
        self.metric = metric
        self.faces = np.asarray(faces, np.int64)
        self.corners_t = np.ascontiguousarray(self.faces.T)          # (3, f)
        self.weighted = op.WeightedLaplacian(metric, self.faces)
        self.laplacian = self.weighted.matrix(np.ones(len(self.faces)))
        self.solver = op.ConstrainedSolver(self.laplacian, fixed)
        self._smoothers = {}
        # the curvature bookkeeping depends on the triangles only: shared by
        # every geometry of the topology (the input metric builds one per face)
        measures = _TOPOLOGY.get_or_build((op.array_key(self.faces), len(metric)),
                                          lambda: CurvatureMeasures(self.faces, len(metric)))
        self.interior = measures.interior
        self.angle_sum, self.area_share = measures.angle_sum, measures.area_share
        self.no_interior = measures.no_interior
        self.face_mean_interior = measures.face_mean_interior
        self.face_mean_all = measures.face_mean_all

    def smoother(self, length: float) -> op.ConstrainedSolver:
        """The factorized diffusion step of ``length`` (relative to sqrt(area))."""
        solver = self._smoothers.get(length)
        if solver is None:
            solver = self._smoothers[length] = op.ConstrainedSolver(
                smoothing_matrix(self.metric, self.faces, self.laplacian, length), [])
        return solver


class CurvatureMeasures:
    """The corner bookkeeping of the curvature measures of one topology:
    corner angles -> angle sums of the interior vertices (n, 3f), triangle
    areas -> their barycentric areas (n, f) (boundary rows empty), and the
    face mean of the interior corners' values (f, n) or, after smoothing, of
    all three corners."""

    def __init__(self, faces, n_vertices: int):
        faces = np.asarray(faces, np.int64)
        n, nf = int(n_vertices), len(faces)
        self.interior = np.ones(n, dtype=bool)
        self.interior[op.boundary_vertices(faces)] = False
        corner_ids = np.ascontiguousarray(faces.T).ravel()
        corner_faces = np.tile(np.arange(nf), 3)
        inside = self.interior[corner_ids]
        self.angle_sum = sp.csr_matrix((np.ones(inside.sum()), (corner_ids[inside],
                                                                np.flatnonzero(inside))),
                                       shape=(n, 3 * nf))
        self.area_share = sp.csr_matrix((np.full(inside.sum(), 1.0 / 3.0),
                                         (corner_ids[inside], corner_faces[inside])), shape=(n, nf))
        count = np.bincount(corner_faces[inside], minlength=nf)
        self.no_interior = count == 0
        self.face_mean_interior = sp.csr_matrix(((1.0 / np.maximum(count, 1))[corner_faces[inside]],
                                                 (corner_faces[inside], corner_ids[inside])),
                                                shape=(nf, n))
        self.face_mean_all = sp.csr_matrix((np.full(3 * nf, 1.0 / 3.0), (corner_faces, corner_ids)),
                                           shape=(nf, n))


_TOPOLOGY = LRUCache(4)   # CurvatureMeasures by topology (a few MB each)


def smoothing_matrix(vertices, faces, laplacian, length) -> sp.csr_matrix:
    """``M + t L``: one implicit heat-diffusion step of length
    ``sqrt(t) = length * sqrt(area)`` (M: lumped vertex areas)."""
    area = op.face_areas(vertices, faces)
    t = (length ** 2) * area.sum()
    return (sp.diags(op.vertex_areas(vertices, faces)) + t * laplacian).tocsr()


def face_curvature(angles_t, area, operators: SelaOperators, *, smoothing: float = 0.0,
                   clip_percentile: float = 100.0, curvature_floor: float = 0.0) -> np.ndarray:
    """|K| per face (f,) on the unit-area mesh.

    Vertex curvature is the angle defect over the barycentric area of the
    interior vertices; with ``smoothing > 0`` both measures are diffused
    first (a local area-weighted average that leaves the boundary out).
    Face values are the mean of their interior corners (0 where there is
    none; after smoothing, of all three corners, the boundary ones holding
    diffused interior values), then clipped to ``[max(curvature_floor, TINY_CURVATURE),
    percentile]``.  ``angles_t`` (3, f) and ``area`` (f,) are the mesh's
    corner angles (:func:`operators.corner_angles_t`) and triangle areas.
    """
    measures = np.empty((len(operators.interior), 2))
    np.subtract(2.0 * np.pi * operators.interior, operators.angle_sum @ angles_t.ravel(),
                out=measures[:, 0])                                   # angle defect
    measures[:, 1] = operators.area_share @ area                     # vertex area
    if smoothing > 0:
        measures = operators.smoother(float(smoothing)).solve(measures, np.zeros((0, 2)))
    defect, vertex_area = measures.T
    # boundary vertices (no area of their own, nothing diffused to them) count as flat
    k_vertex = np.divide(defect, vertex_area, out=np.zeros(len(vertex_area)),
                         where=vertex_area > 1e-12 * np.abs(vertex_area).max())
    face_mean = operators.face_mean_all if smoothing > 0 else operators.face_mean_interior
    k_face = np.abs(face_mean @ k_vertex) * area.sum()
    high = np.percentile(k_face, clip_percentile) if clip_percentile < 100 else np.inf
    low = max(float(curvature_floor), TINY_CURVATURE)
    return np.clip(k_face, low, max(high, low))


def scale_field(vertices, faces, operators, gamma, beta=0.0, reference=None, *,
                smoothing=0.0, clip_percentile=100.0, curvature_floor=0.0,
                normalize=False) -> np.ndarray:
    """Per-face gradient scale s (f,) (area-weighted mean 1 when ``normalize``;
    the function's own default is the unnormalised field)."""
    angles_t, double_area = op.corner_angles_t(vertices, operators.corners_t)
    area = 0.5 * double_area
    k = face_curvature(angles_t, area, operators, smoothing=smoothing,
                       clip_percentile=clip_percentile, curvature_floor=curvature_floor)
    exponent = float(gamma)
    if beta:
        if reference is None:
            raise BadInput("sela: beta needs a reference mesh (the population mean)")
        ref_area = op.face_areas(reference, faces)
        exponent = gamma + beta * np.log((area / area.sum()) / (ref_area / ref_area.sum()))
    s = k ** exponent
    if not smoothing:
        s[operators.no_interior] = 1.0      # no curvature known there: keep the gradient
    if normalize:
        s /= np.dot(area, s) / area.sum()
    return s


def sela(vertices, faces, *, gamma: float = DEFAULT_GAMMA, beta: float = 0.0, fixed=None,
         reference=None, operators: SelaOperators | None = None, smoothing: float = 0.0,
         clip_percentile: float = 100.0, curvature_floor: float = 0.0,
         normalize: bool = True) -> np.ndarray:
    """Sela et al.'s caricature of one mesh.

    Parameters
    ----------
    vertices : (n, 3) input surface; faces : (f, 3) its triangles
    gamma, beta : exponents (see the module docstring for conventions)
    fixed : vertex ids kept in place (default: the boundary, or vertex 0);
        ignored when ``operators`` is given (they hold the fixed set)
    reference : (n, 3) reference shape for ``beta`` (same topology)
    operators : precomputed :class:`SelaOperators` of a metric geometry of
        this topology (default: built from the input itself, the paper's form)
    smoothing, clip_percentile, curvature_floor : the optional
        regularisations of the module docstring (all off by default)
    normalize : the unit-free reading (default); ``False``: the unit-area one

    Returns
    -------
    (n, 3) float64, a new array.
    """
    x0 = np.asarray(vertices, float)
    faces = np.asarray(faces, np.int64)
    if gamma == 0 and beta == 0:
        return x0.copy()
    if operators is None:
        operators = SelaOperators(x0, faces, default_fixed(faces) if fixed is None else fixed)
    s = scale_field(x0, faces, operators, gamma, beta, reference, smoothing=smoothing,
                    clip_percentile=clip_percentile, curvature_floor=curvature_floor,
                    normalize=normalize)
    # D (s * G x0): the divergence of the scaled gradient field
    rhs = operators.weighted.matrix(s) @ x0
    solver = operators.solver
    return solver.solve(rhs, x0[solver.fixed])


_INPUT_OPERATORS = LRUCache(INPUT_CACHE_SIZE)


def input_operators(vertices, faces, fixed) -> SelaOperators:
    """The :class:`SelaOperators` of the input itself (``metric="input"``),
    kept for the last ``INPUT_CACHE_SIZE`` inputs (keyed by the content of
    the vertices, triangles and fixed vertices; safe across threads)."""
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    fixed = np.asarray(fixed, np.int64)
    return _INPUT_OPERATORS.get_or_build((op.array_key(v), op.array_key(f), op.array_key(fixed)),
                                         lambda: SelaOperators(v, f, fixed))


def default_fixed(faces) -> np.ndarray:
    """The boundary vertices of ``faces``, or vertex 0 on a closed mesh."""
    fixed = op.boundary_vertices(faces)
    return fixed if fixed.size else np.array([0])


def options(values: dict) -> dict:
    """The keyword arguments of :func:`sela` for resolved parameter values."""
    return {k: values[k] for k in ("gamma", "beta", "smoothing", "clip_percentile",
                                   "curvature_floor", "normalize")}


_OPERATORS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def mean_face_operators(face_set) -> SelaOperators:
    """Operators on the face set's mean face, shared by every face of its
    topology (keyed by topology, mean face and fixed vertices, not identity)."""
    ops = _OPERATORS.get(face_set)
    if ops is None:
        mean = face_set.stats.mean
        border = np.asarray(face_set.border, np.int64)
        key = ("sela", face_set.topology_key, op.array_key(mean), op.array_key(border))
        ops = _OPERATORS[face_set] = op.cached(
            key, lambda: SelaOperators(mean, face_set.faces, border))
    return ops


@one_blas_thread()  # the same bits on every machine (caristudy_common.threads)
def caricaturize(vertices, *, face_set, **params) -> np.ndarray:
    """The registry's entry point: Sela's caricature of ``vertices`` (n, 3, the
    face set's topology), the face set's mean face as the reference; ``params``
    see :data:`PARAMS`."""
    from caristudy_common.params import resolve

    values = resolve("sela", PARAMS, params)
    v = np.asarray(vertices, float)
    if values["metric"] == "input":     # the paper's form: the input's own operators
        operators = input_operators(v, face_set.faces, face_set.border)
    else:
        operators = mean_face_operators(face_set)
    return sela(v, face_set.faces, reference=face_set.stats.mean, operators=operators, **options(values))
