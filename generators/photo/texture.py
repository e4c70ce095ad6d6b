"""Per-vertex colour from the photo, and 3D-CariNet's four texture styles.

A vertex takes the photo's colour where it projects when it is *observed*:
facing the camera, not hidden behind another part of the face (nose, brow),
inside the photo and inside the landmarks' hull (outside it lie hair, ears
and background, which the mask's forehead and temples would otherwise pick
up).  Where it is not, it takes the colour of its mirror vertex when that one
is observed (the hidden cheek of a turned head), else the face's median skin
colour; the three blend smoothly by the observation weights so there are no
seams.

Styles (3D-CariNet section 3.3: "skin", green, orange, black-and-white) are
colour transforms of the natural texture: a duotone from a dark to a light
colour along the luminance, stretched to the face's own range, so shading
and features survive while the palette changes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caristudy_common.errors import BadInput
from generators.operators import vertex_normals

TEXTURE_STYLES = ("natural", "green", "orange", "black-and-white")
# duotone ends (sRGB floats): luminance 0 -> dark, 1 -> light
STYLE_DUOTONES = {
    "green": ((0.04, 0.20, 0.07), (0.72, 0.96, 0.56)),
    "orange": ((0.30, 0.09, 0.02), (1.00, 0.82, 0.50)),
    "black-and-white": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}
LUMA = (0.2126, 0.7152, 0.0722)            # Rec. 709
STYLE_STRETCH_PERCENTILES = (1.0, 99.8)    # face luminance range mapped onto the duotone
STYLE_GAMMA = 0.9                          # < 1 lifts the mid-tones a little
FALLBACK_SKIN_RGB = (0.87, 0.74, 0.65)     # when no skin is observed at all

FACING_RANGE = (0.15, 0.45)   # cosine to the camera: 0 weight below, full weight above
OCCLUSION_TOLERANCE_M = 0.003  # depth behind the nearest surface still counted as visible
HULL_MARGIN = 0.04            # soft edge inside the landmark hull, fraction of its width
SKIN_MIN_WEIGHT = 0.8         # well-observed "rest" vertices inside the band give the skin colour
SKIN_REGION = 3               # index of "rest" in REGION_NAMES
BLUR_PER_SPACING = 0.5        # photo blur sigma per projected vertex spacing (anti-aliasing)
ZBUFFER_CELL_PER_SPACING = 0.5  # occlusion buffer cell, per projected vertex spacing
ZBUFFER_LEVELS = 3            # barycentric subdivision of each splatted triangle (10 samples)
SKIN_TEST_BAND = 0.15         # outer band of the hull (fraction of its width) checked for skin colour
SKIN_TOLERANCE_LAB = (8.0, 16.0)  # CIELAB distances: skin-like below, not at all above
SKIN_LIGHTNESS_WEIGHT = 0.5   # shading changes lightness more than hue
FILL_SMOOTHNESS = 1.0         # graph-Laplacian weight of the fill (spreads colour ~ sqrt(1/pull) edges)
FILL_SKIN_PULL = 0.05         # pull of unobserved vertices towards the skin colour
FILL_TOLERANCE = 1e-4         # relative residual of the fill's solve
FILL_MAX_ITERATIONS = 500


def check_style(style: str) -> str:
    if style not in TEXTURE_STYLES:
        raise BadInput(f"unknown texture style {style!r}; styles are {', '.join(TEXTURE_STYLES)}")
    return style


def apply_style(colors: np.ndarray, style: str) -> np.ndarray:
    """(n, 3) sRGB floats in [0, 1] -> the same in ``style``."""
    check_style(style)
    colors = np.clip(np.asarray(colors, float), 0.0, 1.0)
    if style == "natural":
        return colors.copy()
    luma = colors @ np.asarray(LUMA)
    lo, hi = np.percentile(luma, STYLE_STRETCH_PERCENTILES)
    t = np.clip((luma - lo) / max(hi - lo, 1e-6), 0.0, 1.0) ** STYLE_GAMMA
    dark, light = (np.asarray(c, float) for c in STYLE_DUOTONES[style])
    return dark + t[:, None] * (light - dark)


def _smoothstep(x, lo, hi):
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def observation_weights(vertices, faces, camera, landmark_points, image_size) -> tuple:
    """How well the photo shows each vertex.

    Returns
    -------
    weight : (n,) in [0, 1]
    inset : (n,) signed distance inside the landmarks' hull, as a fraction of its width
    """
    from scipy.spatial import ConvexHull

    h, w = image_size
    px = camera.project(vertices)
    depth = camera.depth(vertices)
    facing = (vertex_normals(vertices, faces) * camera.towards_camera(vertices)).sum(axis=1)
    weight = _smoothstep(facing, *FACING_RANGE)

    weight = weight * ~occluded(px, depth, faces, facing)

    inside_image = (px[:, 0] >= 0.5) & (px[:, 0] <= w - 0.5) & (px[:, 1] >= 0.5) & (px[:, 1] <= h - 0.5)
    weight = weight * inside_image

    # inside the landmarks' convex hull, with a soft edge
    hull = landmark_points[ConvexHull(landmark_points).vertices]  # counter-clockwise (math axes)
    a, b = hull, np.roll(hull, -1, axis=0)
    d = b - a
    inward = np.column_stack([-d[:, 1], d[:, 0]])
    inward /= np.linalg.norm(inward, axis=1, keepdims=True)
    # orientation: inward normals must point at the hull's centroid
    if ((hull.mean(axis=0) - a) * inward).sum(axis=1).mean() < 0:
        inward = -inward
    signed = np.full(len(px), -np.inf)
    seen = weight > 0
    signed[seen] = ((px[seen, None, :] - a[None]) * inward[None]).sum(axis=2).min(axis=1)
    inset = signed / float(np.ptp(hull[:, 0]))
    weight = weight * np.clip(inset / HULL_MARGIN, 0.0, 1.0)
    return weight, inset


def occluded(px: np.ndarray, depth: np.ndarray, faces: np.ndarray, facing: np.ndarray) -> np.ndarray:
    """(n,) bool: vertices behind another part of the surface (a z-buffer of the triangles).

    Only triangles with a vertex facing the camera are drawn (the mask is seen
    from its front; its back faces lie behind it).  The buffer's cells are
    about half a projected vertex spacing wide and each triangle is splatted
    as barycentric samples, enough to cover the cells it spans.
    """
    drawn = faces[facing[faces].max(axis=1) > 0]
    if not len(drawn):
        return np.ones(len(px), dtype=bool)
    tri_px = px[drawn]                                   # (f, 3, 2)
    spacing = float(np.median(np.linalg.norm(tri_px[:, 1] - tri_px[:, 0], axis=1)))
    cell = max(ZBUFFER_CELL_PER_SPACING * spacing, 0.25)
    lo = px.min(axis=0)
    pts = np.matmul(_SAMPLES, (tri_px - lo) / cell)     # (f, s, 2) in cells
    dep = depth[drawn] @ _SAMPLES.T                      # (f, s)
    ij = pts.reshape(-1, 2).astype(np.int64)             # non-negative: floor
    vij = ((px - lo) / cell).astype(np.int64)
    cols = int(max(ij[:, 0].max(), vij[:, 0].max())) + 1
    rows = int(max(ij[:, 1].max(), vij[:, 1].max())) + 1
    zbuf = np.full(rows * cols, np.inf)
    np.minimum.at(zbuf, ij[:, 1] * cols + ij[:, 0], dep.ravel())
    nearest = zbuf[vij[:, 1] * cols + vij[:, 0]]
    return depth > nearest + OCCLUSION_TOLERANCE_M


def _barycentric_samples(levels: int) -> np.ndarray:
    pts = [(i, j, levels - i - j) for i in range(levels + 1) for j in range(levels + 1 - i)]
    return np.array(pts, float) / levels


_SAMPLES = _barycentric_samples(ZBUFFER_LEVELS)


def sample_photo(image: np.ndarray, px: np.ndarray, sigma: float = 0.0) -> np.ndarray:
    """Bilinear colours (n, 3) floats of continuous pixel positions (pixel centres at +0.5)."""
    import cv2

    img = image.astype(np.float32) / 255.0
    if sigma > 0.5:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    coords = (px - 0.5).astype(np.float32)
    sampled = cv2.remap(img, coords[:, 0:1], coords[:, 1:2], interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
    return sampled.reshape(-1, 3).astype(np.float64)


@dataclass(frozen=True, eq=False)
class MeshTexturing:
    """What texturing needs of a topology, computed once: triangles, regions, mirror map, Laplacian."""

    faces: np.ndarray
    regions: np.ndarray
    mirror: np.ndarray
    laplacian: object  # (n, n) sparse graph Laplacian

    @classmethod
    def of(cls, mean: np.ndarray, faces: np.ndarray, regions: np.ndarray) -> "MeshTexturing":
        import scipy.sparse as sp

        from generators.photo.correspondence import vertex_mirror

        n = len(mean)
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        e = np.unique(np.sort(e, axis=1), axis=0)
        adj = sp.coo_matrix((np.ones(2 * len(e)), (e.ravel(), e[:, ::-1].ravel())), shape=(n, n)).tocsr()
        lap = sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj
        return cls(faces=np.asarray(faces), regions=np.asarray(regions), mirror=vertex_mirror(mean),
                   laplacian=lap.tocsc())


def _block_cg(a, b: np.ndarray, x: np.ndarray, inverse_diagonal: np.ndarray) -> np.ndarray:
    """Jacobi-preconditioned conjugate gradients for A X = B, all columns at once.

    Works on (columns, n) arrays: row-wise reductions are an order of
    magnitude faster than column-wise ones on (n, 3) arrays.
    """
    b, x = np.ascontiguousarray(b.T), np.ascontiguousarray(x.T)

    def apply(v):
        return np.stack([a @ row for row in v])

    r = b - apply(x)
    z = inverse_diagonal * r
    p = z.copy()
    rz = (r * z).sum(axis=1)
    limit = (FILL_TOLERANCE * np.linalg.norm(b, axis=1)) ** 2
    for _ in range(FILL_MAX_ITERATIONS):
        if ((r * r).sum(axis=1) <= limit).all():
            break
        ap = apply(p)
        alpha = rz / np.maximum((p * ap).sum(axis=1), 1e-300)
        x += alpha[:, None] * p
        r -= alpha[:, None] * ap
        z = inverse_diagonal * r
        rz_new = (r * z).sum(axis=1)
        p = z + (rz_new / np.maximum(rz, 1e-300))[:, None] * p
        rz = rz_new
    return x.T


def skin_likeness(colors: np.ndarray, skin: np.ndarray) -> np.ndarray:
    """(n,) in [0, 1]: closeness of colours to the skin colour in CIELAB (lightness half-weighted)."""
    import cv2

    lab = cv2.cvtColor(np.vstack([colors, skin[None]]).astype(np.float32)[None], cv2.COLOR_RGB2LAB)[0]
    d = (lab[:-1] - lab[-1]) * np.array([SKIN_LIGHTNESS_WEIGHT, 1.0, 1.0])
    return 1.0 - _smoothstep(np.linalg.norm(d, axis=1), *SKIN_TOLERANCE_LAB)


def texture_from_photo(image, vertices, camera, landmark_points, mesh: MeshTexturing) -> tuple:
    """Per-vertex natural colours of a fitted face.

    Returns
    -------
    colors : (n, 3) sRGB floats in [0, 1]
    observed : (n,) weight of the photo's own colour at each vertex, in [0, 1]
    skin : (3,) the median skin colour the unobserved parts fade to
    """
    from scipy.sparse import diags

    faces = mesh.faces
    vertices = np.asarray(vertices, float)
    weight, inset = observation_weights(vertices, faces, camera, landmark_points, image.shape[:2])
    px = camera.project(vertices)
    spacing = float(np.median(np.linalg.norm(px[faces[:, 1]] - px[faces[:, 0]], axis=1)))
    # only the face's neighbourhood is blurred and sampled
    lo = np.floor(np.clip(px.min(axis=0) - 8, 0, None)).astype(int)
    hi = np.ceil(np.minimum(px.max(axis=0) + 8, [image.shape[1], image.shape[0]])).astype(int)
    if (hi <= lo).any():
        raise BadInput("the fitted face lies outside the photo")
    sampled = sample_photo(image[lo[1]:hi[1], lo[0]:hi[0]], px - lo, BLUR_PER_SPACING * spacing)

    skin_sel = (weight >= SKIN_MIN_WEIGHT) & (mesh.regions[:, SKIN_REGION] > 0.5) & (inset > SKIN_TEST_BAND)
    skin = np.median(sampled[skin_sel], axis=0) if skin_sel.sum() >= 10 else np.asarray(FALLBACK_SKIN_RGB)
    # near the hull's edge hair, ears and background intrude: keep only skin-like colours there
    edge = 1.0 - _smoothstep(inset, SKIN_TEST_BAND / 2.0, SKIN_TEST_BAND)
    weight = weight * (1.0 - edge * (1.0 - skin_likeness(sampled, skin)))

    # anchors: the vertex's own colour, else its mirror image's
    w_m = (1.0 - weight) * weight[mesh.mirror]
    anchor_w = weight + w_m
    anchor = (weight[:, None] * sampled + w_m[:, None] * sampled[mesh.mirror]) / np.maximum(anchor_w, 1e-12)[:, None]
    # unobserved parts: screened diffusion from the anchors, fading to the skin colour
    # (symmetric positive definite: conjugate gradients, from the skin colour, with a
    # Jacobi preconditioner; a direct factorisation costs ten times more here)
    diagonal = anchor_w + FILL_SKIN_PULL
    system = (diags(diagonal) + FILL_SMOOTHNESS * mesh.laplacian).tocsr()
    inverse_diagonal = 1.0 / (diagonal + FILL_SMOOTHNESS * mesh.laplacian.diagonal())
    rhs = anchor_w[:, None] * anchor + FILL_SKIN_PULL * skin[None, :]
    filled = _block_cg(system, rhs, np.tile(skin, (len(rhs), 1)), inverse_diagonal)
    colors = anchor_w[:, None] * anchor + (1.0 - anchor_w[:, None]) * filled
    return np.clip(colors, 0.0, 1.0), weight, skin
