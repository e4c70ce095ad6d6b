"""Texture from the photo and 3D-CariNet's four texture styles."""
import numpy as np
import pytest

from caristudy_common.errors import BadInput
from generators.photo import TEXTURE_STYLES, apply_style
from tests.generators.photo.conftest import needs_mediapipe


def test_styles_are_colour_transforms():
    rng = np.random.default_rng(0)
    colors = np.clip(rng.normal([0.8, 0.65, 0.55], 0.1, size=(500, 3)), 0, 1)
    assert TEXTURE_STYLES == ("natural", "green", "orange", "black-and-white")
    np.testing.assert_array_equal(apply_style(colors, "natural"), colors)
    green = apply_style(colors, "green")
    assert (green[:, 1] > green[:, 0]).all() and (green[:, 1] > green[:, 2]).all()
    orange = apply_style(colors, "orange")
    assert (orange[:, 0] >= orange[:, 1]).all() and (orange[:, 1] > orange[:, 2]).all()
    bw = apply_style(colors, "black-and-white")
    np.testing.assert_allclose(bw[:, 0], bw[:, 1])
    np.testing.assert_allclose(bw[:, 1], bw[:, 2])
    # shading survives: the styles keep the order of the luminance
    luma = colors @ [0.2126, 0.7152, 0.0722]
    for style in TEXTURE_STYLES[1:]:
        out = apply_style(colors, style) @ [0.2126, 0.7152, 0.0722]
        assert np.corrcoef(luma, out)[0, 1] > 0.95
    with pytest.raises(BadInput, match="unknown texture style"):
        apply_style(colors, "sepia")


@needs_mediapipe
def test_texture_comes_from_the_photo(astronaut_face, astronaut):
    f = astronaut_face
    observed = f.observed > 0.9
    assert 0.4 < observed.mean() < 0.95  # the forehead under the fringe and the mask's sides are not
    # well-observed vertices carry the photo's colour at their projection
    px = np.clip(np.rint(f.camera.project(f.vertices[observed]) - 0.5).astype(int), 0, 511)
    photo = astronaut[px[:, 1], px[:, 0]] / 255.0
    err = np.abs(f.natural_colors[observed] - photo).mean()
    assert err < 0.08
    # lips are redder than the cheeks, as in the photo: the well-observed vertices within 4 mm of
    # MediaPipe's outer lip landmarks, and within 1 cm of its cheek landmarks, on the fitted face
    from generators.faces import default_face_set
    from generators.photo import landmark_model

    landmarks = landmark_model(default_face_set()).landmarks(f.coefficients)

    def near(ids, radius):
        d = np.linalg.norm(f.vertices[:, None] - landmarks[ids][None], axis=2).min(axis=1)
        return (d < radius) & observed

    ratio = f.natural_colors[:, 0] / np.maximum(f.natural_colors[:, 1], 1e-3)
    lips = near([61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291, 375, 321, 405, 314, 17, 84, 181, 91, 146], 0.004)
    rest = near([50, 280, 205, 425, 101, 330], 0.01)
    assert lips.sum() > 100 and rest.sum() > 50
    assert ratio[lips].mean() > ratio[rest].mean() + 0.03


@needs_mediapipe
def test_unobserved_parts_are_filled_with_skin(astronaut_face):
    f = astronaut_face
    hidden = f.observed < 0.05
    assert hidden.sum() > 500
    skin = np.median(f.natural_colors[f.observed > 0.9], axis=0)
    # no hair or background in the fill: it stays within the face's colours
    assert np.abs(np.median(f.natural_colors[hidden], axis=0) - skin).max() < 0.12


@needs_mediapipe
def test_with_style_restyles_the_natural_colours(astronaut_face):
    f = astronaut_face
    for style in TEXTURE_STYLES:
        g = f.with_style(style)
        assert g.texture_style == style
        np.testing.assert_array_equal(g.natural_colors, f.natural_colors)
        np.testing.assert_allclose(g.colors, apply_style(f.natural_colors, style))
    assert f.rgba().shape == (len(f.vertices), 4)


@needs_mediapipe
def test_textured_face_renders_with_the_study_renderer(astronaut_face):
    from stimuli.render import Renderer

    f = astronaut_face.with_style("green")
    with Renderer(128) as renderer:
        image = renderer.render(f.vertices, f.faces, vertex_colors=f.colors).astype(int)
    face = np.abs(image - image[0, 0]).sum(axis=2) > 30
    assert face.mean() > 0.2
    assert (image[face][:, 1] > image[face][:, 0]).mean() > 0.9  # green skin


def test_without_mediapipe_the_photo_extra_is_named():
    """A machine without MediaPipe: the error names the extra to install.  Run in a
    fresh interpreter where ``import mediapipe`` fails, as it does when it is not installed."""
    import subprocess
    import sys

    code = ("import sys; sys.modules['mediapipe'] = None\n"
            "import numpy as np\n"
            "from caristudy_common.errors import BadInput\n"
            "from generators.photo import face_from_photo\n"
            "try:\n"
            "    face_from_photo(np.zeros((64, 64, 3), np.uint8))\n"
            "except BadInput as exc:\n"
            "    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "caricature-study[photo]" in out.stdout, out.stdout
