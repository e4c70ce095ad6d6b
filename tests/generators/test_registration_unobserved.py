"""Registration where the scan is silent: the PCA prior's posterior mean, never free extrapolation.

Scans of held-out identities cut above the brows (the top 8 % / 15 % of the
mask's triangles removed, remeshed, millimetres) came back as coneheads (26-31
cm tall for 12 cm scans): the unobserved forehead was the PCA fit's free
extrapolation.  The end-to-end checks register such scans and a whole head
with ears, neck and scalp, and compare them with the faces they were made
from; the pure checks test the posterior and the blend on exact data.
"""
from __future__ import annotations

import numpy as np
import pytest

from generators import registration as reg
from generators.photo.landmarks import mediapipe_available

HELD_OUT_SEED = 20261          # as test_registration.py: the population is seed 1, the study seed 0
WHOLE_MAX = 0.005              # of the truth's extent, median (the acceptance figure)
EXTENT_RATIO_MAX = 0.15        # no registered face more than 15 % taller or wider than its truth

needs_mediapipe = pytest.mark.skipif(not mediapipe_available(),
                                     reason="registration places landmarks with MediaPipe")


@pytest.fixture(scope="module")
def template():
    from stimuli.registration import builtin_template

    return builtin_template()


@pytest.fixture(scope="module")
def held_out():
    from generators.faces import load_face_model, sampling

    model = load_face_model()
    identities = sampling.sample_identities(model, 2, seed=HELD_OUT_SEED)
    return model, identities, sampling.identity_vertices(identities, model)


def _below(vertices, fraction):
    """All vertices but the highest ``fraction`` of them."""
    return vertices[:, 1] < np.quantile(vertices[:, 1], 1.0 - fraction)


def test_the_posterior_predicts_the_unobserved_forehead_better_than_the_mean_face(template, held_out):
    (face_set, tpl), (_, _, truths) = template, held_out
    for truth in truths:
        observed = _below(truth, 0.3)
        post = reg.posterior_mean(truth, observed, tpl)
        err = reg.truth_errors(post, truth, face_set.faces, observed, tpl.mean)
        # measured 0.48x and 0.59x the mean face's error (1.58 / 3.32 mm, 1.70 / 2.90 mm): bound 0.75x
        assert err["unobserved_mm"] < 0.75 * err["mean_face_unobserved_mm"], err
    # nothing observed: the mean face
    assert np.array_equal(reg.posterior_mean(truths[0], np.zeros(len(truths[0]), bool), tpl), tpl.mean)


def test_the_posterior_does_not_take_the_pose_as_shape(template, held_out):
    """A millimetre of offset and a degree of pitch of the observed part, taken up as shape,
    swung the unobserved forehead by centimetres: the posterior moves with the data instead."""
    from scipy.spatial.transform import Rotation

    (_, tpl), (_, _, truths) = template, held_out
    truth = truths[0]
    observed = _below(truth, 0.3)
    rot = Rotation.from_euler("x", 1.0, degrees=True).as_matrix()
    moved = truth @ rot.T + [0.001, -0.002, 0.001]
    post, post_moved = reg.posterior_mean(truth, observed, tpl), reg.posterior_mean(moved, observed, tpl)
    gap = np.linalg.norm(post @ rot.T + [0.001, -0.002, 0.001] - post_moved, axis=1)
    assert gap.max() < 1e-6, gap.max()   # measured 6e-10 m


def test_the_blend_keeps_the_fit_where_observed_and_fades_to_the_prior(template, held_out):
    (_, tpl), (_, _, truths) = template, held_out
    fit = truths[0]
    prior = tpl.mean
    observed = _below(fit, 0.5)
    out = reg.blend_unobserved(fit, prior, observed, tpl)
    assert np.array_equal(out[observed], fit[observed])
    # continuous at the border: no edge stretches by more than it does in the fit or the prior
    f = tpl.faces
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    length = np.linalg.norm(out[edges[:, 0]] - out[edges[:, 1]], axis=1)
    longest = np.maximum(np.linalg.norm(fit[edges[:, 0]] - fit[edges[:, 1]], axis=1),
                         np.linalg.norm(prior[edges[:, 0]] - prior[edges[:, 1]], axis=1))
    assert (length < longest + 0.002).all()   # measured at most 0.87 mm longer
    # 15 edge rings from the observed part the face is the prior's: on a chain the offset
    # decays by 0.8 a ring (BLEND_SCREENING 0.05), 0.035 after 15
    near = observed.copy()
    adjacency = tpl.membrane() != 0
    for _ in range(15):
        near |= adjacency @ near
    offset = np.linalg.norm(fit - prior, axis=1)[observed].max()
    far = np.abs(out[~near] - prior[~near]).max()
    assert far < 0.05 * offset


