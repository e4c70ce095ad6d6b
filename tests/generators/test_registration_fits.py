"""The registration's two fits on their own (no MediaPipe, no renderer): the PCA fit
(:func:`generators.registration.fit_pca`) and the non-rigid ICP
(:func:`generators.registration.fit_nonrigid`), on a held-out face of the face
set used as its own scan, with their knobs (RegistrationOptions) swept where
the outcome is known exactly.
"""
from __future__ import annotations

import numpy as np
import pytest

from generators import registration as reg

HELD_OUT_SEED = 20261   # as test_registration.py: the population is seed 1, the study seed 0


@pytest.fixture(scope="module")
def face():
    from generators.faces import load_face_model, sampling
    from stimuli.registration import builtin_template

    face_set, tpl = builtin_template()
    model = load_face_model()
    truth = sampling.identity_vertices(sampling.sample_identities(model, 1, seed=HELD_OUT_SEED), model)[0]
    return face_set.faces, tpl, truth


def _error(v, truth):
    return float(np.linalg.norm(v - truth, axis=1).mean())


def test_the_pca_fit_recovers_a_face_from_its_own_surface(face):
    faces, tpl, truth = face
    scan = reg.ScanSurface.of(truth, faces)
    v, moved, lm_target, transform = reg.fit_pca(scan, tpl.landmark_matrix @ truth, tpl.landmark_weights, tpl)
    # measured 0.55 mm mean vertex error against the mean face's 4.6 mm: bound 1.0 mm and 0.2x
    assert _error(v, truth) < 1e-3 and _error(v, truth) < 0.2 * _error(tpl.mean, truth)
    # the scan was already in the template's frame: the re-alignment stays small (measured 0.007)
    assert np.abs(transform - np.eye(4)).max() < 0.02
    assert np.allclose(moved.vertices, truth @ transform[:3, :3].T + transform[:3, 3])
    assert np.allclose(lm_target, tpl.landmark_matrix @ truth @ transform[:3, :3].T + transform[:3, 3])


def test_a_strong_prior_keeps_the_pca_fit_at_the_mean_face(face):
    faces, tpl, truth = face
    scan = reg.ScanSurface.of(truth, faces)
    strong = reg.RegistrationOptions(pca_prior=1e3)   # the default is 1e-6
    v = reg.fit_pca(scan, tpl.landmark_matrix @ truth, tpl.landmark_weights, tpl, options=strong)[0]
    assert _error(v, tpl.mean) < 1e-6   # measured 6e-8 m


@pytest.mark.parametrize("how", ["far", "no pairs"])
def test_where_nothing_pulls_the_nonrigid_fit_keeps_its_start(face, how):
    """No landmark weight and no kept pair (the scan a metre away, or pairs no farther
    than 0 m): the displacement relaxes to zero, the result is the start exactly."""
    faces, tpl, truth = face
    shift, options = ((1.0, reg.DEFAULT_OPTIONS) if how == "far"
                      else (0.0, reg.RegistrationOptions(pair_max_distance=0.0)))
    scan = reg.ScanSurface.of(truth + [shift, 0.0, 0.0], faces)
    v = reg.fit_nonrigid(tpl.mean, scan, tpl.landmark_matrix @ truth, np.zeros(len(tpl.landmark_weights)),
                         tpl, stiffness=(1.0,), steps=1, options=options)
    assert np.array_equal(v, tpl.mean)


def test_one_nonrigid_step_pulls_the_mean_face_onto_the_scan(face):
    faces, tpl, truth = face
    scan = reg.ScanSurface.of(truth, faces)
    v = reg.fit_nonrigid(tpl.mean, scan, tpl.landmark_matrix @ truth, tpl.landmark_weights, tpl,
                         stiffness=(1.0,), steps=1)
    # measured 3.1 mm mean vertex error after one step, 0.68x the mean face's 4.6 mm: bound 0.8x
    assert _error(v, truth) < 0.8 * _error(tpl.mean, truth)
