"""The 3D feature lines of a facial mask, and sketches of meshes drawn from them.

:func:`mesh_feature_lines` draws a mesh's rendering path (see
:mod:`stimuli.strokes`) as the study camera sees it
(:func:`stimuli.render.render_camera`, the pinhole of
:class:`stimuli.render.Renderer`): the mask's boundary loops (outer contour,
eye openings, mouth slit), occluding contours (zero crossings of n . v inside
the triangles), crease edges, and the eyebrows as a feature curve fixed on the
topology (the mask has no brow geometry, and the paper's AAM path has brows);
hidden parts are removed with a z-buffer of its own.  :func:`sketch_mesh` and
:func:`render_sketch` (the stimulus build's ``sketch`` style) paint strokes
along those lines.

Coordinates: "view space" is the camera's frame before its translation
(origin at the framing's centre, the eye at ``(0, 0, distance)``); pixels are
``generators.camera.CENTRED`` (pixel centres at integers, z-buffer indices).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import ndimage

from caristudy_common.errors import BadInput
from generators.camera import CENTRED, Camera
from generators.operators import vertex_normals
from stimuli.render import STUDY_YAW_DEG, Framing, render_camera
from stimuli.strokes import (PATH_THRESHOLD, REFERENCE_SIZE, SketchStyle, check_rgb, fill_from_openings,
                             image_feature_lines, opening_masks, resize_square, sketch_from_paths)

# Brow feature curve (left brow; the right one mirrors it), in face-frame
# units (see generators.expressions.frame), measured where anny's brow
# targets move the skin the most.
BROW_CURVE_LEFT = ((0.22, 0.92), (0.42, 0.98), (0.62, 1.01), (0.84, 1.03), (1.04, 1.01),
                   (1.24, 0.96), (1.40, 0.88))
BROW_THICKNESS = 0.07          # brow height at its head (frame units, ~3 mm)
BROW_CURVES = 5                # parallel curves that fill a brow
DEPTH_TOLERANCE = 0.01         # visibility slack, fraction of the camera distance



def view_space(camera: Camera, vertices) -> np.ndarray:
    """(n, 3) points in view space: the camera's rotation about the framing's centre, no translation."""
    return (np.asarray(vertices, float) - camera.centre) @ camera.rotation.T


def view_distance(camera: Camera) -> float:
    """Distance of the eye from the view space's origin (the framing's centre)."""
    return float(-camera.translation[2])


def project_view(camera: Camera, points) -> tuple:
    """``CENTRED`` pixel x (column), y (row) and depth along the view of view-space points."""
    return camera.project_camera_space(np.asarray(points, float) + camera.translation, CENTRED)


def zbuffer(x: np.ndarray, y: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: int,
            chunk: int = 400_000) -> np.ndarray:
    """(size, size) nearest depth at each pixel centre (inf where no triangle covers it)."""
    faces = np.asarray(faces)
    zb = np.full(size * size, np.inf)
    tx, ty, tz = x[faces], y[faces], depth[faces]
    x0 = np.clip(np.ceil(tx.min(axis=1)), 0, size).astype(int)
    x1 = np.clip(np.floor(tx.max(axis=1)), -1, size - 1).astype(int)
    y0 = np.clip(np.ceil(ty.min(axis=1)), 0, size).astype(int)
    y1 = np.clip(np.floor(ty.max(axis=1)), -1, size - 1).astype(int)
    nx, ny = np.maximum(x1 - x0 + 1, 0), np.maximum(y1 - y0 + 1, 0)
    count = nx * ny
    order = np.flatnonzero(count)
    start = 0
    while start < len(order):
        # a chunk of triangles whose bounding boxes hold at most ``chunk`` pixels
        cum = np.cumsum(count[order[start:]])
        stop = start + max(int(np.searchsorted(cum, chunk)), 1)
        tri = order[start:stop]
        start = stop
        reps = count[tri]
        t = np.repeat(tri, reps)
        local = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
        px = x0[t] + local % nx[t]
        py = y0[t] + local // nx[t]
        ax, ay = tx[t, 0], ty[t, 0]
        bx, by = tx[t, 1] - ax, ty[t, 1] - ay
        cx, cy = tx[t, 2] - ax, ty[t, 2] - ay
        den = bx * cy - by * cx
        ok = np.abs(den) > 1e-12
        qx, qy = px - ax, py - ay
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (qx * cy - qy * cx) / den
            l2 = (bx * qy - by * qx) / den
        l0 = 1.0 - l1 - l2
        inside = ok & (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
        z = l0 * tz[t, 0] + l1 * tz[t, 1] + l2 * tz[t, 2]
        np.minimum.at(zb, (py * size + px)[inside], z[inside])
    return zb.reshape(size, size)


def _edges(faces: np.ndarray):
    """Unique edges, how many faces each has, and the two faces of interior edges."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    face_of = np.tile(np.arange(len(faces)), 3)
    uniq, inverse, counts = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    first = np.full(len(uniq), -1)
    second = np.full(len(uniq), -1)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    first[:] = face_of[order[starts]]
    has2 = counts >= 2
    second[has2] = face_of[order[starts[has2] + 1]]
    return uniq, counts, first, second


