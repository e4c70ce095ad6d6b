"""From a photo to a fitted face: skimage's astronaut (Eileen Collins, a public-domain NASA portrait)."""
import numpy as np
import pytest

from caristudy_common.errors import BadInput
from generators.faces.faceset import boundary_loops
from generators.photo.correspondence import vertex_mirror
from tests.generators.photo.conftest import needs_mediapipe

pytestmark = needs_mediapipe


def _eye_and_mouth_loops(vertices, faces):
    loops = sorted(boundary_loops(faces), key=len, reverse=True)[1:4]
    mouth, *eyes = sorted(loops, key=lambda l: vertices[l, 1].mean())
    return sorted(eyes, key=lambda l: vertices[l, 0].mean()), mouth


def test_fit_is_a_member_of_the_face_set(astronaut_face, face_set):
    f = astronaut_face
    assert f.vertices.shape == (face_set.n_vertices, 3)
    assert np.array_equal(f.faces, face_set.faces)
    assert np.isfinite(f.vertices).all()
    assert f.colors.shape == (face_set.n_vertices, 3)
    assert ((f.colors >= 0) & (f.colors <= 1)).all()
    # a plausible identity: within a few standard deviations per component (the unmasked pixel
    # regressor once threw one out to 19).  Measured, largest |coefficient|: geometric fit 1.5
    # (component 7); component 8: landmarks' estimate 2.84, pixels trained on 1,525 identities
    # 4.2, on 9,450 identities 5.01, with the light terms on 22,800 identities 5.29
    assert np.abs(f.coefficients).max() < 5.5


def test_landmark_reprojection_error_is_small(astronaut_face):
    """Measured: 2.87 px (reliability-weighted mean), median 2.41 px, on a face 95 px wide (the
    geometric fit alone: 1.19 / 0.86 px; the landmarks' estimate alone 1.96 / 1.87 px: the shape
    corrected from the pixels follows the landmarks less tightly)."""
    f = astronaut_face
    assert f.landmarks.face_width_px == pytest.approx(95, abs=10)
    assert f.reprojection_error_px < 3.5
    assert np.median(f.landmark_errors_px) < 3.0
    # a few pixels: under 3.5 % of the face's width
    assert f.reprojection_error_px < 0.035 * f.landmarks.face_width_px


def test_fitted_face_lies_over_the_face_in_the_photo(astronaut_face, astronaut):
    """Checked against OpenCV's Haar cascades, a detector independent of MediaPipe."""
    import cv2

    gray = cv2.cvtColor(astronaut, cv2.COLOR_RGB2GRAY)
    face_box = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_frontalface_default.xml") \
        .detectMultiScale(gray, 1.1, 5)
    eye_boxes = cv2.CascadeClassifier(cv2.data.haarcascades + "haarcascade_eye.xml") \
        .detectMultiScale(gray, 1.1, 5)
    assert len(face_box) == 1 and len(eye_boxes) == 2
    x, y, w, h = face_box[0]
    f = astronaut_face
    px = f.camera.project(f.vertices)
    eyes, mouth = _eye_and_mouth_loops(f.vertices, f.faces)
    # the mesh's eye openings project onto the eyes the cascade found (image left = the person's right)
    haar_eyes = sorted((bx + bw / 2.0, by + bh / 2.0) for bx, by, bw, bh in eye_boxes)
    for loop, centre in zip(eyes, haar_eyes):
        assert np.linalg.norm(px[loop].mean(axis=0) - centre) < 0.06 * w
    # the mouth opening is inside the face box, below the eyes, centred between them
    mouth_c = px[mouth].mean(axis=0)
    assert x < mouth_c[0] < x + w and y + h / 2 < mouth_c[1] < y + h
    assert abs(mouth_c[0] - np.mean([c[0] for c in haar_eyes])) < 0.1 * w
    # the projected mask covers the cascade's face box
    from PIL import Image, ImageDraw

    mask = Image.new("1", astronaut.shape[1::-1], 0)
    draw = ImageDraw.Draw(mask)
    for tri in px[f.faces]:
        draw.polygon([tuple(p) for p in tri], fill=1)
    covered = np.asarray(mask)[y:y + h, x:x + w].mean()
    assert covered > 0.85


def test_overlay_draws_the_mesh_over_the_face_only(astronaut_face, astronaut):
    from generators.photo import draw_mesh

    f = astronaut_face
    out = np.asarray(draw_mesh(astronaut, f.vertices, f.faces, f.camera), dtype=int)
    changed = np.abs(out - astronaut.astype(int)).sum(axis=2) > 30
    px = f.camera.project(f.vertices)
    (x0, y0), (x1, y1) = px.min(axis=0), px.max(axis=0)
    inside = np.zeros_like(changed)
    inside[int(y0):int(np.ceil(y1)) + 1, int(x0):int(np.ceil(x1)) + 1] = True
    assert changed[inside].mean() > 0.5
    assert not changed[~inside].any()


