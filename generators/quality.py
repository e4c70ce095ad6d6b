"""Quality flags of a generated mesh (DESIGN.md, "Quality flags").

``quality_flags(original, result)`` returns a JSON-serialisable dict:

- ``flipped_triangles``: triangles whose normal turned by more than 90 degrees
  (``n' . n < 0``), and ``flipped_area_fraction``, their share of the input's area;
- ``self_intersections``: pairs of triangles that share no vertex and cross
  (exact segment-triangle tests on the pairs whose bounding boxes overlap),
  in the result; ``self_intersections_original`` in the input;
- ``fixed_vertex_movement``: largest displacement of a fixed vertex (metres);
- ``scale_drift``: bounding-box diagonal of the result / of the input - 1;
- ``log_area_ratio_spread``: area-weighted standard deviation over triangles
  of ``log(area' / area)``;
- ``distinctiveness_before`` / ``_after``: ``distance_from_mean`` (RMS vertex
  distance to the population mean after rigid alignment, metres) and
  ``mahalanobis`` (norm of the PCA scores in units of their standard
  deviations); None for a mesh outside the face set's topology;
- ``tripped``: the names of the checks below that failed (empty when ``ok``);
- ``ok``: at most ``MAX_FLIPPED_AREA_FRACTION`` of the area flipped, at most
  ``MAX_NEW_SELF_INTERSECTIONS`` new crossing pairs per triangle,
  ``|scale_drift| <= MAX_SCALE_DRIFT``, spread ``<= MAX_LOG_AREA_SPREAD``, and
  (when the method promises it, ``expect_fixed=True``) fixed vertices within
  ``FIXED_TOLERANCE``.
"""
from __future__ import annotations

import numpy as np

from caristudy_common.threads import one_blas_thread
from generators import operators as op
from generators.alignment import fit_rigid

# Thresholds of "ok", set from the study faces: the closed lips, eyelids and
# nostril pits are made of small triangles that any exaggeration folds or
# pushes into each other a little (regularised Sela at gamma 0.3: <= 0.1 % of the area
# flipped, 100-400 new crossing pairs at the lips), while visible folds start
# near 1 % of the area (Sela at gamma 0.6: thousands of flipped triangles).
MAX_FLIPPED_AREA_FRACTION = 0.01     # of the surface, in flipped triangles
MAX_NEW_SELF_INTERSECTIONS = 0.03    # new crossing pairs per triangle of the mesh
MAX_SCALE_DRIFT = 0.25        # bounding-box diagonal may change by a quarter
MAX_LOG_AREA_SPREAD = 1.0     # std of log area ratios (e: a triangle grows 2.7x)
FIXED_TOLERANCE = 1e-9        # metres
INTERSECTION_EPS = 1e-9       # relative tolerance of the segment-triangle test


@one_blas_thread()  # figures stored in the manifest: the same bits on every machine
def quality_flags(original, result, face_set=None, *, faces=None, expect_fixed: bool = False) -> dict:
    """Quality flags of ``result`` (n, 3) generated from ``original`` (n, 3).

    ``face_set`` (default: the built-in one) gives the triangles, fixed
    vertices and population statistics; ``faces`` overrides its triangles for
    a mesh of another topology (then the fixed vertices are the boundary and
    distinctiveness is None).
    """
    if face_set is None:
        from generators.faces import default_face_set
        face_set = default_face_set()
    x0 = np.asarray(original, dtype=np.float64)
    x1 = np.asarray(result, dtype=np.float64)
    own = faces is None or (len(x0) == face_set.n_vertices
                            and np.array_equal(np.asarray(faces), face_set.faces))
    f = face_set.faces if own else np.asarray(faces, np.int64)
    fixed = np.asarray(face_set.border, np.int64) if own else op.boundary_vertices(f)

    _, a0 = op.face_normals_areas(x0, f)
    _, a1 = op.face_normals_areas(x1, f)
    turned = op.turned_over(x0, x1, f)
    flipped = int(np.count_nonzero(turned))
    flipped_area = float(a0[turned].sum() / a0.sum())
    ratio = np.log(np.maximum(a1, 1e-300) / np.maximum(a0, 1e-300))
    mean_ratio = np.average(ratio, weights=a0)
    spread = float(np.sqrt(np.average((ratio - mean_ratio) ** 2, weights=a0)))
    diag0 = np.linalg.norm(x0.max(axis=0) - x0.min(axis=0))
    diag1 = np.linalg.norm(x1.max(axis=0) - x1.min(axis=0))
    fixed_move = float(np.linalg.norm(x1[fixed] - x0[fixed], axis=1).max()) if fixed.size else 0.0
    crossings = count_self_intersections(x1, f)
    crossings0 = count_self_intersections(x0, f)
    flags = {
        "flipped_triangles": flipped,
        "flipped_area_fraction": flipped_area,
        "n_triangles": int(len(f)),
        "self_intersections": crossings,
        "self_intersections_original": crossings0,
        "fixed_vertex_movement": fixed_move,
        "scale_drift": float(diag1 / diag0 - 1.0),
        "log_area_ratio_spread": spread,
        "max_displacement": float(np.linalg.norm(x1 - x0, axis=1).max()),
        "distinctiveness_before": distinctiveness(x0, face_set) if own else None,
        "distinctiveness_after": distinctiveness(x1, face_set) if own else None,
    }
    # which thresholds of "ok" the result trips, named by the flag they read
    checks = {"flipped_area_fraction": flipped_area > MAX_FLIPPED_AREA_FRACTION,
              "self_intersections": crossings > crossings0 + MAX_NEW_SELF_INTERSECTIONS * len(f),
              "scale_drift": abs(flags["scale_drift"]) > MAX_SCALE_DRIFT,
              "log_area_ratio_spread": spread > MAX_LOG_AREA_SPREAD,
              "fixed_vertex_movement": expect_fixed and fixed_move > FIXED_TOLERANCE,
              "finite": not np.isfinite(x1).all()}
    flags["tripped"] = [name for name, bad in checks.items() if bad]
    flags["ok"] = not flags["tripped"]
    return flags


