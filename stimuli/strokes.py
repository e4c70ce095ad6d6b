"""Moment-based strokes in 2D: the ``sketch`` style's drawing (Obaid, Mukundan and
Billinghurst 2010, section VI).

A sketch is drawn from a *rendering path*, an image of feature lines: the 3D
feature lines of a mesh (:mod:`stimuli.feature_lines`) or the edges of a
rendered image (:func:`image_feature_lines`: Canny on the luminance plus the
silhouette, drawn by :func:`sketch_image`).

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

import numpy as np
from scipy import ndimage

from caristudy_common.errors import BadInput

REFERENCE_SIZE = 768           # image size the pixel defaults below are tuned for
DEFAULT_WINDOW = 8             # s at REFERENCE_SIZE
PATH_THRESHOLD = 0.2           # path intensity that counts as "on the path"
MIN_STROKE_MASS = 1.5          # windows with less path mass get no stroke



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


def fill_from_openings(openings: list, eyes: list | None, how: str) -> np.ndarray | None:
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
    rgb = check_rgb(rgb)
    size = rgb.shape[0]
    # small images are sketched at the reference size and reduced (as in feature_lines.sketch_mesh)
    draw = max(size, REFERENCE_SIZE) if rgb.shape[0] == rgb.shape[1] else size
    big = resize_square(rgb, draw) if draw != size else rgb
    style = (style or SketchStyle()).scaled(draw)
    if window is not None:
        style = style.with_(window=float(window) * draw / size)
    outline, edges = image_feature_lines(big, background=background)
    fg = foreground_mask(big, background)
    fill = fill_from_openings(opening_masks(fg), None, style.fill)
    out = sketch_from_paths(np.maximum(outline, edges), None, seed=seed, style=style, fill_mask=fill)
    return resize_square(out, size) if draw != size else out


def check_rgb(rgb) -> np.ndarray:
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 16 or arr.shape[1] < 16:
        raise BadInput(f"expected an (H, W, 3) RGB image of at least 16 x 16 px, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        arr = np.clip(np.rint(arr * 255.0 if arr.max() <= 1.0 else arr), 0, 255).astype(np.uint8)
    return arr[..., :3]


def resize_square(rgb: np.ndarray, size: int) -> np.ndarray:
    """Square RGB image resized to ``size`` (Lanczos), unchanged if it already has that size."""
    if rgb.shape[0] == size and rgb.shape[1] == size:
        return rgb
    from PIL import Image

    return np.asarray(Image.fromarray(rgb).resize((size, size), Image.LANCZOS))
