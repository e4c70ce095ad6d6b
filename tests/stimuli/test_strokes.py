"""Moment-based strokes in 2D (stimuli.strokes): moments, windows, painting, image sketches."""
import numpy as np
import pytest
from scipy import ndimage

from caristudy_common.errors import BadInput
from stimuli import strokes
from stimuli.strokes import SketchStyle


def rectangle_image(size, centre, length, width, theta, supersample=16):
    """Antialiased image of a filled rectangle (coverage by supersampling)."""
    n = size * supersample
    c = (np.arange(n) + 0.5) / supersample - 0.5           # sub-pixel centres in pixel coordinates
    yy, xx = np.meshgrid(c, c, indexing="ij")
    dx, dy = xx - centre[0], yy - centre[1]
    along = dx * np.cos(theta) + dy * np.sin(theta)
    across = -dx * np.sin(theta) + dy * np.cos(theta)
    inside = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    return inside.reshape(size, supersample, size, supersample).mean(axis=(1, 3))


@pytest.mark.parametrize("theta", [0.0, 0.6, 1.2, -0.9, np.pi / 2 - 0.05])
def test_moments_recover_a_rectangle(theta):
    img = rectangle_image(96, (47.3, 40.8), 40.0, 9.0, theta)
    shape = strokes.equivalent_rectangle(img)
    assert shape.xc == pytest.approx(47.3, abs=0.04)
    assert shape.yc == pytest.approx(40.8, abs=0.04)
    assert shape.height == pytest.approx(40.0, rel=0.01)
    assert shape.width == pytest.approx(9.0, rel=0.02)
    # orientation is defined modulo pi
    diff = (shape.theta - theta + np.pi / 2) % np.pi - np.pi / 2
    assert abs(diff) < 0.005
    assert shape.mass == pytest.approx(40.0 * 9.0, rel=0.01)


def test_moments_of_a_pixel_block_and_of_nothing():
    img = np.zeros((20, 30))
    img[5:9, 3:23] = 1.0                                  # 20 x 4 pixels
    shape = strokes.equivalent_rectangle(img, origin=(100.0, 200.0))
    assert (shape.xc, shape.yc) == pytest.approx((112.5, 206.5))
    # discrete pixels: variance (n^2 - 1) / 12 per axis
    assert shape.height == pytest.approx(np.sqrt(20**2 - 1))
    assert shape.width == pytest.approx(np.sqrt(4**2 - 1))
    assert shape.theta == pytest.approx(0.0, abs=1e-12)
    assert strokes.equivalent_rectangle(np.zeros((8, 8))) is None


def test_geometric_moments_are_eq_7():
    rng = np.random.default_rng(0)
    img = rng.random((7, 11))
    g = strokes.geometric_moments(img)
    ys, xs = np.mgrid[:7, :11]
    for p in range(3):
        for q in range(3):
            assert g[p, q] == pytest.approx(np.sum(xs**p * ys**q * img))


def line_path(size=96):
    path = np.zeros((size, size))
    t = np.linspace(0, 1, 2000)
    x, y = 10 + 70 * t, 20 + 50 * t                         # a straight line
    path[np.rint(y).astype(int), np.rint(x).astype(int)] = 1.0
    circle = np.linspace(0, 2 * np.pi, 2000)
    path[np.rint(60 + 15 * np.sin(circle)).astype(int), np.rint(30 + 15 * np.cos(circle)).astype(int)] = 1.0
    return path


def test_large_strokes_follow_the_path():
    path = np.zeros((64, 64))
    path[30, 2:62] = 1.0                                    # horizontal line, 60 px
    shapes = strokes.large_strokes(path, 8)
    assert len(shapes) == 8
    for s in shapes:
        assert s.yc == pytest.approx(30.0)
        assert abs(np.sin(s.theta)) < 1e-9
        assert 5.0 <= s.height <= 8.0
    # two separate pieces in one window give two strokes
    path = np.zeros((8, 8))
    path[1, :] = 1.0
    path[6, :] = 1.0
    assert len(strokes.large_strokes(path, 8)) == 2


def test_sketch_is_deterministic_by_seed():
    path = line_path()
    a = strokes.sketch_from_paths(path, seed=3)
    b = strokes.sketch_from_paths(path, seed=3)
    c = strokes.sketch_from_paths(path, seed=4)
    assert a.dtype == np.uint8 and a.shape == (96, 96, 3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_strokes_are_drawn_only_near_the_path():
    path = line_path()
    style = SketchStyle(extra_rate=0.6)
    out = strokes.sketch_from_paths(path, seed=1, style=style)
    dark = out[..., 0] < 250
    distance = ndimage.distance_transform_edt(path <= strokes.PATH_THRESHOLD)
    assert dark.sum() > 300                                  # it drew something
    assert distance[dark].max() <= strokes.stroke_reach(style)
    # and the path itself is inked
    on = path > 0.5
    assert np.mean(out[..., 0][on] < 160) > 0.9
    # an empty path leaves a white canvas
    assert np.all(strokes.sketch_from_paths(np.zeros((32, 32)), seed=0) == 255)


def test_small_strokes_sit_at_their_locations_near_the_path():
    path = line_path()
    rng = np.random.default_rng(5)
    locs = strokes.stroke_locations(path, rng, 0.5, 4.0)
    distance = ndimage.distance_transform_edt(path <= strokes.PATH_THRESHOLD)
    assert len(locs) > 100
    assert distance[np.rint(locs[:, 1]).astype(int), np.rint(locs[:, 0]).astype(int)].max() <= 4.0 + 1.0
    small = strokes.small_strokes(path, locs, 8)
    assert small and all((s.xc, s.yc) in {tuple(p) for p in locs} for s in small)


def test_style_validation():
    with pytest.raises(BadInput, match="window"):
        SketchStyle(window=0)
    with pytest.raises(BadInput, match="fill"):
        SketchStyle(fill="everything")
    with pytest.raises(BadInput, match="unknown sketch option"):
        SketchStyle().with_(colour=3)
    with pytest.raises(BadInput, match="RGB image"):
        strokes.sketch_image(np.zeros((10, 10)), seed=0)
