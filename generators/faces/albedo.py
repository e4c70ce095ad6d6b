"""Per-identity albedo textures of the built-in facial mask, from anny's CC0 data.

No photographic skin texture ships with anny, so the texture is synthesised
in MakeHuman's UV layout (the mask lies inside the head's UV island; its
inner-lip vertices also belong to the mouth island, and the head quads' UVs
are the ones kept), from:

- **skin tone**: MakeHuman's three ethnic diffuse colours (its
  ``EthnicSkinBlender``: African, Asian, Caucasian) mixed by the identity's
  ethnic proportions, as MakeHuman does, then a seeded individual shift (a
  few percent lighter or darker, redder or yellower);
- **structure**: anny's greyscale subsurface map (``textures/sss.png``),
  standardised over the face: where it is bright (lips, nose, cheeks,
  eyelids) the skin is a little redder and lighter, where it is dark (brow
  ridge, creases) a little darker;
- **lips and eyelids**: MakeHuman's region masks (``mpfb_lips.jpg``,
  ``mpfb_eyelids.jpg``) tint the skin towards a lip and a lid colour;
- **brows**: there is no brow mask, so a brow band is drawn on the
  identity's own mesh above each eye opening (an arch measured in eye widths,
  thick at the nose, tapering outwards) and rasterised into UV space, in a
  hair colour from the ethnic mix and the seed;
- **beard shadow**: male identities (gender > 0.5) get a faint grey-blue
  darkening below the nose and along the jaw, in proportion to the gender value;
- **subtle variation**: seeded smooth noise (two scales, a few percent in
  lightness and redness).

Everything is in sRGB.  The texture covers the mask's UV bounding box (with
a margin), so its texture coordinates are the mask's UVs rescaled to [0, 1]
(OBJ convention: v up, image row 0 at the top).  The mask is Loop-subdivided,
and its UVs go through the same subdivision matrix as its vertices.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from caristudy_common.cache import disk_cached_arrays
from caristudy_common.paths import cache_dir
from generators.faces import anny_data, face_model

ALBEDO_VERSION = "1"         # bump when the derivation of the cached maps changes
TEXTURE_SIZE = 512           # texels per side of a texture (the mask is ~440 texels wide in anny's 2048 maps)
UV_MARGIN = 0.004            # UV units of padding around the mask's UV box
# MakeHuman's ethnic diffuse colours (sRGB), mixed by the ethnic proportions
SKIN_COLORS = {"african": (0.207, 0.113, 0.066), "asian": (0.721, 0.568, 0.431),
               "caucasian": (0.843, 0.639, 0.517)}
# brow hair: (darkest, lightest) per ethnic group; the seed picks a point in between
HAIR_COLORS = {"african": ((0.05, 0.035, 0.03), (0.10, 0.07, 0.05)),
               "asian": ((0.06, 0.045, 0.035), (0.13, 0.09, 0.06)),
               "caucasian": ((0.12, 0.08, 0.05), (0.45, 0.33, 0.21))}
LIP_TINT = (0.80, 0.52, 0.52)      # multiplies the skin at full lip mask
LIP_STRENGTH = 0.85
EYELID_TINT = (0.86, 0.74, 0.72)
EYELID_STRENGTH = 0.3
BROW_DENSITY = (0.75, 0.95)        # seeded opacity of the brow hair
BEARD_TINT = (0.80, 0.83, 0.88)    # darker, bluer skin of a shaved beard
BEARD_STRENGTH = 0.6               # at gender 1
SSS_LIGHTNESS = 0.045              # lightness change per standard deviation of the sss map
SSS_REDNESS = 0.03                 # extra red (and less blue) per standard deviation
SSS_CLIP = 2.5                     # standard deviations
NOISE_SCALES_TEXELS = (10.0, 40.0)
NOISE_LIGHTNESS = 0.025
NOISE_REDNESS = 0.02
INDIVIDUAL_LIGHTNESS_SD = 0.06    # people of one ethnic mix differ in tone too (seeded, per identity)
INDIVIDUAL_REDNESS_SD = 0.03
NOISE_COARSENING = 2.5             # noise is drawn on a grid this many times finer than its sigma
# brow band, in units of the eye opening's width (measured from its centre)
BROW_MEDIAL, BROW_LATERAL = 0.55, 0.65    # how far it reaches towards the nose / the temple
BROW_HEIGHT = 0.62                        # centre line above the eye's centre
BROW_ARCH = (0.08, 0.16)                  # seeded rise of the arch
BROW_HALF_THICKNESS = (0.22, 0.10)        # at the nose end, at the temple end
# beard region, in units of the eye-to-mouth height
BEARD_TOP = 0.30            # above the mouth centre, under the nose
BEARD_SIDE_RISE = 0.35      # how much higher it reaches at the sides of the face
BEARD_EDGE = 0.10


@dataclass(frozen=True)
class AlbedoMaps:
    """What every texture of the built-in topology shares (cached on disk).

    uv : (n, 2) float64, texture coordinates of the fine mask in [0, 1]
    raster : (T*T, n) sparse matrix, per-vertex values -> texels (linear in UV)
    lips, eyelids, sss : (T, T) float32 maps (masks in [0, 1]; sss standardised)
    """

    uv: np.ndarray
    raster: sp.csr_matrix
    lips: np.ndarray
    eyelids: np.ndarray
    sss: np.ndarray


def _cache_file():
    key = hashlib.sha1(f"{anny_data.ANNY_VERSION}-{face_model.MODEL_VERSION}-{ALBEDO_VERSION}-"
                       f"{TEXTURE_SIZE}".encode()).hexdigest()[:10]
    return cache_dir("faces") / f"albedo_maps_{key}.npz"


@lru_cache(maxsize=1)
def albedo_maps() -> AlbedoMaps:
    def build():
        maps = build_albedo_maps()
        r = maps.raster
        return dict(uv=maps.uv, r_val=r.data, r_ind=r.indices, r_ptr=r.indptr,
                    r_shape=np.array(r.shape), lips=maps.lips, eyelids=maps.eyelids, sss=maps.sss)

    d = disk_cached_arrays(_cache_file(), build, compressed=True)
    raster = sp.csr_matrix((d["r_val"], d["r_ind"], d["r_ptr"]), shape=tuple(d["r_shape"]))
    return AlbedoMaps(d["uv"], raster, d["lips"], d["eyelids"], d["sss"])


def coarse_mask_uv(base=None) -> np.ndarray:
    """(k, 2) UVs of the coarse mask's vertices, taken from its own (head) quads."""
    from generators.faces.mask import cut_facial_mask

    base = base or anny_data.load_base_mesh()
    head = anny_data.quad_labels(base) == anny_data.HEAD_LABEL
    cut = cut_facial_mask(base.vertices, base.quads[head])
    first = np.full(len(base.vertices), -1, dtype=np.int64)
    corners_v, corners_t = base.quads[head].ravel(), base.quad_uv_ids[head].ravel()
    first[corners_v[::-1]] = corners_t[::-1]
    uv = base.uv[first[cut.vertex_ids]]
    # a seam inside the mask would make one vertex take two UVs: check there is none
    seen = np.isin(corners_v, cut.vertex_ids)
    if not np.allclose(base.uv[corners_t[seen]], base.uv[first[corners_v[seen]]]):
        raise RuntimeError("the facial mask crosses a UV seam of anny's head island")
    return uv


