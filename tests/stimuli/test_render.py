"""Rendering: pixels of real renders of the built-in faces."""
from __future__ import annotations

import os

import numpy as np
import pytest

from caristudy_common.errors import BadInput
from stimuli.cartoon import Cartoon, blur_vertex_colors, enhance_contrast
from stimuli.render import BACKGROUND_RGB, Framing, Renderer, RenderSettings

from .conftest import SIZE

BG = np.array([round(c * 255) for c in BACKGROUND_RGB])
LUMA = np.array([0.2126, 0.7152, 0.0722])


def face_mask(img):
    return np.abs(img.astype(int) - BG).sum(axis=2) > 6


def bbox(mask):
    ys, xs = np.nonzero(mask)
    return xs.min(), xs.max(), ys.min(), ys.max()


def nose_tip(v):
    """The most forward vertex of the central strip (|x| small): the nose tip."""
    centred = v - v.mean(axis=0)
    central = np.abs(centred[:, 0]) < 0.01
    return np.flatnonzero(central)[np.argmax(centred[central, 2])]


def test_face_is_centred_inside_the_frame_and_lit(renderer, faces):
    _, vertices, triangles = faces
    img = renderer.render(vertices[0], triangles)
    assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
    mask = face_mask(img)
    x0, x1, y0, y1 = bbox(mask)
    # fully inside: a background border all around
    assert x0 > 0 and y0 > 0 and x1 < SIZE - 1 and y1 < SIZE - 1
    # the silhouette fills most of the frame and is centred within 3 % of the size
    assert (y1 - y0) > 0.75 * SIZE
    assert abs((x0 + x1) / 2 - SIZE / 2) < 0.03 * SIZE
    assert abs((y0 + y1) / 2 - SIZE / 2) < 0.03 * SIZE
    lum = img[mask] @ LUMA
    assert 80 < lum.mean() < 230, "lit: neither black nor blown out"
    assert lum.std() > 12, "shaded: not a flat silhouette"
    assert np.percentile(lum, 2) < lum.mean() - 40, "the shading has real shadows"


@pytest.mark.parametrize("yaw, side", [(30.0, 1), (-30.0, -1), (0.0, 0)])
def test_nose_tip_projects_to_the_expected_side(renderer, faces, yaw, side):
    _, vertices, triangles = faces
    v = vertices[1]
    tip = v[nose_tip(v)]
    colours = np.tile([0.85, 0.75, 0.65], (len(v), 1))
    colours[np.linalg.norm(v - tip, axis=1) < 0.008] = [0.0, 0.2, 1.0]  # a blue nose tip
    framing = Framing.of(v, yaw=yaw)
    img = renderer.render(v, triangles, yaw=yaw, framing=framing, vertex_colors=colours,
                          cartoon=Cartoon.off())
    mask = face_mask(img)
    blue = (img[..., 2].astype(int) - img[..., 0] > 60) & mask
    assert blue.sum() > 3
    x0, x1, _, _ = bbox(mask)
    offset = (np.nonzero(blue)[1].mean() - (x0 + x1) / 2) / (x1 - x0)
    if side == 0:
        assert abs(offset) < 0.06
    else:  # +30 degrees: the nose points to the viewer's right, as in the paper's figures
        assert side * offset > 0.12


def test_identical_settings_give_identical_images(renderer, faces):
    _, vertices, triangles = faces
    a = renderer.render(vertices[2], triangles)
    b = renderer.render(vertices[2], triangles)
    with Renderer(SIZE) as other:
        c = other.render(vertices[2], triangles)
    assert np.array_equal(a, b) and np.array_equal(a, c)
    d = renderer.render(vertices[2], triangles, yaw=20.0)
    assert not np.array_equal(a, d)


def test_cartoonization_raises_contrast_and_keeps_the_background(renderer, faces):
    _, vertices, triangles = faces
    framing = Framing.of(vertices[0], yaw=30.0)
    plain = renderer.render(vertices[0], triangles, framing=framing, cartoon=Cartoon.off())
    toon = renderer.render(vertices[0], triangles, framing=framing, cartoon=Cartoon(contrast=1.0))
    mask = face_mask(plain)
    lum_plain, lum_toon = plain[mask] @ LUMA, toon[mask] @ LUMA
    assert lum_toon.std() > 1.2 * lum_plain.std()
    assert abs(lum_toon.mean() - lum_plain.mean()) < 10, "the tone curve turns about the mean"
    # darks darker, lights lighter
    assert np.percentile(lum_toon, 5) < np.percentile(lum_plain, 5) - 3
    assert np.percentile(lum_toon, 95) > np.percentile(lum_plain, 95)
    assert np.array_equal(plain[~mask], toon[~mask]), "the background is left alone"


