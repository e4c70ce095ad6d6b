"""The image regressor (generators/photo/image_regressor.py): crop, symmetry, stored model, training.

Its 20-identity measurement is ``benchmarks/photo_shape.py``; the share kept in
``test_shape_recovery.py`` checks that the default fit (with the pixels) beats
the landmarks' estimate on renders of held-out faces.
"""
import numpy as np
import pytest

from caristudy_common.errors import BadInput

pytest.importorskip("cv2", reason="OpenCV is not installed (photo extra)")


def _points(model, rng, width=640, roll_deg=7.0):
    ang = np.deg2rad(roll_deg)
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    xy = model.landmark_mean[:, :2] * [2500, -2500]
    return xy @ rot.T + [width / 2 + 20, 260] + rng.normal(0, 0.5, xy.shape)


def test_crop_of_a_mirrored_photo_is_the_mirrored_crop(face_set):
    from generators.photo import landmark_model
    from generators.photo.image_regressor import CROP_PX, crop_transform, face_crop

    model = landmark_model(face_set)
    rng = np.random.default_rng(3)
    pts = _points(model, rng)
    # 32-px blocks: about 6 crop pixels, so that sub-pixel offsets change only their edges
    image = rng.integers(0, 256, (15, 20, 3), dtype=np.uint8)
    image = np.ascontiguousarray(np.repeat(np.repeat(image, 32, 0), 32, 1))
    crop = face_crop(image, pts)
    assert crop.shape == (CROP_PX, CROP_PX) and crop.dtype == np.uint8
    # the landmarks' centroid maps to the crop's centre line, the eye corners to one height
    m = crop_transform(pts)
    eyes = pts[[33, 263]] @ m[:, :2].T + m[:, 2]
    assert abs(eyes[0, 1] - eyes[1, 1]) < 1e-6
    mirror = np.asarray(model.correspondence.mirror)
    pts_m = np.column_stack([640 - pts[mirror, 0], pts[mirror, 1]])
    crop_m = face_crop(np.ascontiguousarray(image[:, ::-1]), pts_m)
    flipped = crop[:, ::-1].astype(int)
    # the same pixels up to one crop pixel (OpenCV's pixel centres are at integers, a flip
    # mirrors about the crop's centre line between pixels 55 and 56) and the landmark noise
    shifted = {d: np.mean(np.abs(crop_m[:, 2:-2].astype(int) - flipped[:, 2 + d:CROP_PX - 2 + d]) > 40)
               for d in (-1, 0, 1)}
    assert min(shifted.values()) < 0.02, shifted


def test_stored_regressor_is_small_and_belongs_to_the_built_in_face_set(face_set):
    from generators.photo import landmark_model
    from generators.photo.image_regressor import DATA_FILE, default_image_regressor

    assert DATA_FILE.exists(), "rebuild with: python benchmarks/photo_shape.py --train-image"
    assert DATA_FILE.stat().st_size < 5e6
    model = landmark_model(face_set)
    reg = default_image_regressor(model)
    assert reg is not None and reg.n_components == model.n_components
    assert reg.n_identities >= 1000
    # cross-validated over identities: the pixels clearly improve on the landmarks' estimate
    assert reg.cv_rms_mm < 0.85 * reg.base_cv_rms_mm < 0.85 * reg.mean_cv_rms_mm
    assert default_image_regressor(landmark_model(face_set, 20)) is None


def test_prediction_of_a_mirrored_photo_is_mirrored(face_set):
    from generators.photo import landmark_model
    from generators.photo.image_regressor import default_image_regressor

    model = landmark_model(face_set)
    reg = default_image_regressor(model)
    rng = np.random.default_rng(4)
    pts = _points(model, rng, roll_deg=0.0)
    image = np.full((480, 640, 3), 235, np.uint8)
    yy, xx = np.mgrid[:480, :640]
    inside = ((xx - 340) / 150.0) ** 2 + ((yy - 240) / 200.0) ** 2 < 1
    image[inside] = (200 - 0.3 * (xx[inside] - 190))[:, None].astype(np.uint8)   # lit from one side
    base = rng.normal(0, 0.5, model.n_components)
    rot = np.eye(3)
    direct = reg.predict(image, pts, base, rot)
    mirror = np.asarray(model.correspondence.mirror)
    pts_m = np.column_stack([640 - pts[mirror, 0], pts[mirror, 1]])
    mirrored = reg.predict(np.ascontiguousarray(image[:, ::-1]), pts_m, reg.mirror(base), rot)
    change = np.abs(direct - base).max()
    assert change > 0.05          # the crop changes the estimate
    # up to the crop's one-pixel offset under a flip (see the crop test) and the coefficient
    # mirror's distance from an involution
    assert np.abs(reg.mirror(mirrored) - direct).max() < 0.1 * change