def contour_segments(cam_vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                     camera_distance: float) -> np.ndarray:
    """Occluding-contour segments (s, 2, 3): zero crossings of n . (eye - p) inside triangles."""
    eye = np.array([0.0, 0.0, camera_distance])
    view = eye - cam_vertices
    g = np.einsum("ij,ij->i", normals, view / np.linalg.norm(view, axis=1, keepdims=True))
    gf = g[faces]
    pos = gf > 0
    mixed = pos.any(axis=1) & ~pos.all(axis=1)
    segs = []
    for f, gv in zip(faces[mixed], gf[mixed]):
        pts = []
        for i, j in ((0, 1), (1, 2), (2, 0)):
            if (gv[i] > 0) != (gv[j] > 0):
                s = gv[i] / (gv[i] - gv[j])
                pts.append(cam_vertices[f[i]] + s * (cam_vertices[f[j]] - cam_vertices[f[i]]))
        if len(pts) == 2:
            segs.append(pts)
    return np.asarray(segs, dtype=float).reshape(-1, 2, 3)


def brow_curves(reference: np.ndarray, faces: np.ndarray, samples: int = 40) -> list:
    reference = np.ascontiguousarray(reference, dtype=np.float64)
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    return _brow_curves_cached(reference.tobytes(), faces.tobytes(), len(faces), samples)