def test_contrast_curve_properties():
    x = np.linspace(0, 1, 11)[:, None].repeat(3, axis=1)
    y = enhance_contrast(x, 1.0, pivot=0.5)
    assert y[0, 0] == 0 and abs(y[-1, 0] - 1) < 1e-12 and abs(y[5, 0] - 0.5) < 1e-12
    assert np.all(np.diff(y[:, 0]) >= 0), "monotone"
    assert np.all(y[1:5, 0] < x[1:5, 0]) and np.all(y[6:10, 0] > x[6:10, 0])
    assert np.array_equal(enhance_contrast(x, 0.0), x)


def test_albedo_blur_of_vertex_colours(renderer, faces):
    _, vertices, triangles = faces
    v = vertices[0]
    rng = np.random.default_rng(0)
    noisy = np.clip(0.7 + 0.25 * rng.standard_normal((len(v), 3)), 0, 1)
    blurred = blur_vertex_colors(v, triangles, noisy, 0.012)
    assert blurred.std(axis=0).max() < 0.5 * noisy.std(axis=0).min()
    assert np.allclose(blurred.mean(axis=0), noisy.mean(axis=0), atol=0.02)
    framing = Framing.of(v, yaw=30.0)
    sharp = renderer.render(v, triangles, framing=framing, vertex_colors=noisy,
                            cartoon=Cartoon(blur=0.0, contrast=0.0))
    soft = renderer.render(v, triangles, framing=framing, vertex_colors=noisy,
                           cartoon=Cartoon(blur=0.012, contrast=0.0))
    mask = face_mask(sharp) & face_mask(soft)
    inner = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1]

    def roughness(img):
        lum = img.astype(float) @ LUMA
        return np.abs(lum[2:, 1:-1] - 2 * lum[1:-1, 1:-1] + lum[:-2, 1:-1])[inner].mean()

    assert roughness(soft) < 0.6 * roughness(sharp)


def test_group_framing_keeps_a_grown_caricature_in_frame(renderer, faces):
    _, vertices, triangles = faces
    v = vertices[0]
    grown = v.mean(axis=0) + 1.35 * (v - v.mean(axis=0))
    framing = Framing.of(v, grown, yaw=30.0)
    small = face_mask(renderer.render(v, triangles, framing=framing))
    big = face_mask(renderer.render(grown, triangles, framing=framing))
    for mask in (small, big):
        x0, x1, y0, y1 = bbox(mask)
        assert x0 > 0 and y0 > 0 and x1 < SIZE - 1 and y1 < SIZE - 1
    assert big.sum() > 1.5 * small.sum(), "one scale for the group: the grown face looks bigger"
    alone = face_mask(renderer.render(v, triangles))
    assert alone.sum() > 1.3 * small.sum()


def test_turntable_framing_fits_every_yaw(renderer, faces):
    _, vertices, triangles = faces
    framing = Framing.of(vertices[0], yaws=np.linspace(-90, 90, 7))
    for yaw in (-90, -45, 0, 45, 90):
        x0, x1, y0, y1 = bbox(face_mask(renderer.render(vertices[0], triangles, yaw=yaw, framing=framing)))
        assert x0 > 0 and y0 > 0 and x1 < SIZE - 1 and y1 < SIZE - 1


def test_supersampling_keeps_the_size_and_smooths_edges(faces):
    _, vertices, triangles = faces
    with Renderer(settings=RenderSettings(size=64, supersample=2)) as r:
        img = r.render(vertices[0], triangles)
    assert img.shape == (64, 64, 3)
    assert face_mask(img).sum() > 0.3 * 64 * 64


@pytest.mark.parametrize("bad", [dict(size=0), dict(size=10_000), dict(supersample=0),
                                 dict(yaw=float("nan")), dict(background=(1, 2, 3))])
def test_bad_render_settings_raise_badinput(bad):
    with pytest.raises(BadInput):
        RenderSettings(**bad)


def test_bad_cartoon_strengths_raise_badinput():
    with pytest.raises(BadInput, match="contrast"):
        Cartoon(contrast=-1)
    with pytest.raises(BadInput, match="blur"):
        Cartoon(blur="a lot")


def test_importing_the_renderer_sets_no_environment_and_the_first_renderer_picks_egl():
    """PYOPENGL_PLATFORM is set where a renderer is created, not as a side effect of an import."""
    import subprocess
    import sys

    code = ("import os, stimuli.render as r\n"
            "before = os.environ.get('PYOPENGL_PLATFORM')\n"
            "with r.Renderer(16):\n"
            "    pass\n"
            "print(before, os.environ.get('PYOPENGL_PLATFORM'))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", "egl"]
