"""The fit on landmarks made from a known face and camera (no MediaPipe needed)."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from caristudy_common.errors import BadInput
from generators.photo import Landmarks, fit_landmarks, landmark_model
from generators.photo import fit as fit_mod
from generators.camera import Camera

IMAGE = (600, 800)  # height, width


@pytest.fixture(scope="module")
def model(face_set):
    return landmark_model(face_set)


def _camera(model, yaw, pitch, roll, distance=0.9, focal=1200.0, shift=(0.03, -0.02)):
    rot = Rotation.from_euler("YXZ", [yaw, pitch, roll], degrees=True).as_matrix()
    return Camera(rotation=rot, translation=np.array([shift[0], shift[1], -distance]), focal_px=focal,
                  principal=np.array([IMAGE[1] / 2.0, IMAGE[0] / 2.0]), centre=model.centre,
                  image_size=IMAGE)


def _landmarks(model, coefficients, camera, noise_px=0.0, seed=0):
    points3d = model.landmarks(coefficients)
    px = camera.project(points3d)
    depth_px = camera.focal_px * (camera.depth(points3d) - camera.distance) / camera.distance
    px = px + np.random.default_rng(seed).normal(0.0, noise_px, px.shape)
    return Landmarks(points=px, depth=depth_px, box=np.r_[px.min(axis=0), px.max(axis=0)], score=1.0,
                     image_size=IMAGE)


def test_analytic_jacobian_matches_finite_differences(model):
    truth = np.random.default_rng(1).normal(0, 1, model.n_components)
    lm = _landmarks(model, truth, _camera(model, 20, -5, 3))
    obs = np.column_stack([lm.points[:, 0] - 400, 300 - lm.points[:, 1], -lm.depth]) / 100.0
    problem = fit_mod._Problem(x0=model.landmark_mean - model.centre, lb=model.landmark_basis, obs=obs,
                               weights=model.weights, depth_weight=0.25, shape_prior=1e-2,
                               log_f0=np.log(12.0), focal_prior=1e-3, fixed_focal=False)
    state = problem.initial_state()
    state.a = truth * 0.5
    state.z0 = 0.2
    x, p, depth, pred = problem.predict(state)
    jac = problem.jacobian(state, x, p, depth, pred)
    eps = 1e-6
    for j in [0, 1, 2, 3, 4, 5, 6, 7, 8, 20, 8 + model.n_components - 1]:
        delta = np.zeros(jac.shape[-1])
        delta[j] = eps
        numeric = (problem.predict(problem.step(state, delta))[3] - pred) / eps
        np.testing.assert_allclose(numeric, jac[..., j], atol=1e-4 * max(1.0, np.abs(jac[..., j]).max()))


@pytest.mark.parametrize("yaw, pitch, roll", [(0, 0, 0), (30, -8, 5), (-30, 10, -4)])
def test_known_pose_and_shape_are_recovered(model, yaw, pitch, roll):
    """Exact landmarks (0.3 px noise) and a weak prior: pose and shape come back (the geometric
    fit alone: the shape regressor is calibrated on MediaPipe's detections, not exact landmarks)."""
    truth = np.zeros(model.n_components)
    truth[:12] = np.random.default_rng(2).normal(0, 1.2, 12)
    camera = _camera(model, yaw, pitch, roll)
    lm = _landmarks(model, truth, camera, noise_px=0.3)
    fit = fit_landmarks(lm, model, focal_px=camera.focal_px, shape_prior=1e-5, shape_regressor=None)
    angles = fit.camera.angles_deg
    assert angles["yaw"] == pytest.approx(yaw, abs=1.0)
    assert angles["pitch"] == pytest.approx(pitch, abs=1.0)
    assert angles["roll"] == pytest.approx(roll, abs=1.0)
    assert fit.reprojection_error_px < 0.4
    true_vertices = model.vertices(truth)
    rms = lambda v: np.sqrt(((v - true_vertices) ** 2).sum(axis=1).mean())
    # (measured 0.43 of the mean face's error: 0.3 px of noise on a 190 px face already
    # blurs the components that change depth more than the image)
    assert rms(fit.vertices) < 0.55 * rms(model.mean)
    assert np.corrcoef(fit.coefficients[:12], truth[:12])[0, 1] > 0.8
    # the default prior, sized for MediaPipe's noise, trades shape detail for stability
    # (some components barely move landmarks, or move them like a change of distance)
    default = fit_landmarks(lm, model, focal_px=camera.focal_px, shape_regressor=None)
    assert default.camera.angles_deg["yaw"] == pytest.approx(yaw, abs=3.0)
    assert rms(default.vertices) < 0.9 * rms(model.mean)


def test_mirrored_landmarks_give_the_mirrored_pose(model):
    truth = np.zeros(model.n_components)
    camera = _camera(model, 22, 4, 6, shift=(0.0, 0.0))
    lm = _landmarks(model, truth, camera)
    mirror = model.correspondence.mirror
    flipped = dataclasses.replace(lm, points=np.column_stack([IMAGE[1] - lm.points[mirror, 0],
                                                              lm.points[mirror, 1]]),
                                  depth=lm.depth[mirror])
    a = fit_landmarks(lm, model, shape_regressor=None).camera.angles_deg
    b = fit_landmarks(flipped, model, shape_regressor=None).camera.angles_deg
    assert b["yaw"] == pytest.approx(-a["yaw"], abs=1.0)
    assert b["roll"] == pytest.approx(-a["roll"], abs=1.0)
    assert b["pitch"] == pytest.approx(a["pitch"], abs=1.0)


def test_fit_validates_its_inputs(model):
    lm = _landmarks(model, np.zeros(model.n_components), _camera(model, 0, 0, 0))
    with pytest.raises(BadInput, match="468"):
        fit_landmarks(dataclasses.replace(lm, points=lm.points[:100]), model)
    with pytest.raises(BadInput, match="shape_prior"):
        fit_landmarks(lm, model, shape_prior=0)
    with pytest.raises(BadInput, match="focal_px"):
        fit_landmarks(lm, model, focal_px=1.0)
    with pytest.raises(BadInput, match="degenerate"):
        fit_landmarks(dataclasses.replace(lm, points=np.full((468, 2), 5.0)), model)
