"""Eyeballs behind a facial mask's eye openings (an option beyond the paper).

The paper shows facial masks without eyes and names that as one reason the
task was hard; these eyeballs are the remedy, off in the paper's setting.

Where an eyeball sits comes from MakeHuman's helper eye geometry in anny's
base mesh (the ``helper-l-eye`` / ``helper-r-eye`` groups, separate from the
skin): a sphere fitted to each helper (centre and mean radius), expressed in
the frame of the base mesh's eye opening on the facial mask (centroid, the
opening's principal axes, and its RMS radius as the unit).  On any mask with
two eye openings (an identity or any caricature of it, in any topology) the
eyeball is placed in that mask's own opening frame, so it follows the eye
region and a bigger opening gets a proportionally bigger eyeball.

The eyeball is drawn as a dense sphere whose poles lie on the opening's
forward axis (the gaze), coloured per vertex: sclera, iris with a dark
limbal ring, pupil.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from generators.faces import anny_data, face_model

SCLERA_RGB = (0.88, 0.86, 0.83)     # sRGB; a pure white would glow under the key light
PUPIL_RGB = (0.03, 0.03, 0.03)
IRIS_RADIUS_RAD = 0.42               # angular radius of the iris about the gaze (~6 mm on the 15 mm helper ball)
PUPIL_RADIUS_RAD = 0.20
LIMBUS_WIDTH_RAD = 0.06
# iris colours (sRGB): dark brown for African and Asian proportions; the seed
# picks among these for the Caucasian proportion
DARK_IRIS = (0.20, 0.11, 0.05)
LIGHT_IRISES = ((0.30, 0.42, 0.55), (0.33, 0.40, 0.25), (0.42, 0.30, 0.15), (0.22, 0.13, 0.06))
SPHERE_RINGS, SPHERE_SEGMENTS = 48, 48


@dataclass(frozen=True)
class EyeballPlacement:
    """An eyeball relative to its eye opening's frame.

    centre : (3,) in opening units (the frame's axes; 1 = the opening's RMS radius)
    radius : float, in opening units
    """

    centre: np.ndarray
    radius: float


def opening_frame(points: np.ndarray):
    """Centroid (3,), axes (3, 3) rows = width, height, forward, and scale of an eye opening loop."""
    c = points.mean(axis=0)
    d = points - c
    _, _, vt = np.linalg.svd(d, full_matrices=False)
    axes = vt.copy()
    if axes[0, 0] < 0:
        axes[0] *= -1
    if axes[1, 1] < 0:
        axes[1] *= -1
    axes[2] = np.cross(axes[0], axes[1])
    if axes[2, 2] < 0:   # keep the frame right-handed and looking forward (+z)
        axes[2] *= -1
        axes[0] *= -1
    scale = float(np.sqrt((d ** 2).sum(axis=1).mean()))
    return c, axes, scale


@lru_cache(maxsize=1)
def template_placements() -> tuple:
    """(left, right) :class:`EyeballPlacement` measured on anny's base mesh and the built-in mask."""
    from generators.faces.albedo import openings

    base = anny_data.load_base_mesh()
    model = face_model.load_face_model()
    mask = model.fine(model.template)
    _, eyes, _ = openings(model.faces, mask)
    out = []
    for group, loop in zip(anny_data.EYE_HELPERS, eyes):   # openings() gives the +x (left) eye first
        ball = face_model.DM_TO_M * base.vertices[np.unique(base.helpers[group])]
        centre = ball.mean(axis=0)
        radius = float(np.linalg.norm(ball - centre, axis=1).mean())
        c, axes, scale = opening_frame(mask[loop])
        out.append(EyeballPlacement(axes @ (centre - c) / scale, radius / scale))
    return tuple(out)


