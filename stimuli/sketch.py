"""Moment-based stroke rendering: the ``sketch`` style (Obaid, Mukundan and
Billinghurst 2010, section VI).

A sketch is drawn from a *rendering path*, an image of feature lines:

- from the 3D mesh (:func:`mesh_feature_lines`), projected by the same camera
  as :class:`stimuli.render.Renderer`: the mask's boundary loops (outer
  contour, eye openings, mouth slit), occluding contours (zero crossings of
  n . v inside the triangles), crease edges, and the eyebrows as a feature
  curve fixed on the topology (the mask has no brow geometry, and the paper's
  AAM path has brows); hidden parts are removed with a z-buffer;
- or from the edges of a rendered image (:func:`image_feature_lines`: Canny
  on the luminance plus the silhouette).

Strokes (eqs. 7-10): the path image is cut into s x s windows; each window's
geometric moments G_pq give the equivalent rectangle of its path pixels
(centre, orientation theta, length h; the width w is the user's stroke width).
A window holding separate pieces of path gets one stroke per connected piece
(Obaid, Mukundan and Bell 2006).  Large strokes are painted first, then small
ones: extra stroke locations are drawn at random near every path pixel, each
with its own s/2 x s/2 window.  Main features are black, extra marks grey;
strokes are alpha-blended on a white canvas and the eye openings get their
pupils filled last.  Every random choice comes from the ``seed``.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from functools import lru_cache

import numpy as np
from scipy import ndimage

from caristudy_common.errors import BadInput

REFERENCE_SIZE = 768           # image size the pixel defaults below are tuned for
DEFAULT_WINDOW = 8             # s at REFERENCE_SIZE
PATH_THRESHOLD = 0.2           # path intensity that counts as "on the path"
MIN_STROKE_MASS = 1.5          # windows with less path mass get no stroke
# Brow feature curve (left brow; the right one mirrors it), in face-frame
# units (see generators.expressions.frame), measured where anny's brow
# targets move the skin the most.
BROW_CURVE_LEFT = ((0.22, 0.92), (0.42, 0.98), (0.62, 1.01), (0.84, 1.03), (1.04, 1.01),
                   (1.24, 0.96), (1.40, 0.88))
BROW_THICKNESS = 0.07          # brow height at its head (frame units, ~3 mm)
BROW_CURVES = 5                # parallel curves that fill a brow
DEPTH_TOLERANCE = 0.01         # visibility slack, fraction of the camera distance


@dataclass(frozen=True)
class SketchStyle:
    """Parameters of the stroke renderer (pixels refer to a 768 px image and scale with size).

    window : s, side of the large-stroke windows (px); small strokes use s / 2
    stroke_width : w, width of a large stroke (px); small strokes are half as wide
    extra_rate : chance that a path pixel spawns an extra (small) stroke location
    spread : how far (px) an extra location may lie from its path pixel (None = s / 2)
    main_ink, extra_ink : grey level of main / extra strokes (0 black, 1 white)
    main_alpha, extra_alpha : opacity of one stroke
    jitter_deg : random rotation of each stroke (degrees, hand-drawn look)
    fill : 'pupils' (a black pupil in each eye opening), 'openings' (fill every
        opening of the face) or 'none'
    crease_deg : dihedral angle above which a mesh edge is a crease line
    image_edges : add edges of the shaded render as extra (grey) marks
    """

    window: float = DEFAULT_WINDOW
    stroke_width: float = 2.4
    extra_rate: float = 0.3
    spread: float | None = None
    main_ink: float = 0.06
    extra_ink: float = 0.42
    main_alpha: float = 0.85
    extra_alpha: float = 0.45
    jitter_deg: float = 6.0
    fill: str = "pupils"
    crease_deg: float = 55.0
    image_edges: bool = True

    def __post_init__(self):
        ranges = {"window": (2, 64), "stroke_width": (0.5, 16), "extra_rate": (0, 1),
                  "main_ink": (0, 1), "extra_ink": (0, 1), "main_alpha": (0, 1),
                  "extra_alpha": (0, 1), "jitter_deg": (0, 45), "crease_deg": (1, 179)}
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
                raise BadInput(f"sketch {name} must be a number in [{lo}, {hi}], got {value!r}")
        if self.spread is not None and (not isinstance(self.spread, (int, float)) or not 0 <= self.spread <= 64):
            raise BadInput(f"sketch spread must be a number in [0, 64] px or None, got {self.spread!r}")
        if self.fill not in ("pupils", "openings", "none"):
            raise BadInput(f"sketch fill must be 'pupils', 'openings' or 'none', got {self.fill!r}")

    def scaled(self, size: int) -> "SketchStyle":
        """Pixel quantities scaled from the 768 px reference to ``size``."""
        k = size / REFERENCE_SIZE
        return replace(self, window=max(2.0, self.window * k), stroke_width=max(0.5, self.stroke_width * k),
                       spread=None if self.spread is None else self.spread * k)

    def with_(self, **changes) -> "SketchStyle":
        unknown = sorted(set(changes) - {f.name for f in fields(self)})
        if unknown:
            raise BadInput(f"unknown sketch option {unknown[0]!r}")
        return replace(self, **changes)


# --------------------------------------------------------------------------- moments


@dataclass(frozen=True)
class StrokeShape:
    """Equivalent rectangle of an intensity distribution (eqs. 8-10).

    mass : G00;  xc, yc : centre (x = column, y = row, pixel centres at integers)
    theta : orientation of the long side, radians from +x towards +y
    width, height : w (short side) and h (long side)
    """

    mass: float
    xc: float
    yc: float
    theta: float
    width: float
    height: float


def geometric_moments(image: np.ndarray, order: int = 2) -> np.ndarray:
    """G_pq = sum_x sum_y x^p y^q I(x, y) for p, q <= order (eq. 7); returns G[p, q]."""
    img = np.asarray(image, dtype=float)
    ys, xs = np.arange(img.shape[0], dtype=float), np.arange(img.shape[1], dtype=float)
    xp = np.stack([xs ** p for p in range(order + 1)])      # (p, W)
    yq = np.stack([ys ** q for q in range(order + 1)])      # (q, H)
    return xp @ img.T @ yq.T                                # (p, q)


def equivalent_rectangle(image: np.ndarray, origin=(0.0, 0.0)) -> StrokeShape | None:
    """The rectangle with the same moments as ``image`` (eqs. 8-10), or None if it is empty.

    ``origin`` (x0, y0) is added to the centre (the window's place in the full image).
    """
    g = geometric_moments(image)
    m00 = g[0, 0]
    if m00 <= 1e-12:
        return None
    xc, yc = g[1, 0] / m00, g[0, 1] / m00
    a = g[2, 0] / m00 - xc * xc
    b = 2.0 * (g[1, 1] / m00 - xc * yc)
    c = g[0, 2] / m00 - yc * yc
    delta = np.sqrt(b * b + (a - c) ** 2)
    theta = 0.5 * np.arctan2(b, a - c)
    w = np.sqrt(max(6.0 * (a + c - delta), 0.0))
    h = np.sqrt(max(6.0 * (a + c + delta), 0.0))
    return StrokeShape(float(m00), float(xc + origin[0]), float(yc + origin[1]), float(theta), float(w), float(h))


# --------------------------------------------------------------------------- strokes


@dataclass(frozen=True)
class Strokes:
    """Rectangular strokes, one row each: centre x, y, angle, length, width, ink, alpha."""

    data: np.ndarray

    def __len__(self):
        return len(self.data)


def _window_strokes(window: np.ndarray, x0: float, y0: float) -> list:
    """One equivalent rectangle per connected piece of path in a window."""
    on = window > PATH_THRESHOLD
    labels, n = ndimage.label(on, structure=np.ones((3, 3)))
    out = []
    for k in range(1, n + 1):
        shape = equivalent_rectangle(np.where(labels == k, window, 0.0), (x0, y0))
        if shape is not None and shape.mass >= MIN_STROKE_MASS:
            out.append(shape)
    return out


def large_strokes(path: np.ndarray, window: int) -> list:
    """Strokes of the s x s windows tiling the path image (paper Fig. 9)."""
    h, w = path.shape
    s = int(window)
    out = []
    ny, nx = -(-h // s), -(-w // s)
    padded = np.zeros((ny * s, nx * s))
    padded[:h, :w] = path
    mass = padded.reshape(ny, s, nx, s).sum(axis=(1, 3))
    for by, bx in zip(*np.nonzero(mass >= MIN_STROKE_MASS)):
        y0, x0 = by * s, bx * s
        out.extend(_window_strokes(padded[y0:y0 + s, x0:x0 + s], x0, y0))
    return out


def stroke_locations(path: np.ndarray, rng: np.random.Generator, rate: float, spread: float) -> np.ndarray:
    """Extra stroke positions (k, 2) as (x, y): each path pixel spawns one with
    probability ``rate``, offset uniformly within ``spread`` pixels (paper Figs. 6-7)."""
    ys, xs = np.nonzero(path > PATH_THRESHOLD)
    pick = rng.random(len(xs)) < rate
    xs, ys = xs[pick].astype(float), ys[pick].astype(float)
    radius = spread * np.sqrt(rng.random(len(xs)))
    angle = rng.uniform(0.0, 2.0 * np.pi, len(xs))
    pts = np.column_stack([xs + radius * np.cos(angle), ys + radius * np.sin(angle)])
    h, w = path.shape
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    return pts[inside]


def small_strokes(path: np.ndarray, locations: np.ndarray, window: int) -> list:
    """One stroke per extra location, from the s/2 x s/2 window centred on it;
    the stroke sits at the location itself (paper section VI-C)."""
    half = max(int(window) // 2, 2)
    h, w = path.shape
    out = []
    for x, y in locations:
        x0, y0 = int(round(x)) - half // 2, int(round(y)) - half // 2
        xa, ya = max(x0, 0), max(y0, 0)
        win = path[ya:min(y0 + half, h), xa:min(x0 + half, w)]
        shape = equivalent_rectangle(np.where(win > PATH_THRESHOLD, win, 0.0), (xa, ya))
        if shape is None or shape.mass < MIN_STROKE_MASS / 2:
            continue
        out.append(StrokeShape(shape.mass, float(x), float(y), shape.theta, shape.width, shape.height))
    return out


def paint_strokes(canvas: np.ndarray, strokes: np.ndarray) -> None:
    """Alpha-blend antialiased rectangles into a grey canvas in place (rows of :class:`Strokes`)."""
    h, w = canvas.shape
    for xc, yc, theta, length, width, ink, alpha in strokes:
        reach = 0.5 * np.hypot(length, width) + 1.0
        x0, x1 = max(int(np.floor(xc - reach)), 0), min(int(np.ceil(xc + reach)) + 1, w)
        y0, y1 = max(int(np.floor(yc - reach)), 0), min(int(np.ceil(yc + reach)) + 1, h)
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        dx, dy = xx - xc, yy - yc
        ct, st = np.cos(theta), np.sin(theta)
        along = np.abs(dx * ct + dy * st)
        across = np.abs(-dx * st + dy * ct)
        cover = np.clip(0.5 * length - along + 0.5, 0.0, 1.0) * np.clip(0.5 * width - across + 0.5, 0.0, 1.0)
        a = alpha * cover
        patch = canvas[y0:y1, x0:x1]
        patch *= 1.0 - a
        patch += a * ink


def _as_rows(shapes, width: float, ink: float, alpha: float, rng: np.random.Generator,
             jitter_deg: float, min_length: float, grow: bool = False) -> np.ndarray:
    """Stroke rows; with ``grow`` a thick piece of path (a brow) widens its stroke
    to the equivalent rectangle's width, otherwise w is the user's (thin paths)."""
    if not shapes:
        return np.zeros((0, 7))
    rows = np.array([[s.xc, s.yc, s.theta, max(s.height, min_length)] for s in shapes])
    widths = np.array([max(width, s.width) if grow else width for s in shapes])
    rows[:, 2] += np.radians(jitter_deg) * rng.uniform(-1.0, 1.0, len(rows))
    n = len(rows)
    return np.column_stack([rows, widths, np.clip(ink + rng.normal(0, 0.04, n), 0, 1),
                            np.clip(alpha * rng.uniform(0.8, 1.0, n), 0, 1)])


def compose_strokes(main_path: np.ndarray, extra_path: np.ndarray | None = None, *, seed: int,
                    style: SketchStyle = SketchStyle()) -> tuple:
    """All strokes of a sketch, coarse to fine.

    Returns
    -------
    Strokes in painting order (large main, large extra, small), and the extra locations (k, 2).
    """
    rng = np.random.default_rng(seed)
    s = max(int(round(style.window)), 2)
    spread = s / 2.0 if style.spread is None else float(style.spread)
    main = np.clip(np.asarray(main_path, dtype=float), 0.0, 1.0)
    extra = None if extra_path is None else np.clip(np.asarray(extra_path, dtype=float), 0.0, 1.0)
    rows = [_as_rows(large_strokes(main, s), style.stroke_width, style.main_ink, style.main_alpha,
                     rng, style.jitter_deg, style.stroke_width, grow=True)]
    if extra is not None:
        rows.append(_as_rows(large_strokes(extra, s), style.stroke_width * 0.75, style.extra_ink,
                             style.extra_alpha, rng, style.jitter_deg, style.stroke_width))
    combined = main if extra is None else np.maximum(main, extra)
    locations = stroke_locations(combined, rng, style.extra_rate, spread)
    rows.append(_as_rows(small_strokes(combined, locations, s), style.stroke_width * 0.5,
                         style.extra_ink, style.extra_alpha, rng, style.jitter_deg, style.stroke_width))
    return Strokes(np.concatenate(rows)), locations


def stroke_reach(style: SketchStyle) -> float:
    """How far (px) from the path any painted pixel can lie for this style."""
    s = max(int(round(style.window)), 2)
    spread = s / 2.0 if style.spread is None else float(style.spread)
    # a large stroke: centred inside its window, at most a window diagonal long
    large = s * np.sqrt(2.0) + style.stroke_width + 1.0
    small = spread + 0.5 * (s // 2) * np.sqrt(2.0) + style.stroke_width + 1.0
    return float(max(large, small))


def sketch_from_paths(main_path: np.ndarray, extra_path: np.ndarray | None = None, *, seed: int,
                      style: SketchStyle = SketchStyle(), fill_mask: np.ndarray | None = None) -> np.ndarray:
    """Paint a sketch from path images; returns (H, W, 3) uint8 RGB on white.

    main_path, extra_path : (H, W) path intensities in [0, 1] (black / grey strokes)
    fill_mask : (H, W) bool, painted black last (pupils)
    """
    main_path = np.asarray(main_path, dtype=float)
    if main_path.ndim != 2:
        raise BadInput(f"a rendering path must be a 2D image, got shape {main_path.shape}")
    if extra_path is not None and np.shape(extra_path) != main_path.shape:
        raise BadInput(f"extra path shape {np.shape(extra_path)} differs from {main_path.shape}")
    strokes, _ = compose_strokes(main_path, extra_path, seed=seed, style=style)
    canvas = np.ones(main_path.shape)
    paint_strokes(canvas, strokes.data)
    if fill_mask is not None:
        fill = ndimage.gaussian_filter(np.asarray(fill_mask, dtype=float), 0.6)
        canvas = canvas * (1.0 - fill) + style.main_ink * 0.5 * fill
    grey = np.clip(np.rint(canvas * 255.0), 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


# --------------------------------------------------------------------------- image edges


def _background_colour(rgb: np.ndarray) -> np.ndarray:
    border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]]).astype(float)
    return np.median(border, axis=0)


def foreground_mask(rgb: np.ndarray, background=None, tolerance: float = 6.0) -> np.ndarray:
    """Pixels that differ from the background colour (the face)."""
    rgb = np.asarray(rgb)
    bg = _background_colour(rgb) if background is None else np.asarray(background, float)
    return np.abs(rgb.astype(float) - bg).max(axis=2) > tolerance


def image_feature_lines(rgb: np.ndarray, *, background=None, sigma: float = 2.0):
    """Path images from a rendered face: (silhouette, Canny edges inside the face), floats in [0, 1]."""
    from skimage.feature import canny

    rgb = np.asarray(rgb)
    fg = foreground_mask(rgb, background)
    grey = rgb.astype(float).mean(axis=2) / 255.0
    edges = canny(grey, sigma=sigma * rgb.shape[0] / REFERENCE_SIZE, low_threshold=0.04,
                  high_threshold=0.10, mask=ndimage.binary_erosion(fg, iterations=3))
    outline = fg & ~ndimage.binary_erosion(fg)
    return outline.astype(float), edges.astype(float)


def opening_masks(foreground: np.ndarray) -> list:
    """Holes of the face's coverage (eye openings, an open mouth), largest first."""
    holes = ndimage.binary_fill_holes(foreground) & ~foreground
    labels, n = ndimage.label(holes)
    sizes = ndimage.sum(holes, labels, range(1, n + 1))
    order = np.argsort(-sizes)
    return [labels == (k + 1) for k in order if sizes[k] >= 4]


def pupil_mask(opening: np.ndarray, fraction: float = 0.55) -> np.ndarray:
    """A disc (the pupil) at the centre of an eye opening, clipped to the opening."""
    ys, xs = np.nonzero(opening)
    cy, cx = ys.mean(), xs.mean()
    # radius from the opening's height: the iris fills most of it
    r = fraction * 0.5 * (ys.max() - ys.min() + 1)
    yy, xx = np.mgrid[:opening.shape[0], :opening.shape[1]]
    return opening & ((yy - cy) ** 2 + (xx - cx) ** 2 <= r * r)


def _fill_from_openings(openings: list, eyes: list | None, how: str) -> np.ndarray | None:
    if how == "none" or not openings:
        return None
    shape = openings[0].shape
    fill = np.zeros(shape, dtype=bool)
    if how == "openings":
        for o in openings:
            fill |= o
        return fill
    for o in eyes if eyes is not None else _guess_eyes(openings):
        if o.any():
            fill |= pupil_mask(o)
    return fill


def _guess_eyes(openings: list) -> list:
    """Without a mesh: the two highest openings of similar size are the eyes."""
    if len(openings) < 2:
        return []
    tops = sorted(openings[:3], key=lambda o: np.nonzero(o)[0].mean())
    return tops[:2]


def sketch_image(rgb: np.ndarray, *, seed: int, window: float | None = None,
                 style: SketchStyle | None = None, background=None) -> np.ndarray:
    """Sketch of a rendered face image from its edges.

    Parameters
    ----------
    rgb : (H, W, 3) uint8 render (face on a plain background)
    seed : int, seeds the extra stroke locations and the stroke jitter
    window : s in pixels (default: the style's, scaled to the image size)
    style : SketchStyle (768 px reference values, scaled to the image)
    background : RGB of the background (default: the median border colour)
    """
    rgb = _check_rgb(rgb)
    size = rgb.shape[0]
    # small images are sketched at the reference size and reduced (see sketch_mesh)
    draw = max(size, REFERENCE_SIZE) if rgb.shape[0] == rgb.shape[1] else size
    big = _resize(rgb, draw) if draw != size else rgb
    style = (style or SketchStyle()).scaled(draw)
    if window is not None:
        style = style.with_(window=float(window) * draw / size)
    outline, edges = image_feature_lines(big, background=background)
    fg = foreground_mask(big, background)
    fill = _fill_from_openings(opening_masks(fg), None, style.fill)
    out = sketch_from_paths(np.maximum(outline, edges), None, seed=seed, style=style, fill_mask=fill)
    return _resize(out, size) if draw != size else out


def _check_rgb(rgb) -> np.ndarray:
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 16 or arr.shape[1] < 16:
        raise BadInput(f"expected an (H, W, 3) RGB image of at least 16 x 16 px, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        arr = np.clip(np.rint(arr * 255.0 if arr.max() <= 1.0 else arr), 0, 255).astype(np.uint8)
    return arr[..., :3]


# --------------------------------------------------------------------------- mesh lines


@dataclass(frozen=True)
class Camera:
    """The pinhole camera of :class:`stimuli.render.Renderer` for one framing."""

    centre: np.ndarray
    rotation: np.ndarray
    distance: float
    focal: float          # pixels
    size: int

    @classmethod
    def of(cls, framing, yaw: float, size: int) -> "Camera":
        from stimuli.render import FIELD_OF_VIEW_DEG, yaw_matrix

        focal = 0.5 * size / np.tan(np.radians(FIELD_OF_VIEW_DEG) / 2.0)
        return cls(np.asarray(framing.centre, float), yaw_matrix(yaw), float(framing.camera_distance()),
                   float(focal), int(size))

    def to_camera(self, vertices: np.ndarray) -> np.ndarray:
        return (np.asarray(vertices, float) - self.centre) @ self.rotation.T

    def project(self, vertices: np.ndarray) -> tuple:
        """Pixel x (column), y (row) with pixel centres at integers, and depth along the view."""
        p = self.to_camera(vertices)
        depth = self.distance - p[:, 2]
        x = 0.5 * self.size + self.focal * p[:, 0] / depth - 0.5
        y = 0.5 * self.size - self.focal * p[:, 1] / depth - 0.5
        return x, y, depth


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


def _vertex_normals(v: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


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
    """Rasterise 3D segments (s, 2, 3 in camera coordinates) where they are visible:
    no surface nearer than the point's depth minus ``slack`` at its pixel."""
    if not len(segments):
        return
    a, b = segments[:, 0], segments[:, 1]

    def proj(p):
        depth = camera.distance - p[:, 2]
        return (0.5 * camera.size + camera.focal * p[:, 0] / depth - 0.5,
                0.5 * camera.size - camera.focal * p[:, 1] / depth - 0.5, depth)

    ax, ay, _ = proj(a)
    bx, by, _ = proj(b)
    steps = np.maximum(np.ceil(np.hypot(bx - ax, by - ay) / 0.5).astype(int), 1)
    seg = np.repeat(np.arange(len(a)), steps + 1)
    s = (np.arange(len(seg)) - np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)) / np.repeat(steps, steps + 1)
    pts = a[seg] + s[:, None] * (b[seg] - a[seg])
    x, y, depth = proj(pts)
    size = camera.size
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
    from stimuli.render import STUDY_YAW_DEG, Framing

    v = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise BadInput(f"vertices must be a finite (n, 3) array, got shape {v.shape}")
    yaw = STUDY_YAW_DEG if yaw is None else float(yaw)
    framing = framing or Framing.of(v, yaw=yaw)
    camera = Camera.of(framing, yaw, size)
    cam = camera.to_camera(v)
    x, y, depth = camera.project(v)
    zb = zbuffer(x, y, depth, faces, size)
    tolerance = DEPTH_TOLERANCE * camera.distance
    path = np.zeros((size, size))

    uniq, counts, f1, f2 = _edges(faces)
    boundary = uniq[counts == 1]
    fn = np.cross(cam[faces[:, 1]] - cam[faces[:, 0]], cam[faces[:, 2]] - cam[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    interior = counts == 2
    cosang = np.einsum("ij,ij->i", fn[f1[interior]], fn[f2[interior]])
    creases = uniq[interior][cosang < np.cos(np.radians(crease_deg))]
    normals = _vertex_normals(cam, faces)
    segments = [cam[boundary], cam[creases].reshape(-1, 2, 3),
                contour_segments(cam, faces, normals, camera.distance)]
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
    from stimuli.render import STUDY_YAW_DEG, Framing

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
            _, edges = image_feature_lines(_resize(_check_rgb(shaded), draw))
            # edges already drawn as main lines are not repeated in grey
            edges = edges * (ndimage.maximum_filter(lines.main, size=5) < PATH_THRESHOLD)
            extra = edges * lines.coverage
    fill = _fill_from_openings(lines.openings, lines.eyes or None, style.fill)
    return _resize(sketch_from_paths(lines.main, extra, seed=seed, style=scaled, fill_mask=fill), int(size))


def _resize(rgb: np.ndarray, size: int) -> np.ndarray:
    """Square RGB image resized to ``size`` (Lanczos), unchanged if it already has that size."""
    if rgb.shape[0] == size and rgb.shape[1] == size:
        return rgb
    from PIL import Image

    return np.asarray(Image.fromarray(rgb).resize((size, size), Image.LANCZOS))


def render_sketch(renderer, vertices, faces, *, seed: int, yaw: float | None = None, framing=None,
                  style: SketchStyle | None = None, reference=None) -> np.ndarray:
    """The ``sketch`` render style for the stimulus build: same view and size as
    ``renderer.render(vertices, faces, yaw=yaw, framing=framing)``, drawn as strokes."""
    return sketch_mesh(vertices, faces, seed=seed, yaw=yaw if yaw is not None else renderer.settings.yaw,
                       framing=framing, style=style, renderer=renderer, reference=reference)