def test_bad_image_or_regressor_choice_is_refused(face_set, astronaut):
    from generators.photo import detect_landmarks, fit_landmarks, landmark_model, mediapipe_available

    if not mediapipe_available():
        pytest.skip("MediaPipe is not installed")
    lm = detect_landmarks(astronaut)
    model = landmark_model(face_set)
    with pytest.raises(BadInput, match="image must be"):
        fit_landmarks(lm, model, image=astronaut[:100])
    with pytest.raises(BadInput, match="image_regressor must be"):
        fit_landmarks(lm, model, image=astronaut, image_regressor="mine")


def test_training_recovers_a_shape_the_pixels_show_and_round_trips(tmp_path, monkeypatch):
    """A toy task with the real training code: the target is the width of the crop's bright blob."""
    from generators.photo import image_regressor
    from generators.photo.image_regressor import CROP_PX, ImageRidge, train_image_ridge

    monkeypatch.setattr(image_regressor, "PIXELS", 16)     # a small problem (the stored model: 40)

    rng = np.random.default_rng(0)
    m, k = 300, 2
    widths = rng.uniform(-1, 1, m)
    yy, xx = np.mgrid[:CROP_PX, :CROP_PX] - CROP_PX / 2
    crops = np.stack([np.where((xx / (25 + 10 * w)) ** 2 + (yy / 40) ** 2 < 1, 200, 40)
                      for w in widths]).astype(np.uint8)
    targets = np.column_stack([widths, np.zeros(m)])
    basis = np.zeros((3 * 6, k))
    basis[0, 0] = basis[4, 1] = 1e-3
    basis[6, 0] = -1e-3
    mean = rng.normal(0, 0.05, (6, 3))
    rot = np.tile(np.eye(3), (m, 1, 1))
    # a width is symmetric: the mirror map leaves both coefficients
    lights = np.zeros((m, 2))
    reg = train_image_ridge(crops, np.zeros((m, k)), rot, targets, np.arange(m) // 2, basis, mean,
                            np.eye(k), np.zeros(k), "key", lights=lights)
    assert reg.cv_rms_mm < 0.2 * reg.base_cv_rms_mm
    assert reg.correction_limit > 0.9      # corrections of |width| up to 1 are allowed
    back = ImageRidge.load(reg.save(tmp_path / "r.npz"))
    assert back.topology_key == "key" and back.alpha == reg.alpha
    image = np.dstack([crops[0]] * 3)
    pts = rng.uniform(30, 80, (468, 2))
    np.testing.assert_allclose(back.predict(image, pts, np.zeros(k), np.eye(3)),
                               reg.predict(image, pts, np.zeros(k), np.eye(3)), atol=1e-4)
    with pytest.raises(BadInput, match="need matching"):
        train_image_ridge(crops[:5], np.zeros((m, k)), rot, targets, np.arange(m), basis, mean,
                          np.eye(k), np.zeros(k), "key", lights=lights[:5])
    with pytest.raises(BadInput, match="lights must be"):
        train_image_ridge(crops, np.zeros((m, k)), rot, targets, np.arange(m) // 2, basis, mean,
                          np.eye(k), np.zeros(k), "key", lights=lights[:, :1])

    # the statistics are accumulated in blocks of renders: many small blocks give the same model
    monkeypatch.setattr(image_regressor, "STATS_BLOCK", 7)
    blocked = train_image_ridge(crops, np.zeros((m, k)), rot, targets, np.arange(m) // 2, basis, mean,
                                np.eye(k), np.zeros(k), "key", lights=lights)
    assert blocked.alpha == reg.alpha and blocked.correction_limit == pytest.approx(reg.correction_limit)
    np.testing.assert_allclose(blocked.weights, reg.weights, rtol=1e-7, atol=1e-9)
    assert blocked.cv_rms_mm == pytest.approx(reg.cv_rms_mm)


def test_light_map_reads_the_side_the_light_comes_from():
    """Crops shaded from around the face (a light at 37 degrees from the camera, turned about it):
    the map recovers the direction on unseen crops, and a mirrored crop's light is the mirrored
    light.  (Standardised pixels keep the side the shade falls on, not its strength.)"""
    from generators.photo.image_regressor import CROP_PX, train_light_map, light_features

    rng = np.random.default_rng(5)
    yy, xx = (np.mgrid[:CROP_PX, :CROP_PX] - CROP_PX / 2) / (CROP_PX / 2)

    def crops(lights):
        out = []
        for lx, ly in lights:
            shade = 140 + 80 * (lx * xx - ly * yy) + rng.normal(0, 12, xx.shape)   # image y points down
            out.append(np.clip(shade, 0, 255).astype(np.uint8))
        return np.stack(out)

    def around(angles):
        return 0.6 * np.column_stack([np.cos(angles), np.sin(angles)])

    train = around(rng.uniform(0, 2 * np.pi, 200))
    weights = train_light_map(crops(train), train)
    test = around(np.array([3.0, 1.6, 5.5]))
    test_crops = crops(test)
    estimate = np.stack([light_features(c) @ weights for c in test_crops])
    np.testing.assert_allclose(estimate, test, atol=0.1)
    mirrored = np.stack([light_features(c[:, ::-1]) @ weights for c in test_crops])
    np.testing.assert_allclose(mirrored, test * [-1, 1], atol=0.1)