@lru_cache(maxsize=1)
def _unit_sphere():
    """Vertices (v, 3) with poles on +z (front) and -z, triangles, polar angle of each vertex."""
    # rings denser towards the front pole, where the iris and pupil edges are
    s = np.linspace(0.0, 1.0, SPHERE_RINGS + 1)[1:-1]
    theta = np.pi * s ** 1.6
    phi = np.linspace(0, 2 * np.pi, SPHERE_SEGMENTS, endpoint=False)
    ring = np.stack([np.outer(np.sin(theta), np.cos(phi)), np.outer(np.sin(theta), np.sin(phi)),
                     np.outer(np.cos(theta), np.ones_like(phi))], axis=-1).reshape(-1, 3)
    verts = np.vstack([[0, 0, 1.0], ring, [0, 0, -1.0]])
    n_r, n_s = len(theta), SPHERE_SEGMENTS
    idx = 1 + np.arange(n_r * n_s).reshape(n_r, n_s)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.column_stack([np.zeros(n_s, int), idx[0], nxt[0]])]
    for r in range(n_r - 1):
        a, b, c, d = idx[r], nxt[r], idx[r + 1], nxt[r + 1]
        faces += [np.column_stack([a, c, b]), np.column_stack([b, c, d])]
    last = len(verts) - 1
    faces.append(np.column_stack([np.full(n_s, last), nxt[-1], idx[-1]]))
    polar = np.concatenate([[0.0], np.repeat(theta, n_s), [np.pi]])
    return verts, np.vstack(faces).astype(np.int64), polar


def iris_color(race, seed: int) -> tuple:
    """sRGB iris colour of an ethnic mix (proportions of ``face_model.RACES``) and a seed."""
    w = np.asarray(race, float) / np.sum(race)
    light = np.asarray(LIGHT_IRISES[int(np.random.default_rng([seed, 23]).integers(len(LIGHT_IRISES)))])
    caucasian = w[face_model.RACES.index("caucasian")]
    return tuple(float(c) for c in (1 - caucasian) * np.asarray(DARK_IRIS) + caucasian * light)


def eyeball_colors(polar: np.ndarray, iris=DARK_IRIS) -> np.ndarray:
    """(v, 3) sRGB colours of an eyeball's vertices from their angle to the gaze."""
    def step(edge, x, width=0.02):
        return np.clip((x - edge) / width + 0.5, 0.0, 1.0)

    iris = np.asarray(iris, float)
    limbus = iris * 0.45
    # iris lighter towards the pupil, darker at the limbus
    t = np.clip((polar - PUPIL_RADIUS_RAD) / (IRIS_RADIUS_RAD - PUPIL_RADIUS_RAD), 0, 1)
    inner = iris * (1.15 - 0.3 * t[:, None])
    inner = np.where((polar > IRIS_RADIUS_RAD - LIMBUS_WIDTH_RAD)[:, None], limbus, inner)
    out = np.where((polar < PUPIL_RADIUS_RAD)[:, None], np.asarray(PUPIL_RGB), inner)
    w = step(IRIS_RADIUS_RAD, polar)[:, None]
    return np.clip(out * (1 - w) + np.asarray(SCLERA_RGB) * w, 0, 1)


def eyeballs(vertices: np.ndarray, faces: np.ndarray, iris=DARK_IRIS):
    """Both eyeballs of a facial mask, placed in its eye openings.

    Parameters
    ----------
    vertices : (n, 3) float, the mask (metres, +y up, facing +z)
    faces : (f, 3) int, its triangles (needs two eye openings and a mouth opening)
    iris : sRGB iris colour

    Returns
    -------
    vertices : (e, 3) float64, faces : (g, 3) int64, colors : (e, 3) float64 sRGB
    """
    from generators.faces.albedo import openings

    vertices = np.asarray(vertices, float)
    _, eyes, _ = openings(np.asarray(faces), vertices)
    unit, tris, polar = _unit_sphere()
    colors = eyeball_colors(polar, iris)
    frames = [opening_frame(vertices[loop]) for loop in eyes]
    # both eyes look the same way: the mean of the openings' forward axes
    gaze = frames[0][1][2] + frames[1][1][2]
    gaze /= np.linalg.norm(gaze)
    out_v, out_f, out_c = [], [], []
    for placement, (c, axes, scale) in zip(template_placements(), frames):
        centre = c + scale * (placement.centre @ axes)
        x = axes[0] - gaze * (axes[0] @ gaze)
        x /= np.linalg.norm(x)
        look = np.vstack([x, np.cross(gaze, x), gaze])   # the sphere's front pole on the gaze
        out_f.append(tris + sum(len(v) for v in out_v))
        out_v.append(centre + scale * placement.radius * (unit @ look))
        out_c.append(colors)
    return np.vstack(out_v), np.vstack(out_f), np.vstack(out_c)