@lru_cache(maxsize=8)
def _brow_curves_cached(reference_bytes: bytes, faces_bytes: bytes, n_faces: int, samples: int) -> list:
    """The two eyebrows as bands of surface curves on a mask topology.

    Each brow is a few parallel curves between its upper edge and its lower
    edge (thickest at the head, tapering to the tail), sampled densely and
    stored as (triangle, barycentric weights) found once on a reference shape,
    so the brows ride on any identity and follow an expression's brow motion.

    Returns
    -------
    list of (faces_idx (m,), bary (m, 3)) pairs, one per curve
    """
    from generators.expressions.frame import face_frame, find_openings

    reference = np.frombuffer(reference_bytes, dtype=np.float64).reshape(-1, 3)
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(n_faces, 3)
    openings = find_openings(reference, faces)
    u = face_frame(reference, openings).to_frame(reference)
    tri = u[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = np.flatnonzero(fn[:, 2] > 0.3 * np.linalg.norm(fn, axis=1))
    a, b, c = tri[front, 0, :2], tri[front, 1, :2], tri[front, 2, :2]
    curve = np.array(BROW_CURVE_LEFT)
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))]
    s = np.linspace(0.0, arc[-1], samples)
    upper = np.column_stack([np.interp(s, arc, curve[:, 0]), np.interp(s, arc, curve[:, 1])])
    taper = 1.0 - 0.6 * (s / arc[-1]) ** 1.5          # head of the brow thickest
    out = []
    for side in (1.0, -1.0):
        for level in np.linspace(0.0, 1.0, BROW_CURVES):
            pts = (upper - np.column_stack([np.zeros_like(s), level * BROW_THICKNESS * taper])) * [side, 1.0]
            f_idx, bary = [], []
            for p in pts:
                v0, v1, v2 = b - a, c - a, p - a
                den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
                with np.errstate(divide="ignore", invalid="ignore"):
                    l1 = (v2[:, 0] * v1[:, 1] - v2[:, 1] * v1[:, 0]) / den
                    l2 = (v0[:, 0] * v2[:, 1] - v0[:, 1] * v2[:, 0]) / den
                inside = np.flatnonzero((l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1) & (np.abs(den) > 0))
                if len(inside):
                    k = inside[np.argmax(tri[front[inside], :, 2].mean(axis=1))]   # the front-most sheet
                    f_idx.append(front[k])
                    bary.append([1.0 - l1[k] - l2[k], l1[k], l2[k]])
            if len(f_idx) >= 2:
                out.append((np.array(f_idx), np.array(bary)))
    return out


def default_reference(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The shape that places the brows: the built-in template for the built-in
    topology (so the brows are the same skin on every identity, caricature and
    expression), otherwise the mesh itself."""
    from generators.expressions.fdt import builtin_reference

    try:
        template, template_faces = builtin_reference()
    except RuntimeError:        # anny's data is not installed: nothing built in
        return vertices
    if len(template) == len(vertices) and np.array_equal(template_faces, faces):
        return template
    return vertices


def _splat(path: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    """Add bilinear footprints of points to a path image in place."""
    size_y, size_x = path.shape
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy),
                       (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < size_x) & (yi >= 0) & (yi < size_y)
        np.add.at(path, (yi[ok], xi[ok]), wt[ok])


def depth_slack(zb: np.ndarray, tolerance: float) -> np.ndarray:
    """Per-pixel depth allowance of the visibility test.

    A line point on a silhouette grazes its own surface, whose depth at the
    pixel centre can differ from the point's by the local depth slope times a
    pixel; the slack is the fixed tolerance plus 1.5 times the largest depth
    step to a covered neighbour, so silhouettes stay while lines well behind
    another surface (a cheek behind the nose) are hidden.
    """
    finite = np.isfinite(zb)
    z = np.where(finite, zb, 0.0)
    slope = np.zeros_like(z)
    h, w = z.shape
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dx == dy == 0:
                continue
            shifted = np.full_like(z, np.nan)
            ys, yd = slice(max(dy, 0), h + min(dy, 0)), slice(max(-dy, 0), h + min(-dy, 0))
            xs, xd = slice(max(dx, 0), w + min(dx, 0)), slice(max(-dx, 0), w + min(-dx, 0))
            shifted[yd, xd] = np.where(finite[ys, xs], z[ys, xs], np.nan)
            step = np.abs(shifted - z)
            slope = np.fmax(slope, np.where(finite, step, np.nan))
    return tolerance + 1.5 * np.nan_to_num(slope)


def _draw_segments(path: np.ndarray, camera: Camera, segments: np.ndarray, zb: np.ndarray,
                   slack: np.ndarray) -> None:
    """Rasterise 3D segments (s, 2, 3 in view space) where they are visible:
    no surface nearer than the point's depth minus ``slack`` at its pixel."""
    if not len(segments):
        return
    a, b = segments[:, 0], segments[:, 1]

    ax, ay, _ = project_view(camera, a)
    bx, by, _ = project_view(camera, b)
    steps = np.maximum(np.ceil(np.hypot(bx - ax, by - ay) / 0.5).astype(int), 1)
    seg = np.repeat(np.arange(len(a)), steps + 1)
    s = (np.arange(len(seg)) - np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)) / np.repeat(steps, steps + 1)
    pts = a[seg] + s[:, None] * (b[seg] - a[seg])
    x, y, depth = project_view(camera, pts)
    size = camera.image_size[0]
    xi, yi = np.clip(np.rint(x).astype(int), 0, size - 1), np.clip(np.rint(y).astype(int), 0, size - 1)
    visible = ~np.isfinite(zb[yi, xi]) | (depth <= zb[yi, xi] + slack[yi, xi])
    inside = (x >= -0.5) & (x <= size - 0.5) & (y >= -0.5) & (y <= size - 0.5)
    keep = visible & inside
    _splat(path, x[keep], y[keep])