def build_albedo_maps() -> AlbedoMaps:
    from PIL import Image
    from scipy.spatial import Delaunay

    model = face_model.load_face_model()
    fine_uv = np.asarray(model.subdivision @ coarse_mask_uv())
    lo, hi = fine_uv.min(axis=0) - UV_MARGIN, fine_uv.max(axis=0) + UV_MARGIN
    side = float((hi - lo).max())
    lo = (lo + hi) / 2 - side / 2
    uv = (fine_uv - lo) / side
    t = TEXTURE_SIZE
    # texel centres in the crop's UV (row 0 = top = high v)
    tu, tv = np.meshgrid((np.arange(t) + 0.5) / t, 1.0 - (np.arange(t) + 0.5) / t)
    points = np.column_stack([tu.ravel(), tv.ravel()])
    tri = Delaunay(uv)
    simplex = tri.find_simplex(points)
    inside = simplex >= 0
    trans = tri.transform[simplex[inside]]
    bary2 = np.einsum("ijk,ik->ij", trans[:, :2], points[inside] - trans[:, 2])
    bary = np.column_stack([bary2, 1.0 - bary2.sum(axis=1)])
    rows = np.repeat(np.flatnonzero(inside), 3)
    raster = sp.csr_matrix((bary.ravel(), (rows, tri.simplices[simplex[inside]].ravel())),
                           shape=(t * t, len(uv)))

    tex_dir = anny_data.anny_data_dir() / "mpfb2" / "textures"
    box = None

    def crop(name):
        nonlocal box
        with Image.open(tex_dir / name) as im:
            im = im.convert("L")
            w, h = im.size
            box = (lo[0] * w, (1 - lo[1] - side) * h, (lo[0] + side) * w, (1 - lo[1]) * h)
            return np.asarray(im.resize((t, t), Image.BILINEAR, box=box), np.float32) / 255.0

    lips, eyelids, sss = crop("mpfb_lips.jpg"), crop("mpfb_eyelids.jpg"), crop("sss.png")
    covered = np.asarray(raster.sum(axis=1)).reshape(t, t) > 0.5
    sss = (sss - sss[covered].mean()) / max(float(sss[covered].std()), 1e-6)
    return AlbedoMaps(uv=uv, raster=raster, lips=lips, eyelids=eyelids,
                      sss=np.clip(sss, -SSS_CLIP, SSS_CLIP).astype(np.float32))


