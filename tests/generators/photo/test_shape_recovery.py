"""Shape recovery on renders of held-out faces, and the calibrated shape regressor.

The 20-identity measurement is ``benchmarks/photo_shape.py``; this keeps a
small share of it: three identities the population and the regressors'
calibrations never saw, one render each, and the fit must beat the mean face
and the landmarks' estimate.
"""
import numpy as np
import pytest

from caristudy_common.errors import BadInput

from .conftest import needs_mediapipe

TEST_SEED = 4711            # not the population's (1), the calibrations' (31337, 50000+) nor the benchmark's (20260)


def similarity_rms(source, target):
    from generators.photo.fit import umeyama

    s, rot, t = umeyama(source, target, np.ones(len(source)))
    return float(np.sqrt((((s * source @ rot.T + t) - target) ** 2).sum(axis=1).mean()))


@needs_mediapipe
def test_fit_beats_the_mean_face_on_held_out_renders(face_set):
    from stimuli.cartoon import Cartoon
    from stimuli.render import Renderer, RenderSettings

    from generators.faces import load_face_model
    from generators.faces.sampling import identity_vertices, sample_identities
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model
    from generators.photo.correspondence import paint_holes

    model = load_face_model()
    truths = identity_vertices(sample_identities(model, 3, seed=TEST_SEED), model)
    lm_model = landmark_model(face_set)
    settings = RenderSettings(size=512, cartoon=Cartoon.off())
    fit_err, ridge_err, geo_err, mean_err = [], [], [], []
    with Renderer(settings=settings) as renderer:
        for truth, yaw in zip(truths, (-15.0, 5.0, 20.0)):
            image = renderer.render(truth, face_set.faces, yaw=yaw, color=(0.8, 0.64, 0.54))
            paint_holes(image, settings.background)
            lm = detect_landmarks(image)
            fit = fit_landmarks(lm, lm_model, image=image)
            fit_err.append(similarity_rms(fit.vertices, truth))
            ridge_err.append(similarity_rms(fit_landmarks(lm, lm_model, image_regressor=None).vertices, truth))
            geo_err.append(similarity_rms(fit_landmarks(lm, lm_model, shape_regressor=None).vertices, truth))
            mean_err.append(similarity_rms(face_set.stats.mean, truth))
            assert fit.camera.angles_deg["yaw"] == pytest.approx(yaw, abs=4.0)
            assert fit.reprojection_error_px < 0.025 * np.ptp(fit.camera.project(fit.vertices)[:, 0])
    fit_err, ridge_err, geo_err, mean_err = map(np.array, (fit_err, ridge_err, geo_err, mean_err))
    # with the pixels the fit is far better than the mean (see docs/photo.md for the 20-identity
    # benchmark), and better than the landmarks' estimate, which is better than the geometric fit
    assert np.mean(fit_err) < 0.75 * np.mean(mean_err), (fit_err, mean_err)
    assert np.mean(fit_err) < np.mean(ridge_err) < np.mean(geo_err), (fit_err, ridge_err, geo_err)


def test_regressor_recovers_a_linear_map_and_round_trips(tmp_path):
    from generators.photo.calibrate import ShapeRegressor, train_shape_regressor

    rng = np.random.default_rng(0)
    k, p, ids = 4, 30, 40
    truth = rng.normal(size=(ids, k))
    mix = rng.normal(size=(k, p))
    groups = np.repeat(np.arange(ids), 3)
    x = truth[groups] @ mix + 0.05 * rng.normal(size=(len(groups), p))
    basis = rng.normal(size=(3 * 50, k)) * 1e-3
    reg = train_shape_regressor(x, truth[groups], groups, basis, "key")
    assert reg.alpha <= 10 and reg.n_identities == ids
    new = rng.normal(size=(5, k))
    assert np.abs(reg.predict(new @ mix) - new).max() < 0.2
    back = ShapeRegressor.load(reg.save(tmp_path / "r.npz"))
    np.testing.assert_array_equal(back.predict(new @ mix), reg.predict(new @ mix))
    with pytest.raises(BadInput, match="at least 5 identities"):
        train_shape_regressor(x[:6], truth[groups][:6], groups[:6], basis, "key")


def test_stored_regressor_belongs_to_the_built_in_face_set(face_set):
    from generators.photo import landmark_model
    from generators.photo.calibrate import DATA_FILE, default_regressor

    assert DATA_FILE.exists(), "rebuild with: python benchmarks/photo_shape.py --calibrate"
    model = landmark_model(face_set)
    reg = default_regressor(model)
    assert reg is not None and reg.n_components == model.n_components
    assert reg.n_identities >= 100
    assert default_regressor(landmark_model(face_set, 20)) is None     # another basis: not used


def test_bad_regressor_choice_is_refused(face_set):
    from generators.photo import fit_landmarks, landmark_model
    from generators.photo.landmarks import Landmarks

    lm = Landmarks(points=np.random.default_rng(0).uniform(100, 200, (468, 2)), depth=np.zeros(468),
                   box=np.array([100, 100, 200, 200.0]), score=1.0, image_size=(300, 300))
    with pytest.raises(BadInput, match="shape_regressor must be"):
        fit_landmarks(lm, landmark_model(face_set), shape_regressor="mine")


def test_regressed_shape_of_a_mirrored_detection_is_mirrored(face_set):
    """The prediction is averaged with the mirrored prediction of the mirrored detection."""
    from generators.photo import landmark_model
    from generators.photo.calibrate import MirrorMaps, default_regressor, predict_shape

    model = landmark_model(face_set)
    reg = default_regressor(model)
    maps = MirrorMaps.of(model)
    rng = np.random.default_rng(5)
    pts = model.landmark_mean[:, :2] * [4000, -4000] + [400, 300] + rng.normal(0, 1.0, (468, 2))
    depth = -4000 * model.landmark_mean[:, 2]
    a = rng.normal(0, 0.5, model.n_components)
    direct = predict_shape(reg, pts, depth, a, 800.0, model)
    mirrored = predict_shape(reg, *maps.detection(pts, depth, a, 800.0), 800.0, model)
    scale = np.abs(direct).max()
    # exact up to how far the coefficient mirror is from an involution (0.3 % of a coefficient)
    assert np.abs(maps.coefficients(mirrored) - direct).max() < 0.02 * max(scale, 1.0)