def test_mirrored_photo_gives_the_mirrored_face(astronaut_face, mirrored_face, face_set):
    a, b = astronaut_face, mirrored_face
    mirror = vertex_mirror(face_set.stats.mean)
    b_mirrored = b.vertices[mirror] * [-1.0, 1.0, 1.0]
    rms = lambda d: float(np.sqrt((d**2).sum(axis=1).mean()))
    identity = rms(a.vertices - face_set.stats.mean)   # how far the fit moved from the mean
    assert identity > 1e-3
    # (measured 0.20: the fits of the two photos differ, the regressor itself is symmetric; the geometric
    # fit alone gives 0.12)
    assert rms(b_mirrored - a.vertices) < 0.3 * identity
    # roll changes sign, pitch does not (measured: roll -2.9 / +1.5, pitch 5.6 / 6.3, yaw 0.5 / -3.9 degrees)
    ra, rb = a.camera.angles_deg, b.camera.angles_deg
    assert ra["roll"] < 0 < rb["roll"]
    assert abs(ra["pitch"] - rb["pitch"]) < 3.0
    assert abs(ra["yaw"] + rb["yaw"]) < 6.0
    # the texture is mirrored too
    ca, cb = a.natural_colors, b.natural_colors[mirror]
    both = (a.observed > 0.8) & (b.observed[mirror] > 0.8)
    assert both.sum() > 1000
    assert np.corrcoef(ca[both].mean(axis=1), cb[both].mean(axis=1))[0, 1] > 0.9


def test_pose_is_recovered_from_renders_of_a_known_face(face_set):
    """Robust to +-30 degrees of yaw: render a face that is not in the population, fit the render."""
    from stimuli.cartoon import Cartoon
    from stimuli.render import Renderer, RenderSettings

    from generators.faces import load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model
    from generators.photo.correspondence import paint_holes

    model = load_face_model()
    truth = identity_vertices(sample_identities(model, 1, seed=777), model)[0]
    settings = RenderSettings(size=512, cartoon=Cartoon.off())
    lm_model = landmark_model(face_set)
    with Renderer(settings=settings) as renderer:
        for yaw in (-30.0, 30.0):
            image = renderer.render(truth, face_set.faces, yaw=yaw, color=(0.8, 0.65, 0.55))
            paint_holes(image, settings.background)
            fit = fit_landmarks(detect_landmarks(image), lm_model)
            assert fit.camera.angles_deg["yaw"] == pytest.approx(yaw, abs=4.0)
            assert abs(fit.camera.angles_deg["pitch"]) < 6.0
            # (2.2 % measured; the geometric fit alone 1.0 %: the calibrated shape trades
            # reprojection for a shape closer to the true one)
            assert fit.reprojection_error_px < 0.03 * np.ptp(fit.camera.project(fit.vertices)[:, 0])


def _scaled(image, factor):
    from PIL import Image

    h, w = image.shape[:2]
    return np.asarray(Image.fromarray(image).resize((int(w * factor), int(h * factor)), Image.LANCZOS))


def test_photo_without_a_face_is_refused():
    from skimage import data

    from generators.photo import face_from_photo

    with pytest.raises(BadInput, match="no face"):
        face_from_photo(data.coffee())
    with pytest.raises(BadInput, match="no face"):
        face_from_photo(np.full((200, 300, 3), 128, np.uint8))


def test_several_faces_are_refused(astronaut):
    from generators.photo import face_from_photo

    with pytest.raises(BadInput, match="2 faces"):
        face_from_photo(np.concatenate([astronaut, astronaut[:, ::-1]], axis=1))


def test_tiny_face_is_refused(astronaut):
    from generators.photo import face_from_photo

    with pytest.raises(BadInput, match="too small"):
        face_from_photo(_scaled(astronaut, 0.3))


def test_bad_images_are_refused(tmp_path):
    from generators.photo import face_from_photo

    with pytest.raises(BadInput, match="no such file"):
        face_from_photo(tmp_path / "missing.jpg")
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    with pytest.raises(BadInput, match="not a readable image"):
        face_from_photo(junk)
    with pytest.raises(BadInput, match="RGB image"):
        face_from_photo(np.zeros((64, 64, 5), np.uint8))
    with pytest.raises(BadInput, match="texture style"):
        face_from_photo(np.zeros((64, 64, 3), np.uint8), texture_style="purple")