def skin_tone(race) -> np.ndarray:
    """(3,) sRGB skin colour of an ethnic mix (proportions of ``face_model.RACES``)."""
    w = np.asarray(race, float)
    return sum(wi * np.asarray(SKIN_COLORS[r]) for wi, r in zip(w / w.sum(), face_model.RACES))


def hair_tone(race, rng: np.random.Generator) -> np.ndarray:
    w = np.asarray(race, float) / np.sum(race)
    t = rng.random()
    return sum(wi * ((1 - t) * np.asarray(HAIR_COLORS[r][0]) + t * np.asarray(HAIR_COLORS[r][1]))
               for wi, r in zip(w, face_model.RACES))


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def openings(faces: np.ndarray, vertices: np.ndarray):
    """(outer contour, [left eye, right eye], mouth) boundary loops of a facial mask (+y up)."""
    loops = _loops_of(hashlib.sha1(np.ascontiguousarray(faces, np.int64).tobytes()).hexdigest(), faces)
    if len(loops) < 4:
        from caristudy_common.errors import BadInput
        raise BadInput(f"the mask has {len(loops) - 1} inner boundary loops; the eyes and the "
                       "mouth need 3 openings")
    inner = sorted(loops[1:4], key=lambda l: vertices[l, 1].mean())
    eyes = sorted(inner[1:], key=lambda l: vertices[l, 0].mean(), reverse=True)
    return loops[0], eyes, inner[0]


_LOOPS: dict = {}


def _loops_of(key: str, faces) -> list:
    """Boundary loops of a topology, largest first (computed once per topology)."""
    if key not in _LOOPS:
        from generators.faces.faceset import boundary_loops

        _LOOPS[key] = sorted(boundary_loops(np.asarray(faces)), key=len, reverse=True)
    return _LOOPS[key]


def brow_weights(vertices: np.ndarray, faces: np.ndarray, *, arch: float = 0.12) -> np.ndarray:
    """(n,) brow band weight in [0, 1] on a facial mask (metres, +y up, +x the face's left)."""
    _, eyes, _ = openings(faces, vertices)
    out = np.zeros(len(vertices))
    for loop in eyes:
        c = vertices[loop].mean(axis=0)
        width = float(np.ptp(vertices[loop, 0]))
        side = np.sign(c[0]) or 1.0
        t = (side * (vertices[:, 0] - c[0]) / width + BROW_MEDIAL) / (BROW_MEDIAL + BROW_LATERAL)
        centre = c[1] + width * (BROW_HEIGHT + arch * np.sin(np.pi * np.clip(t, 0, 1) ** 0.8))
        half = width * (BROW_HALF_THICKNESS[0] + (BROW_HALF_THICKNESS[1] - BROW_HALF_THICKNESS[0])
                        * np.clip(t, 0, 1))
        across = np.exp(-(((vertices[:, 1] - centre) / half) ** 4))
        along = _smoothstep(t / 0.1) * (1 - _smoothstep((t - 0.85) / 0.2))
        front = vertices[:, 2] > c[2] - 0.8 * width   # not the far side of the head
        out = np.maximum(out, across * along * front)
    return out


