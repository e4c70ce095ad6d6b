"""The stored landmark-to-surface correspondence of the built-in face set."""
import numpy as np
import pytest

from generators.photo import load_correspondence
from generators.photo.correspondence import DATA_FILE, vertex_mirror
from tests.generators.photo.conftest import needs_mediapipe

# well-known left/right pairs and midline points of MediaPipe's face mesh
# (eye outer corners, mouth corners, face-oval sides, temples; nose tip, chin, forehead)
KNOWN_PAIRS = [(33, 263), (133, 362), (61, 291), (234, 454), (127, 356), (162, 389), (70, 300)]
KNOWN_MIDLINE = [1, 4, 10, 152, 0, 17, 168]


@pytest.fixture(scope="module")
def corr(face_set):
    return load_correspondence(face_set)


def test_stored_data_belongs_to_the_builtin_topology(corr, face_set):
    assert DATA_FILE.exists()
    assert corr.topology_key == face_set.topology_key
    assert corr.n_vertices == face_set.n_vertices
    assert corr.triangles.shape == (468,) and corr.triangles.max() < len(face_set.faces)
    assert (corr.barycentric >= 0).all()
    np.testing.assert_allclose(corr.barycentric.sum(axis=1), 1.0, atol=1e-9)
    assert ((corr.weights >= 0) & (corr.weights <= 1)).all()
    # most landmarks are reliable; the face contour, which slides with the view, is not
    assert np.median(corr.weights) > 0.3
    assert np.median(corr.spread) < 0.003  # metres


def test_mirror_pairs_are_mediapipes(corr, face_set):
    m = corr.mirror
    assert np.array_equal(m[m], np.arange(468))  # an involution
    for a, b in KNOWN_PAIRS:
        assert m[a] == b and m[b] == a
    for i in KNOWN_MIDLINE:
        assert m[i] == i
    # partners sit at mirror-image points of the (symmetric) mean face
    p = corr.points(face_set.stats.mean, face_set.faces)
    reflected = p[m] * [-1.0, 1.0, 1.0]
    assert np.abs(reflected - p).max() < 1e-3


def test_landmarks_sit_where_their_names_say(corr, face_set):
    p = corr.points(face_set.stats.mean, face_set.faces)
    nose_tip, chin, forehead = p[1], p[152], p[10]
    assert nose_tip[2] == pytest.approx(p[:, 2].max(), abs=0.005)  # the most forward point
    assert chin[1] < nose_tip[1] < forehead[1]
    # the person's left eye (MediaPipe 263, image right) is at +x
    assert p[263, 0] > 0.02 and p[33, 0] < -0.02


def test_vertex_mirror_map(face_set):
    mirror = vertex_mirror(face_set.stats.mean)
    v = face_set.stats.mean
    assert np.abs(v[mirror] * [-1, 1, 1] - v).max() < 1e-3
    assert (mirror[mirror] == np.arange(len(v))).mean() > 0.99


@needs_mediapipe
def test_detector_on_a_render_of_the_mean_face_agrees_with_the_stored_data(corr, face_set):
    """Render the mean face (not one of the stored views), detect, compare with the projection."""
    from generators.photo import detect_landmarks
    from generators.photo.correspondence import paint_holes
    from stimuli.landmark_views import render_landmark_views

    mean = face_set.stats.mean
    [(image, camera, background)] = render_landmark_views(mean, face_set.faces, [(8.0, 0.0)], 512)
    paint_holes(image, background)
    detected = detect_landmarks(image).points
    expected = camera.project(corr.points(mean, face_set.faces))
    err = np.linalg.norm(detected - expected, axis=1)
    reliable = corr.weights > 0.3
    face_width = np.ptp(expected[:, 0])
    assert np.median(err[reliable]) < 0.01 * face_width  # ~3 px on a ~300 px face


@needs_mediapipe
def test_building_from_the_stimuli_renders_reproduces_the_stored_data(corr, face_set):
    """The generators render nothing: the renders come in as ``render_views`` (here the stimuli's)."""
    from generators.photo.correspondence import build_correspondence
    from stimuli.landmark_views import render_landmark_views

    mean, faces = face_set.stats.mean, face_set.faces
    built = build_correspondence(mean, faces, render_landmark_views, topology_key=face_set.topology_key)
    assert np.array_equal(built.mirror, corr.mirror)
    moved = np.linalg.norm(built.points(mean, faces) - corr.points(mean, faces), axis=1)
    used = corr.weights > 0
    # the stored file came from an earlier build; the renders and the detector vary by a few
    # hundredths of a millimetre between runs
    assert np.median(moved[used]) < 5e-5 and moved[used].max() < 1e-3      # metres
    np.testing.assert_allclose(built.weights, corr.weights, atol=0.05)


def test_a_new_topology_without_a_renderer_is_refused(face_set, tmp_path, monkeypatch):
    """Without stored data and without ``render_views`` the message says what is missing."""
    from dataclasses import replace

    from caristudy_common.errors import BadInput
    from generators.photo import correspondence

    monkeypatch.setenv("CARISTUDY_CACHE", str(tmp_path))
    other = replace(face_set, faces=face_set.faces[:, ::-1].copy(), caricatures=None, _stats={})  # flipped winding
    assert other.topology_key != face_set.topology_key
    with pytest.raises(BadInput, match="render_views"):
        correspondence.load_correspondence(other)
