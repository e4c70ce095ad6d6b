"""Sketches of meshes: feature lines seen by the study camera, strokes, pupils."""
import numpy as np
import pytest
from scipy import ndimage

from generators.camera import CENTRED
from generators.expressions import express
from generators.faces import load_face_model, study_faces
from stimuli import feature_lines, strokes
from stimuli.render import Framing, render_camera
from stimuli.strokes import SketchStyle

SIZE = 256


@pytest.fixture(scope="module", autouse=True)
def single_threaded_blas():
    """The expression matrices are small (7.6k x 160): one BLAS thread is fastest, and
    several threads thrash on a shared two-core machine."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def face():
    model = load_face_model()
    return study_faces(1)[1][0], model.faces


@pytest.fixture(scope="module")
def framing(face):
    return Framing.of(face[0], yaw=30.0)


def test_mesh_sketch_is_deterministic_and_stays_on_the_feature_lines(face, framing):
    v, f = face
    style = SketchStyle(image_edges=False)
    a = feature_lines.sketch_mesh(v, f, seed=7, framing=framing, size=SIZE, style=style)
    b = feature_lines.sketch_mesh(v, f, seed=7, framing=framing, size=SIZE, style=style)
    c = feature_lines.sketch_mesh(v, f, seed=8, framing=framing, size=SIZE, style=style)
    assert a.shape == (SIZE, SIZE, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    lines = feature_lines.mesh_feature_lines(v, f, framing=framing, size=SIZE)
    on = lines.main > strokes.PATH_THRESHOLD
    assert on.sum() > 500
    pupils = np.zeros_like(on)
    for eye in lines.eyes:
        assert eye.sum() > 10                      # both eye openings are seen
        pupils |= ndimage.binary_dilation(eye, iterations=2)
    dark = (a[..., 0] < 250) & ~pupils
    distance = ndimage.distance_transform_edt(~on)
    assert distance[dark].max() <= strokes.stroke_reach(style.scaled(SIZE))
    # the pupils are filled: the middle of each eye opening is black
    for eye in lines.eyes:
        ys, xs = np.nonzero(eye)
        assert a[int(round(ys.mean())), int(round(xs.mean())), 0] < 60


def test_feature_lines_include_the_openings_and_contour(face, framing):
    v, f = face
    lines = feature_lines.mesh_feature_lines(v, f, framing=framing, size=SIZE)
    on = lines.main > strokes.PATH_THRESHOLD
    # the outline of the face's coverage is (almost all) a feature line
    outline = lines.coverage & ~ndimage.binary_erosion(lines.coverage)
    near_line = ndimage.binary_dilation(on, iterations=2)
    assert np.mean(near_line[outline]) > 0.9
    # so is each eye opening's rim
    for eye in lines.eyes:
        rim = ndimage.binary_dilation(eye) & ~eye
        assert np.mean(near_line[rim]) > 0.8


def test_hidden_lines_are_removed():
    """A back square's border behind a front square is not drawn."""
    front = np.array([[-0.5, -0.5, 0.5], [0.5, -0.5, 0.5], [0.5, 0.5, 0.5], [-0.5, 0.5, 0.5]])
    back = np.array([[-1.0, -0.2, 0.0], [1.0, -0.2, 0.0], [1.0, 0.2, 0.0], [-1.0, 0.2, 0.0]])
    v = np.vstack([front, back])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    framing = Framing((0.0, 0.0, 0.25), 1.5)
    lines = feature_lines.mesh_feature_lines(v, f, yaw=0.0, framing=framing, size=128)
    px, py = render_camera(framing, 0.0, 128).project(v, CENTRED).T
    on = lines.main > strokes.PATH_THRESHOLD
    # the back square's top edge, inside the front square, is hidden ...
    y_top = int(round(py[6]))
    x_in = slice(int(px[0]) + 4, int(px[1]) - 4)
    assert not on[y_top - 1:y_top + 2, x_in].any()
    # ... and visible outside it
    x_out = slice(int(px[4]) + 3, int(px[0]) - 3)
    assert on[y_top - 1:y_top + 2, x_out].any(axis=0).mean() > 0.9


def test_brows_ride_on_the_expression(face):
    v, f = face
    curves = feature_lines.brow_curves(v, f)
    assert len(curves) == 2 * feature_lines.BROW_CURVES

    def brow_height(x):
        return np.mean([np.einsum("mk,mkd->md", bary, x[f[idx]])[:, 1].mean() for idx, bary in curves])

    heights = [brow_height(express(v, "surprise", t)) for t in (0.0, 0.75, 1.5)]
    assert heights[0] < heights[1] < heights[2]
    assert brow_height(express(v, "anger", 1.0)) < heights[0]


def test_render_sketch_matches_the_renderer(face, framing):
    """The sketch camera is the Renderer's: same silhouette, same size."""
    pytest.importorskip("pyrender")
    from stimuli.render import Renderer

    v, f = face
    with Renderer(size=SIZE) as renderer:
        shaded = renderer.render(v, f, yaw=30.0, framing=framing)
        drawn = feature_lines.render_sketch(renderer, v, f, seed=0, yaw=30.0, framing=framing)
    fg = strokes.foreground_mask(shaded)
    lines = feature_lines.mesh_feature_lines(v, f, framing=framing, size=SIZE)
    iou = (fg & lines.coverage).sum() / (fg | lines.coverage).sum()
    assert iou > 0.98
    assert drawn.shape == shaded.shape
    # image edges add grey marks inside the face, never outside it
    dark = drawn[..., 0] < 250
    assert not (dark & ~ndimage.binary_dilation(fg, iterations=6)).any()
    # the image-edge variant works on the same render
    img = strokes.sketch_image(shaded, seed=0)
    edges = np.maximum(*strokes.image_feature_lines(shaded)) > strokes.PATH_THRESHOLD
    style = SketchStyle().scaled(SIZE)
    reach = ndimage.distance_transform_edt(~edges)
    holes = np.zeros_like(fg)
    for o in strokes.opening_masks(fg):
        holes |= ndimage.binary_dilation(o, iterations=2)
    assert reach[(img[..., 0] < 250) & ~holes].max() <= strokes.stroke_reach(style)


def test_zbuffer_keeps_the_nearest_triangle():
    x = np.array([10.0, 50.0, 10.0, 5.0, 60.0, 5.0])
    y = np.array([10.0, 10.0, 50.0, 5.0, 5.0, 60.0])
    depth = np.array([2.0, 2.0, 2.0, 5.0, 5.0, 5.0])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    zb = feature_lines.zbuffer(x, y, depth, faces, 64)
    assert zb[20, 20] == pytest.approx(2.0)   # both cover it: the nearer wins
    assert zb[6, 50] == pytest.approx(5.0)    # only the far one
    assert np.isinf(zb[60, 60])
    # pixel centres on or inside the right triangle with 55 px legs: 56 * 57 / 2
    assert np.isfinite(zb).sum() == 56 * 57 // 2
