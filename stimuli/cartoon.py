"""Cartoonization (paper section 3): texture blurring and contrast enhancement.

The paper blurs the face texture (Zell et al. 2015: a blurred albedo raises
appeal and lowers eeriness) and raises the contrast so that the result looks
less realistic and more graphic; it applies both to every image of the study.

- Meshes with vertex colours or a texture get their albedo blurred: a
  Gaussian of standard deviation ``blur`` x the face's bounding-box diagonal,
  as diffusion over the mesh graph for vertex colours and as an image blur of
  the texture (converted with the mesh's texel density).
- Every image gets an S-shaped contrast curve on the shaded face (never on the
  background).  The built-in faces are textured (``generators.faces.albedo``),
  so both steps apply to them; with ``albedo = "flat"`` (one skin colour) only
  the contrast step does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from caristudy_common.errors import BadInput

DEFAULT_BLUR = 0.012      # albedo blur sigma, fraction of the face's bounding-box diagonal
DEFAULT_CONTRAST = 0.8    # contrast strength: slope of the tone curve at the pivot minus 1 (0 = off)
CONTRAST_PIVOT = None     # grey level the curve turns around; None = the face's mean luminance
LUMA = (0.2126, 0.7152, 0.0722)  # Rec. 709 weights
LUMA_8BIT = (54, 183, 19)        # the same in 1/256 (they sum to 256)
MAX_BLUR = 0.2
MAX_CONTRAST = 5.0
DIFFUSION_STEP = 0.5      # weight of the neighbours' mean in one smoothing round
MAX_DIFFUSION_ROUNDS = 2000


@dataclass(frozen=True)
class Cartoon:
    """Cartoonization strengths.

    blur : float, albedo blur sigma as a fraction of the bounding-box diagonal (0 = none)
    contrast : float, strength of the S-shaped tone curve on the face (0 = none)
    """

    blur: float = DEFAULT_BLUR
    contrast: float = DEFAULT_CONTRAST

    def __post_init__(self):
        for name, top in (("blur", MAX_BLUR), ("contrast", MAX_CONTRAST)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= top:
                raise BadInput(f"cartoon {name} must be a number in [0, {top}], got {value!r}")
            object.__setattr__(self, name, float(value))

    @classmethod
    def off(cls) -> "Cartoon":
        return cls(blur=0.0, contrast=0.0)

    @property
    def enabled(self) -> bool:
        return self.blur > 0 or self.contrast > 0


def enhance_contrast(rgb: np.ndarray, strength: float, pivot: float | None = CONTRAST_PIVOT,
                     weight: np.ndarray | None = None) -> np.ndarray:
    """S-shaped contrast curve on the luminance of sRGB values in [0, 1].

    The curve is two power arcs, ``p (x / p)**k`` below the pivot ``p`` and
    ``1 - (1 - p) ((1 - x) / (1 - p))**k`` above it, with ``k = 1 + strength``:
    it keeps 0, the pivot and 1 where they are, has slope ``k`` at the pivot,
    darkens the shadows and lightens the highlights.  It acts on luminance and
    scales the three channels alike, so hues stay as they were.

    Parameters
    ----------
    rgb : (..., 3) float array
    strength : float, 0 returns the input
    pivot : float or None; None = the (``weight``-weighted) mean luminance, so
        that the face keeps its overall brightness
    weight : optional (..., 1) coverage of each pixel (for the mean)
    """
    if strength <= 0:
        return rgb
    lum = rgb @ np.asarray(LUMA, dtype=rgb.dtype)
    if pivot is None:
        w = np.ones_like(lum) if weight is None else weight[..., 0]
        pivot = float((lum * w).sum() / max(float(w.sum()), 1e-9))
    pivot = min(max(pivot, 0.05), 0.95)
    k = 1.0 + strength
    x = np.clip(lum, 0.0, 1.0)
    low = x <= pivot
    curved = np.empty_like(x)
    curved[low] = pivot * (x[low] / pivot) ** k
    curved[~low] = 1.0 - (1.0 - pivot) * ((1.0 - x[~low]) / (1.0 - pivot)) ** k
    ratio = np.divide(curved, lum, out=np.ones_like(lum), where=lum > 1e-6)
    return np.clip(rgb * ratio[..., None], 0.0, 1.0).astype(rgb.dtype, copy=False)


def contrast_lut(rgb8: np.ndarray, strength: float, weight: np.ndarray | None = None) -> np.ndarray:
    """:func:`enhance_contrast` of (m, 3) uint8 colours through a 256-entry table.

    Same curve, pivot (the weighted mean luminance) and hue-keeping scaling,
    with luminance quantised to 8 bits; returns float32 values in [0, 255].
    """
    lum8 = (rgb8.astype(np.uint16) @ np.asarray(LUMA_8BIT, np.uint16) + 128) >> 8
    w = np.ones(len(rgb8), np.float32) if weight is None else np.asarray(weight, np.float32).ravel()
    pivot = float((lum8 * w).sum() / max(float(w.sum()), 1e-9)) / 255.0
    grey = np.arange(256, dtype=np.float64) / 255.0
    toned = enhance_contrast(np.repeat(grey[:, None], 3, axis=1), strength, pivot=pivot)[:, 0]
    ratio = np.divide(toned, grey, out=np.ones_like(grey), where=grey > 0).astype(np.float32)
    return rgb8 * ratio[lum8][:, None]


def blur_vertex_colors(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                       blur: float) -> np.ndarray:
    """Gaussian-like blur of per-vertex colours by diffusion over the mesh edges.

    One round moves each colour ``DIFFUSION_STEP`` of the way to its
    neighbours' mean, which adds about ``DIFFUSION_STEP * h**2 / 2`` of
    variance per axis (h = mean edge length); the number of rounds follows
    from the wanted sigma.
    """
    colors = np.asarray(colors, dtype=np.float64)
    if blur <= 0:
        return colors
    import scipy.sparse as sp

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = len(vertices)
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    degree = np.asarray(adj.sum(axis=1)).ravel()
    mean_of_neighbours = sp.diags(1.0 / np.maximum(degree, 1)) @ adj
    h = float(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1).mean())
    sigma = blur * _diagonal(vertices)
    rounds = min(MAX_DIFFUSION_ROUNDS, max(1, int(round(2.0 * sigma**2 / (DIFFUSION_STEP * h**2)))))
    out = colors.copy()
    for _ in range(rounds):
        out = (1.0 - DIFFUSION_STEP) * out + DIFFUSION_STEP * (mean_of_neighbours @ out)
    return out


def blur_texture(texture: np.ndarray, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                 blur: float) -> np.ndarray:
    """Gaussian blur of a texture image by ``blur`` x the face diagonal, in texels.

    The texel density (texels per unit length on the surface) is the median
    over triangles of sqrt(texel area / surface area).
    """
    from PIL import Image, ImageFilter

    texture = np.asarray(texture)
    if texture.dtype.kind == "f":
        texture = np.clip(np.rint(texture * 255), 0, 255).astype(np.uint8)
    if blur <= 0:
        return texture
    h, w = texture.shape[:2]
    tri = vertices[faces]
    area3d = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    t = uv[faces] * np.array([w, h])
    d1, d2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    area_uv = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    ok = area3d > 0
    if not ok.any():
        return texture
    density = float(np.median(np.sqrt(area_uv[ok] / area3d[ok])))
    radius = blur * _diagonal(vertices) * density
    image = Image.fromarray(texture[..., :3])
    return np.asarray(image.filter(ImageFilter.GaussianBlur(radius)))


def _diagonal(vertices: np.ndarray) -> float:
    return float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
