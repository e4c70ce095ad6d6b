"""Sela, Aflalo & Kimmel (2015), "Computational caricaturization of surfaces".

The gradient field of the surface is scaled in every triangle by a power of
its absolute Gaussian curvature, and the surface is rebuilt from the scaled
field by a Poisson solve with fixed vertices::

    s_f   = |K_f| ** gamma_f,     gamma_f = gamma + beta * log(a_f / a_f_ref)
    x     = argmin  sum_f A_f |grad_f x - s_f grad_f x0|^2,   x_B = x0_B
    i.e.  L_UU x_U = (D (s * G x0))_U - L_UB x_B

Choices made on top of the paper (DESIGN.md, "Facts measured"):

- Scale: curvature is measured on the mesh normalised to unit total area
  (``K * area``, dimensionless), which makes the method invariant to uniform
  scaling.  |K| is floored at 1 there (a sphere whose radius is the square
  root of the face's area, flatter than any facial feature), so ``log|K| >= 0``
  everywhere and ``s_f > 1`` exactly where ``gamma_f > 0``.
- Curvature: angle defect over barycentric area, averaged over a
  neighbourhood of ~5 mm (``SMOOTHING_LENGTH`` relative to sqrt(area); one
  implicit heat-diffusion step, factorized once like the Poisson system) to
  remove the spikes at lip corners and eyelid margins; boundary vertices
  (where the angle defect means nothing) are left out of the averages; face
  values are the mean of their corners, clipped at the ``CLIP_PERCENTILE``
  percentile.
- The scale field is divided by its area-weighted mean, so the surface is
  not inflated as a whole (the face "balloons" otherwise).
- Reference variant (``beta``): areas are compared after normalising both
  meshes to unit total area, ``a_f = A_f / sum A``, so only the distribution of
  area matters, not the input's size.  **Sign convention:** ``beta > 0``
  exaggerates the difference from the reference (triangles larger than in the
  reference grow, smaller ones shrink), as in the paper.  The public C++ port
  (ycjungSubhuman/computational-caricaturization) negates beta because its
  |K| values are below 1 in its units, which flips the effect of a positive
  exponent; with |K| floored at 1 the sign means the same everywhere.
  ``gamma`` and ``beta`` combine (``gamma_f = gamma + beta * log ratio``).
- Fixed vertices: the caller's (the face set's four boundary loops and the
  nostril pits); by default every boundary vertex, or vertex 0 on a closed
  mesh.  Freeing the eye loops pulls the eyes open.
- Metric: the cotangent weights, gradients and curvature smoothing can come
  from a ``metric`` geometry of the same topology rather than the input.  The
  per-face target is the same either way (triangle f scaled by s_f); only the
  weighting of the least-squares fit differs.  The registry uses the face
  set's mean face, so one factorization serves every face of that topology;
  without a metric the input's own geometry is used (the paper's form).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from caristudy_common.errors import BadInput
from generators import operators as op
from generators.params import Param

DEFAULT_GAMMA = 0.3
MAX_GAMMA = 0.5        # 0.6 folds the built-in faces (thousands of flipped triangles)
MAX_ABS_BETA = 0.5
SMOOTHING_LENGTH = 0.025  # curvature smoothing length / sqrt(total area) (~5 mm on a face)
CLIP_PERCENTILE = 95.0
CURVATURE_FLOOR = 1.0  # |K| * area below this counts as flat

PARAMS = (
    Param("gamma", DEFAULT_GAMMA, 0.0, MAX_GAMMA,
          help="exponent of |Gaussian curvature| scaling the gradients (0 = the input)"),
    Param("beta", 0.0, -MAX_ABS_BETA, MAX_ABS_BETA,
          help="reference variant: exponent += beta * log(area / mean face's area); "
               ">0 exaggerates the difference from the mean face"),
)


class SelaOperators:
    """What Sela needs from one (metric) geometry, built once: the Poisson
    solver with the fixed vertices, the factorized curvature smoother, the
    face-weighted Laplacian that assembles the right-hand side, and the
    corner bookkeeping of the curvature measures.

    The method is ``(D G) x = D (s * G x0)`` with the gradient ``G`` and
    divergence ``D`` of :mod:`generators.operators`; ``weighted.matrix(s)``
    is ``D diag(s) G`` in one sparse product, and with ``s = 1`` the
    cotangent Laplacian ``D G`` of the solver and smoother.
    """

    def __init__(self, metric, faces, fixed):
        metric = np.asarray(metric, float)
        self.faces = np.asarray(faces, np.int64)
        self.corners_t = np.ascontiguousarray(self.faces.T)          # (3, f)
        n, nf = len(metric), len(self.faces)
        self.weighted = op.WeightedLaplacian(metric, self.faces)
        laplacian = self.weighted.matrix(np.ones(nf))
        self.solver = op.ConstrainedSolver(laplacian, fixed)
        self.smoother = op.ConstrainedSolver(smoothing_matrix(metric, self.faces, laplacian), [])
        self.interior = np.ones(n, dtype=bool)
        self.interior[op.boundary_vertices(self.faces)] = False
        # the curvature measures of the interior vertices (boundary rows
        # empty): corner angles -> angle sums (n, 3f), triangle areas ->
        # barycentric vertex areas (n, f); and the face mean of vertex values (f, n)
        corner_ids = self.corners_t.ravel()
        corner_faces = np.tile(np.arange(nf), 3)
        inside = self.interior[corner_ids]
        self.angle_sum = sp.csr_matrix((np.ones(inside.sum()), (corner_ids[inside],
                                                                np.flatnonzero(inside))),
                                       shape=(n, 3 * nf))
        self.area_share = sp.csr_matrix((np.full(inside.sum(), 1.0 / 3.0),
                                         (corner_ids[inside], corner_faces[inside])), shape=(n, nf))
        self.face_mean = sp.csr_matrix((np.full(3 * nf, 1.0 / 3.0), (corner_faces, corner_ids)),
                                       shape=(nf, n))


def smoothing_matrix(vertices, faces, laplacian) -> sp.csr_matrix:
    """``M + t L``: one implicit heat-diffusion step of length
    ``sqrt(t) = SMOOTHING_LENGTH * sqrt(area)`` (M: lumped vertex areas)."""
    area = op.face_areas(vertices, faces)
    t = (SMOOTHING_LENGTH ** 2) * area.sum()
    return (sp.diags(op.vertex_areas(vertices, faces)) + t * laplacian).tocsr()


def face_curvature(angles_t, area, operators: SelaOperators) -> np.ndarray:
    """|K| per face on the unit-area mesh: smoothed angle defect, face mean of
    its corners, clipped to [CURVATURE_FLOOR, CLIP_PERCENTILE percentile].

    Smoothing diffuses the angle defect and the vertex areas (both measures)
    of the interior vertices and takes their ratio, a local area-weighted
    average of the curvature that leaves the boundary out.  ``angles_t``
    (3, f) and ``area`` (f,) are the mesh's corner angles
    (:func:`operators.corner_angles_t`) and triangle areas.
    """
    measures = np.empty((len(operators.interior), 2))
    np.subtract(2.0 * np.pi * operators.interior, operators.angle_sum @ angles_t.ravel(),
                out=measures[:, 0])                                   # angle defect
    measures[:, 1] = operators.area_share @ area                     # vertex area
    total_defect, total_area = operators.smoother.solve(measures, np.zeros((0, 2))).T
    # where hardly any interior area diffused to (tiny meshes), count as flat
    k_vertex = np.divide(total_defect, total_area, out=np.zeros(len(total_area)),
                         where=total_area > 1e-12 * np.abs(total_area).max())
    k_face = np.abs(operators.face_mean @ k_vertex) * area.sum()
    high = max(np.percentile(k_face, CLIP_PERCENTILE), CURVATURE_FLOOR)
    return np.clip(k_face, CURVATURE_FLOOR, high)


def scale_field(vertices, faces, operators, gamma, beta=0.0, reference=None) -> np.ndarray:
    """Per-face gradient scale s (f,), area-weighted mean 1."""
    angles_t, double_area = op.corner_angles_t(vertices, operators.corners_t)
    area = 0.5 * double_area
    k = face_curvature(angles_t, area, operators)
    exponent = float(gamma)
    if beta:
        if reference is None:
            raise BadInput("sela: beta needs a reference mesh (the population mean)")
        ref_area = op.face_areas(reference, faces)
        exponent = gamma + beta * np.log((area / area.sum()) / (ref_area / ref_area.sum()))
    s = k ** exponent
    return s / (np.dot(area, s) / area.sum())


def sela(vertices, faces, *, gamma: float = DEFAULT_GAMMA, beta: float = 0.0, fixed=None,
         reference=None, operators: SelaOperators | None = None) -> np.ndarray:
    """Sela et al.'s caricature of one mesh.

    Parameters
    ----------
    vertices : (n, 3) input surface; faces : (f, 3) its triangles
    gamma, beta : exponents (see the module docstring for conventions)
    fixed : vertex ids kept in place (default: the boundary, or vertex 0)
    reference : (n, 3) reference shape for ``beta`` (same topology)
    operators : precomputed :class:`SelaOperators` of a metric geometry of
        this topology (default: built from the input itself)

    Returns
    -------
    (n, 3) float64, a new array.
    """
    x0 = np.asarray(vertices, float)
    faces = np.asarray(faces, np.int64)
    if gamma == 0 and beta == 0:
        return x0.copy()
    if operators is None:
        if fixed is None:
            fixed = op.boundary_vertices(faces)
            if fixed.size == 0:
                fixed = np.array([0])
        operators = SelaOperators(x0, faces, fixed)
    s = scale_field(x0, faces, operators, gamma, beta, reference)
    # D (s * G x0): the divergence of the scaled gradient field
    rhs = operators.weighted.matrix(s) @ x0
    solver = operators.solver
    return solver.solve(rhs, x0[solver.fixed])