def test_observed_vertices_of_a_scan_with_a_cut_and_a_hole(template, held_out):
    """The mask itself as a scan, cut above the brows and with a hole: vertices above the cut
    and in the hole are unobserved, the rest observed."""
    (face_set, tpl), (_, _, truths) = template, held_out
    truth = truths[0]
    f = face_set.faces
    cut = truth[f][:, :, 1].max(axis=1) < truth[:, 1].max() - 0.2 * np.ptp(truth[:, 1])
    centre = truth[np.argmin(np.linalg.norm(truth - np.median(truth, axis=0), axis=1))]
    hole = (np.linalg.norm(truth[f] - centre, axis=2) < 0.01).any(axis=1)
    scan = reg.ScanSurface.of(truth, f[cut & ~hole])
    observed = reg.observed_vertices(truth, scan, tpl)
    used = np.zeros(len(truth), bool)
    used[f[cut & ~hole]] = True
    assert not observed[~used].any()
    # the scan's vertices farther than OBSERVED_ERODE_DISTANCE from its open border (the cut, the
    # hole, the mask's own eyes and mouth) and from where it has nothing: pairs on a border do not pull
    from scipy.spatial import cKDTree

    silent = ~used | reg.boundary_vertex_mask(f[cut & ~hole], len(truth))
    gap, _ = cKDTree(truth[silent]).query(truth)
    assert np.array_equal(observed, ~silent & (gap > reg.OBSERVED_ERODE_DISTANCE))


@pytest.fixture(scope="module")
def registered_scans(template, held_out):
    """(fraction, identity index, Registration, truth) of each cut scan: only
    ``register_scan`` and the scan's making (``cut_top``, ``remesh``) are used."""
    from stimuli.registration import FrontalRenderer

    face_set, tpl = template
    _, _, truths = held_out
    out = []
    with FrontalRenderer() as render:
        for fraction in (0.08, 0.15):
            for i, truth in enumerate(truths):
                v, f = reg.cut_top(truth, face_set.faces, fraction)
                v, f = reg.remesh(v, f, 8000)
                r = reg.register_scan(v * 1000.0, f, tpl, render, name=f"id{i + 1} cut {fraction:.0%}")
                out.append((fraction, i, r, truth))
    return out


@pytest.fixture(scope="module")
def registered_cuts(template, registered_scans):
    face_set, tpl = template
    return [(fraction, i, r, reg.truth_errors(r.vertices, truth, face_set.faces, r.observed, tpl.mean))
            for fraction, i, r, truth in registered_scans]


@needs_mediapipe
def test_a_cut_scan_registers_no_taller_than_its_truth(registered_scans):
    """Through ``register_scan`` alone (no helper of the fix): a face cut above the brows
    comes back at most 15 % taller than the face it was cut from.  The coneheads of
    before were up to x1.26 as tall; measured now x0.98-1.03."""
    for fraction, i, r, truth in registered_scans:
        # the registered face is in metres, in the face set's frame (y up), as the truth
        height = np.ptp(r.vertices[:, 1]) / np.ptp(truth[:, 1])
        assert height <= 1.0 + EXTENT_RATIO_MAX, (fraction, i, height)


@needs_mediapipe
def test_scans_cut_above_the_brows_are_no_coneheads(registered_cuts):
    """The issue's acceptance figures.  Measured: whole 0.044-0.082 % of the extent, heights
    x0.98-1.03, widths x0.98-1.00, the unobserved part 0.7-1.6 mm against the mean face's
    2.7-3.1 mm.  Before the posterior the same kind of scans came back x0.72-1.26 as tall as
    their truth, the unobserved part worse than the mean face's in five of six."""
    for fraction, i, r, err in registered_cuts:
        print(f"id{i + 1} cut {fraction:.0%}: {err}")
        assert err["whole_fraction"] < WHOLE_MAX, (fraction, i, err)
        assert abs(err["height_ratio"] - 1.0) <= EXTENT_RATIO_MAX, (fraction, i, err)
        assert abs(err["width_ratio"] - 1.0) <= EXTENT_RATIO_MAX, (fraction, i, err)
        assert err["unobserved_mm"] <= err["mean_face_unobserved_mm"], (fraction, i, err)


@needs_mediapipe
def test_the_report_says_what_the_scan_does_not_observe(registered_cuts):
    for fraction, _, r, err in registered_cuts:
        row = r.summary()
        assert row["observed_fraction"] == pytest.approx(err["observed_fraction"])
        assert 0.4 < row["observed_fraction"] < 0.95   # measured 0.59-0.74
        # the unobserved part's distance to the mean face, in the scan's millimetres
        assert 0.0 < row["unobserved_to_mean"] < 20.0   # the sheets showed 2.1-3.0 mm
        assert row["unobserved_to_mean_fraction"] == pytest.approx(row["unobserved_to_mean"] / row["extent"])


@needs_mediapipe
def test_a_whole_head_with_ears_neck_and_scalp_registers_to_the_mask(template, held_out):
    from stimuli.registration import FrontalRenderer

    face_set, tpl = template
    model, identities, truths = held_out
    v, f = reg.head_scan(identities[0], model)
    with FrontalRenderer() as render:
        r = reg.register_scan(v * 1000.0, f, tpl, render, name="head.obj")
    err = reg.truth_errors(r.vertices, truths[0], face_set.faces, r.observed, tpl.mean)
    print(err, r.summary()["coverage"])
    assert r.units == "millimetres"
    assert err["whole_fraction"] < WHOLE_MAX, err   # measured 0.062 %, heights and widths x1.00
    assert abs(err["height_ratio"] - 1.0) <= EXTENT_RATIO_MAX and abs(err["width_ratio"] - 1.0) <= EXTENT_RATIO_MAX
    # the scalp, ears and neck lie beyond the mask: only part of the scan is fitted
    assert r.coverage < 0.7                     # measured 0.54 of the head's vertices
    assert err["observed_fraction"] > 0.7       # measured 0.82 of the mask