def beard_weights(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n,) weight of the beard region: below the nose, around the mouth, along the jaw."""
    outer, eyes, mouth = openings(faces, vertices)
    m = vertices[mouth].mean(axis=0)
    eye_y = np.mean([vertices[e, 1].mean() for e in eyes])
    height = eye_y - m[1]
    half_width = float(np.ptp(vertices[outer, 0])) / 2
    side = np.clip(np.abs(vertices[:, 0] - m[0]) / half_width, 0, 1)
    top = m[1] + height * (BEARD_TOP + BEARD_SIDE_RISE * side ** 2)
    return 1.0 - _smoothstep((vertices[:, 1] - top) / (BEARD_EDGE * height) + 0.5)


def _smooth_noise(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """Unit-variance Gaussian-filtered noise; drawn coarse and upsampled (it is smooth anyway)."""
    from scipy.ndimage import gaussian_filter, zoom

    step = max(1, int(sigma // NOISE_COARSENING))
    coarse = gaussian_filter(rng.standard_normal((size // step, size // step)), sigma / step, mode="wrap")
    n = zoom(coarse, step, order=1, mode="grid-wrap")[:size, :size]
    return n / max(float(n.std()), 1e-9)


def identity_texture(vertices: np.ndarray, faces: np.ndarray, race, gender: float,
                     seed: int) -> np.ndarray:
    """(T, T, 3) uint8 sRGB albedo of one identity of the built-in topology.

    Parameters
    ----------
    vertices : (n, 3) float64, the identity's fine mask (metres); brows and beard follow it
    faces : (f, 3) int64, the built-in triangles
    race : proportions of ``face_model.RACES``
    gender : MakeHuman gender value (0 female, 1 male)
    seed : seeds the hair colour, brow shape and the variation
    """
    maps = albedo_maps()
    rng = np.random.default_rng([seed, 17])
    t = TEXTURE_SIZE
    skin = skin_tone(race) * (1 + INDIVIDUAL_LIGHTNESS_SD * rng.standard_normal())
    skin = np.clip(skin * (1 + INDIVIDUAL_REDNESS_SD * rng.standard_normal() * np.array([1.0, -0.3, -0.6])), 0, 1)
    hair = hair_tone(race, rng)
    arch = rng.uniform(*BROW_ARCH)
    density = rng.uniform(*BROW_DENSITY)
    light = SSS_LIGHTNESS * maps.sss + NOISE_LIGHTNESS * (
        0.6 * _smooth_noise(rng, t, NOISE_SCALES_TEXELS[0]) + 0.8 * _smooth_noise(rng, t, NOISE_SCALES_TEXELS[1]))
    red = SSS_REDNESS * maps.sss + NOISE_REDNESS * _smooth_noise(rng, t, NOISE_SCALES_TEXELS[1])
    rgb = skin.astype(np.float32)[None, None, :] * (1.0 + light[..., None]).astype(np.float32)
    rgb = rgb * (1.0 + red[..., None] * np.array([1.0, -0.3, -0.6]))

    def field(values):
        return np.asarray(maps.raster @ values).reshape(t, t)[..., None]

    beard = field(beard_weights(vertices, faces)) * BEARD_STRENGTH * np.clip(2 * gender - 1, 0, 1)
    rgb = rgb * (1 - beard + beard * np.asarray(BEARD_TINT))
    lid = maps.eyelids[..., None] * EYELID_STRENGTH
    rgb = rgb * (1 - lid + lid * np.asarray(EYELID_TINT))
    lip = maps.lips[..., None] * LIP_STRENGTH
    rgb = rgb * (1 - lip + lip * np.asarray(LIP_TINT))
    brow = field(brow_weights(vertices, faces, arch=arch)) * density
    rgb = rgb * (1 - brow) + hair * brow
    return np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)


def mask_uv() -> np.ndarray:
    """(n, 2) texture coordinates of the built-in fine mask for :func:`identity_texture`."""
    return albedo_maps().uv