def test_update_brings_a_trained_map_to_new_renders_and_keeps_the_old(monkeypatch):
    """The toy task again: a map trained on centred blobs fails on blobs moved 8 px to the side
    (a new set-up); updated towards it with a fifth as many crops, most of them moved, it reads
    the new set-up and still the old one (``benchmarks/photo_random.py`` updates the stored model
    so, with old-style renders among the new ones)."""
    from generators.photo import image_regressor
    from generators.photo.image_regressor import (CROP_PX, pixel_features, train_image_ridge,
                                                  update_image_ridge)

    monkeypatch.setattr(image_regressor, "PIXELS", 16)
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[:CROP_PX, :CROP_PX] - CROP_PX / 2

    def blobs(widths, shift):
        return np.stack([np.where(((xx - shift) / (25 + 10 * w)) ** 2 + (yy / 40) ** 2 < 1, 200, 40)
                         for w in widths]).astype(np.uint8)

    k = 2
    basis = np.zeros((3 * 6, k))
    basis[0, 0] = basis[4, 1] = 1e-3
    basis[6, 0] = -1e-3
    mean = rng.normal(0, 0.05, (6, 3))

    def data(m, shift):
        w = rng.uniform(-1, 1, m)
        return blobs(w, shift), np.column_stack([w, np.zeros(m)])

    old_crops, old_t = data(300, 0.0)
    new_crops, new_t = data(45, 8.0)
    again_crops, again_t = data(15, 0.0)
    new_crops, new_t = np.concatenate([new_crops, again_crops]), np.vstack([new_t, again_t])
    prior = train_image_ridge(old_crops, np.zeros((300, k)), np.tile(np.eye(3), (300, 1, 1)), old_t,
                              np.arange(300) // 2, basis, mean, np.eye(k), np.zeros(k), "key",
                              lights=np.zeros((300, 2)))
    upd = update_image_ridge(prior, new_crops, np.zeros((60, k)), np.tile(np.eye(3), (60, 1, 1)), new_t,
                             np.arange(60) // 2, basis, mean, lights=np.zeros((60, 2)), alphas=(1.0, 10.0, 100.0))
    assert upd.n_train == 360 and upd.alpha in (1.0, 10.0, 100.0) and upd.topology_key == "key"

    def error(reg, crops, t):
        pred = np.stack([reg.correction(pixel_features(c, np.zeros(k), np.zeros(3), reg.light(c))) for c in crops])
        return float(np.sqrt(np.mean((pred[:, 0] - t[:, 0]) ** 2)))

    test_new, t_new = data(100, 8.0)
    test_old, t_old = data(100, 0.0)
    spread = float(np.sqrt(np.mean(t_new[:, 0] ** 2)))   # predicting 0: the mean face
    # measured: the prior 0.50 of the spread on the moved blobs, updated 0.015; on the old 0.008 / 0.024
    assert error(prior, test_new, t_new) > 0.25 * spread
    assert error(upd, test_new, t_new) < 0.5 * error(prior, test_new, t_new)
    assert error(upd, test_old, t_old) < 0.2 * spread
    with pytest.raises(BadInput, match="need matching"):
        update_image_ridge(prior, new_crops[:5], np.zeros((60, k)), np.tile(np.eye(3), (60, 1, 1)), new_t,
                           np.arange(60) // 2, basis, mean, lights=np.zeros((60, 2)))
    with pytest.raises(BadInput, match="alphas must be"):
        update_image_ridge(prior, new_crops, np.zeros((60, k)), np.tile(np.eye(3), (60, 1, 1)), new_t,
                           np.arange(60) // 2, basis, mean, lights=np.zeros((60, 2)), alphas=(-1.0,))
    with pytest.raises(BadInput, match="prior_scales must be"):
        update_image_ridge(prior, new_crops, np.zeros((60, k)), np.tile(np.eye(3), (60, 1, 1)), new_t,
                           np.arange(60) // 2, basis, mean, lights=np.zeros((60, 2)), prior_scales=(2.0,))
