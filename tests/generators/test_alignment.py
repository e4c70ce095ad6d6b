"""generators.alignment: the one weighted Procrustes of the generators, its flags swept.

Like trimesh's ``test_procrustes``: known transforms (with and without
reflection, translation and scale) are recovered exactly when the flags
allow them, and the fit with a flag off is the best fit without that freedom
(it matches trimesh's own ``procrustes`` with the same flags).
"""
import itertools

import numpy as np
import pytest

from generators.alignment import fit_rigid, kabsch, procrustes, umeyama

FLAGS = list(itertools.product([False, True], repeat=3))   # reflection, translation, scale


def _random_rotation(rng, reflect=False):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q @ np.diag([1.0, 1.0, -1.0]) if reflect else q


def _cost(s, rot, t, a, b, w):
    return float((w * ((s * a @ rot.T + t - b) ** 2).sum(axis=1)).sum())


@pytest.mark.parametrize("reflection, translation, scale", FLAGS)
@pytest.mark.parametrize("weighted", [False, True])
def test_known_transforms_are_recovered_when_the_flags_allow_them(reflection, translation, scale, weighted):
    rng = np.random.default_rng(7)
    a = rng.normal(size=(40, 3))
    w = rng.uniform(0.2, 2.0, len(a)) if weighted else None
    for reflect in (False, True):
        rot = _random_rotation(rng, reflect)
        s_true = 1.7 if scale else 1.0
        t_true = rng.normal(size=3) if translation else np.zeros(3)
        b = s_true * a @ rot.T + t_true
        s, r, t = procrustes(a, b, w, reflection=reflection, translation=translation, scale=scale)
        assert np.isclose(np.linalg.det(r), -1.0 if (reflect and reflection) else 1.0)
        assert np.allclose(r @ r.T, np.eye(3))
        if reflect and not reflection:
            # a proper rotation cannot reach a mirror image: it fits, worse than exactly
            assert _cost(s, r, t, a, b, 1.0 if w is None else w) > 1e-3
            continue
        assert np.allclose(r, rot, atol=1e-10) and np.isclose(s, s_true) and np.allclose(t, t_true)
        if not scale:
            assert s == 1.0
        if not translation:
            assert np.array_equal(t, np.zeros(3))


@pytest.mark.parametrize("reflection, translation, scale", FLAGS)
@pytest.mark.parametrize("weighted", [False, True])
def test_with_a_freedom_off_the_fit_is_the_best_fit_without_it(reflection, translation, scale, weighted):
    """Noisy, mirrored, shifted and scaled data: no small change within the allowed freedoms
    lowers the weighted cost; without scale the answer is trimesh's ``procrustes`` (trimesh's
    scale is the ratio of the two sets' RMS sizes, not the least-squares one)."""
    from scipy.spatial.transform import Rotation
    from trimesh.registration import procrustes as trimesh_procrustes

    rng = np.random.default_rng(11)
    a = rng.normal(size=(60, 3))
    b = 0.6 * a @ _random_rotation(rng, reflect=True).T + [3.0, -1.0, 2.0] + rng.normal(0, 0.05, a.shape)
    w = rng.uniform(0.2, 2.0, len(a)) if weighted else np.ones(len(a))
    s, r, t = procrustes(a, b, w if weighted else None, reflection=reflection, translation=translation,
                         scale=scale)
    best = _cost(s, r, t, a, b, w)
    for _ in range(30):
        turn = Rotation.from_rotvec(rng.normal(0, 1e-3, 3)).as_matrix()
        s2 = s * (1 + rng.normal(0, 1e-3)) if scale else s
        t2 = t + rng.normal(0, 1e-3, 3) if translation else t
        assert _cost(s2, turn @ r, t2, a, b, w) > best
    if not scale and not weighted:
        matrix, _, _ = trimesh_procrustes(a, b, reflection=reflection, translation=translation, scale=False)
        assert np.allclose(matrix[:3, :3], r, atol=1e-9) and np.allclose(matrix[:3, 3], t, atol=1e-9)


def test_zero_weights_ignore_outliers():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(30, 3))
    rot = _random_rotation(rng)
    b = 2.0 * a @ rot.T + [1.0, 2.0, 3.0]
    b[:5] += rng.normal(0, 5.0, (5, 3))               # five wild points
    w = np.r_[np.zeros(5), np.ones(25)]
    s, r, t = umeyama(a, b, w)
    assert np.isclose(s, 2.0) and np.allclose(r, rot) and np.allclose(t, [1.0, 2.0, 3.0])
    assert not np.isclose(umeyama(a, b)[0], 2.0, rtol=1e-3)   # unweighted, the outliers pull


def test_only_the_weights_ratios_matter():
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    w = rng.uniform(0.1, 1.0, 20)
    for x, y in zip(procrustes(a, b, w), procrustes(a, b, 1000.0 * w)):
        assert np.allclose(x, y, atol=1e-12)


def test_kabsch_is_procrustes_without_scale_and_fit_rigid_agrees():
    rng = np.random.default_rng(9)
    a = rng.normal(size=(50, 3))
    b = 1.3 * a @ _random_rotation(rng).T + [0.5, 0.0, -2.0] + rng.normal(0, 0.01, a.shape)
    rot, t = kabsch(a, b)
    s, r, tt = procrustes(a, b, scale=False)
    assert s == 1.0 and np.array_equal(rot, r) and np.array_equal(t, tt)
    rigid = fit_rigid(a, b)
    assert np.allclose(rigid.apply(a), a @ rot.T + t, atol=1e-12)
    assert np.allclose(rigid.invert(rigid.apply(a)), a, atol=1e-12)


def test_degenerate_planar_points_give_a_proper_rotation():
    """Coplanar points: the cross-covariance has a zero singular value; the rotation stays proper."""
    a = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    rot = _random_rotation(np.random.default_rng(1))
    s, r, t = procrustes(a, a @ rot.T)
    assert np.isclose(np.linalg.det(r), 1.0) and np.allclose(a @ r.T + t, a @ rot.T)