def _loop_hull(x: np.ndarray, y: np.ndarray, size: int) -> np.ndarray:
    """(size, size) bool: pixel centres inside the convex hull of projected loop points."""
    from scipy.spatial import ConvexHull, QhullError
    from skimage.draw import polygon

    mask = np.zeros((size, size), dtype=bool)
    pts = np.column_stack([x, y])
    try:
        hull = pts[ConvexHull(pts).vertices]
    except QhullError:          # a loop seen edge-on projects to a line
        return mask
    rr, cc = polygon(hull[:, 1], hull[:, 0], shape=mask.shape)
    mask[rr, cc] = True
    return mask


@dataclass(frozen=True)
class FeatureLines:
    """Rendering paths of a mesh.

    main : (H, W) float, black feature lines (boundary loops, contours, creases, brows)
    coverage : (H, W) bool, pixels the mesh covers
    eyes : list of two (H, W) bool masks, the visible eye openings
    openings : list of (H, W) bool masks, every hole of the coverage
    """

    main: np.ndarray
    coverage: np.ndarray
    eyes: list
    openings: list


def mesh_feature_lines(vertices, faces, *, yaw: float | None = None, framing=None, size: int = REFERENCE_SIZE,
                       crease_deg: float = SketchStyle.crease_deg, reference=None,
                       line_width: float = 1.0) -> FeatureLines:
    """Feature lines of a facial mask seen by the study camera.

    vertices, faces : the mesh; yaw, framing : as for ``Renderer.render`` (defaults: the
    study's yaw and this mesh's own framing); size : image size in pixels;
    reference : shape that names the openings and snaps the brows once (default: the
    built-in template for the built-in topology, else the mesh itself; pass a user face
    set's mean so that the brows stay on the same skin under caricatures and expressions).
    """
    from generators.expressions.frame import find_openings

    v = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise BadInput(f"vertices must be a finite (n, 3) array, got shape {v.shape}")
    yaw = STUDY_YAW_DEG if yaw is None else float(yaw)
    framing = framing or Framing.of(v, yaw=yaw)
    camera = render_camera(framing, yaw, size)
    distance = view_distance(camera)
    cam = view_space(camera, v)
    x, y, depth = project_view(camera, cam)
    zb = zbuffer(x, y, depth, faces, size)
    tolerance = DEPTH_TOLERANCE * distance
    path = np.zeros((size, size))

    uniq, counts, f1, f2 = _edges(faces)
    boundary = uniq[counts == 1]
    fn = np.cross(cam[faces[:, 1]] - cam[faces[:, 0]], cam[faces[:, 2]] - cam[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    interior = counts == 2
    cosang = np.einsum("ij,ij->i", fn[f1[interior]], fn[f2[interior]])
    creases = uniq[interior][cosang < np.cos(np.radians(crease_deg))]
    normals = vertex_normals(cam, faces)
    segments = [cam[boundary], cam[creases].reshape(-1, 2, 3),
                contour_segments(cam, faces, normals, distance)]
    ref = default_reference(v, faces) if reference is None else np.asarray(reference, dtype=float)
    try:
        openings_topo = find_openings(ref, faces)
        chains = brow_curves(ref, faces)
    except BadInput:
        openings_topo, chains = None, []
    for f_idx, bary in chains:
        pts = np.einsum("mk,mkd->md", bary, cam[faces[f_idx]])
        segments.append(np.stack([pts[:-1], pts[1:]], axis=1))
    slack = depth_slack(zb, tolerance)
    for seg in segments:
        _draw_segments(path, camera, np.asarray(seg).reshape(-1, 2, 3), zb, slack)
    path = ndimage.gaussian_filter(path, 0.45 * line_width) * (2.0 * line_width)
    coverage = np.isfinite(zb)
    holes = opening_masks(coverage)
    eyes = []
    if openings_topo is not None:
        for loop in (openings_topo.eye_left, openings_topo.eye_right):
            eyes.append(_loop_hull(x[loop], y[loop], size) & ~coverage)
    return FeatureLines(np.clip(path, 0.0, 1.0), coverage, eyes, holes)


def sketch_mesh(vertices, faces, *, seed: int, yaw: float | None = None, framing=None,
                size: int = REFERENCE_SIZE, style: SketchStyle | None = None, shaded: np.ndarray | None = None,
                renderer=None, reference=None) -> np.ndarray:
    """Sketch of a mesh from its 3D feature lines.

    Parameters
    ----------
    vertices, faces : the facial mask
    seed : int
    yaw, framing : the view, as for ``Renderer.render`` (share the framing across a group)
    size : pixels (taken from ``renderer`` or ``shaded`` when given)
    style : SketchStyle
    shaded : (size, size, 3) render of the same view; its edges become the grey extra marks
        (``style.image_edges``); rendered with ``renderer`` when only that is given
    reference : the neutral shape naming openings and brows (see :func:`mesh_feature_lines`)

    Returns
    -------
    (size, size, 3) uint8 RGB
    """
    style = style or SketchStyle()
    if renderer is not None:
        size = renderer.size
    elif shaded is not None:
        size = np.asarray(shaded).shape[0]
    yaw = STUDY_YAW_DEG if yaw is None else float(yaw)
    framing = framing or Framing.of(np.asarray(vertices, float), yaw=yaw)
    # small sketches are drawn at the reference size and reduced: strokes of a
    # pixel or two would otherwise turn into rows of dots
    draw = max(int(size), REFERENCE_SIZE)
    scaled = style.scaled(draw)
    lines = mesh_feature_lines(vertices, faces, yaw=yaw, framing=framing, size=draw,
                               crease_deg=style.crease_deg, reference=reference,
                               line_width=draw / REFERENCE_SIZE)
    extra = None
    if style.image_edges:
        if shaded is None and renderer is not None:
            shaded = renderer.render(vertices, faces, yaw=yaw, framing=framing)
        if shaded is not None:
            _, edges = image_feature_lines(resize_square(check_rgb(shaded), draw))
            # edges already drawn as main lines are not repeated in grey
            edges = edges * (ndimage.maximum_filter(lines.main, size=5) < PATH_THRESHOLD)
            extra = edges * lines.coverage
    fill = fill_from_openings(lines.openings, lines.eyes or None, style.fill)
    return resize_square(sketch_from_paths(lines.main, extra, seed=seed, style=scaled, fill_mask=fill), int(size))


def render_sketch(renderer, vertices, faces, *, seed: int, yaw: float | None = None, framing=None,
                  style: SketchStyle | None = None, reference=None) -> np.ndarray:
    """The ``sketch`` render style for the stimulus build: same view and size as
    ``renderer.render(vertices, faces, yaw=yaw, framing=framing)``, drawn as strokes."""
    return sketch_mesh(vertices, faces, seed=seed, yaw=yaw if yaw is not None else renderer.settings.yaw,
                       framing=framing, style=style, renderer=renderer, reference=reference)
