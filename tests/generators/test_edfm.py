"""EDFM on vertex positions (Blanz & Vetter 1999)."""
import numpy as np

from generators import caricaturize
from generators.alignment import fit_rigid
from generators.quality import distinctiveness

from .conftest import random_rotation


def test_factor_one_returns_the_input(face_set, faces_of_study):
    x = faces_of_study[1][0]
    np.testing.assert_allclose(caricaturize("edfm", x, face_set=face_set, factor=1.0), x, atol=1e-9)
    near = caricaturize("edfm", x, face_set=face_set, factor=1.0 + 1e-9)
    assert np.abs(near - x).max() < 1e-9


def test_scores_scale_with_the_factor(face_set, faces_of_study):
    stats = face_set.stats
    x = faces_of_study[1][4]
    frame = fit_rigid(x, stats.mean)          # the frame EDFM works in
    t = stats.scores(frame.apply(x))
    for factor in (0.0, 0.5, 2.5):
        y = caricaturize("edfm", x, face_set=face_set, factor=factor)
        ty = stats.scores(frame.apply(y))
        np.testing.assert_allclose(ty, factor * t, atol=1e-5 * np.abs(t).max())


def test_distinctiveness_grows_with_the_factor(face_set, faces_of_study):
    for x in faces_of_study[1][:4]:
        d = [distinctiveness(caricaturize("edfm", x, face_set=face_set, factor=f), face_set)
             for f in (1.0, 1.5, 2.0, 3.0)]
        m = [e["mahalanobis"] for e in d]
        r = [e["distance_from_mean"] for e in d]
        assert np.all(np.diff(m) > 0) and np.all(np.diff(r) > 0), (m, r)
        assert np.isclose(m[2] / m[0], 2.0, rtol=1e-2)   # up to the re-alignment


def test_equivariant_under_rotation_and_translation(face_set, faces_of_study):
    x = faces_of_study[1][5]
    R = random_rotation(1)
    t = np.array([0.1, 2.0, -0.5])
    base = caricaturize("edfm", x, face_set=face_set, factor=2.0)
    moved = caricaturize("edfm", x @ R.T + t, face_set=face_set, factor=2.0)
    np.testing.assert_allclose(moved, base @ R.T + t, atol=1e-9)