def distinctiveness(vertices, face_set) -> dict:
    """Distance from the population mean (RMS, metres) and Mahalanobis norm,
    after rigidly aligning ``vertices`` onto the mean."""
    stats = face_set.stats
    aligned = fit_rigid(vertices, stats.mean).apply(vertices)
    rms = np.sqrt(np.mean(np.sum((aligned - stats.mean) ** 2, axis=1)))
    return {"distance_from_mean": float(rms), "mahalanobis": float(stats.mahalanobis(aligned))}


def count_self_intersections(vertices, faces) -> int:
    """Number of pairs of triangles without a shared vertex that intersect."""
    return int(len(self_intersecting_pairs(vertices, faces)))


def self_intersecting_pairs(vertices, faces) -> np.ndarray:
    """(p, 2) triangle index pairs (i < j) that share no vertex and intersect.

    Candidates are pairs whose bounding boxes overlap (found through a uniform
    grid); a pair intersects when an edge of one triangle crosses the other
    (exact for non-coplanar triangles; coplanar overlaps are not counted).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]                                        # (t, 3, 3)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    pairs = _overlapping_boxes(lo, hi)
    if len(pairs) == 0:
        return pairs
    shared = (f[pairs[:, 0]][:, :, None] == f[pairs[:, 1]][:, None, :]).any(axis=(1, 2))
    pairs = pairs[~shared]
    if len(pairs) == 0:
        return pairs
    scale = float(np.median(np.linalg.norm(hi - lo, axis=1)))
    hit = _edges_cross(tri[pairs[:, 0]], tri[pairs[:, 1]], scale) | \
        _edges_cross(tri[pairs[:, 1]], tri[pairs[:, 0]], scale)
    return pairs[hit]


def _overlapping_boxes(lo, hi) -> np.ndarray:
    """(p, 2) pairs i < j of axis-aligned boxes that overlap.

    Every box is entered in the cells of a uniform grid (cell = the median box
    size) that it touches; boxes sharing a cell are candidates.
    """
    n = len(lo)
    cell = max(float(np.median(np.max(hi - lo, axis=1))), 1e-300)
    origin = lo.min(axis=0)
    first = np.floor((lo - origin) / cell).astype(np.int64)
    last = np.floor((hi - origin) / cell).astype(np.int64)
    span = last - first + 1                           # cells per axis, (n, 3)
    count = span.prod(axis=1)
    box = np.repeat(np.arange(n), count)
    # the k-th cell of a box, k = a + span_x * (b + span_y * c)
    k = np.arange(len(box)) - np.repeat(np.cumsum(count) - count, count)
    sx, sy = span[box, 0], span[box, 1]
    cx = first[box, 0] + k % sx
    cy = first[box, 1] + (k // sx) % sy
    cz = first[box, 2] + k // (sx * sy)
    dims = last.max(axis=0) + 1
    key = (cz * dims[1] + cy) * dims[0] + cx
    order = np.argsort(key, kind="stable")
    key, box = key[order], box[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    size = np.diff(np.r_[starts, len(key)])
    # every ordered pair (a, b) within a cell: entry e pairs with the entries of its cell
    reps = np.repeat(size, size)
    group_start = np.repeat(starts, size)
    left = np.repeat(np.arange(len(key)), reps)
    right = np.repeat(group_start, reps) + (np.arange(len(left)) - np.repeat(np.cumsum(reps) - reps, reps))
    a, b = box[left], box[right]
    keep = a < b
    a, b = a[keep], b[keep]
    overlap = np.all((lo[a] <= hi[b]) & (lo[b] <= hi[a]), axis=1)
    code = np.sort(a[overlap] * n + b[overlap])       # a pair sharing several cells repeats
    code = code[np.r_[True, code[1:] != code[:-1]]] if len(code) else code
    return np.column_stack([code // n, code % n])


def _edges_cross(a, b, scale) -> np.ndarray:
    """(p,) whether some edge of triangles ``a`` (p, 3, 3) crosses triangles ``b``."""
    p0, e1, e2 = b[:, 0], b[:, 1] - b[:, 0], b[:, 2] - b[:, 0]
    eps = INTERSECTION_EPS
    hit = np.zeros(len(a), dtype=bool)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        origin = a[:, i]
        direction = a[:, j] - a[:, i]
        # Moller-Trumbore, with the segment parameter t in (0, 1)
        pvec = np.cross(direction, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        ok = np.abs(det) > eps * scale ** 3
        inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
        tvec = origin - p0
        u = np.einsum("ij,ij->i", tvec, pvec) * inv
        qvec = np.cross(tvec, e1)
        w = np.einsum("ij,ij->i", direction, qvec) * inv
        t = np.einsum("ij,ij->i", e2, qvec) * inv
        hit |= ok & (u > -eps) & (w > -eps) & (u + w < 1 + eps) & (t > eps) & (t < 1 - eps)
    return hit
