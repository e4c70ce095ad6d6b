"""Facial Deformation Tables: fit quality, the strength parameter, regions, frames."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from caristudy_common.errors import BadInput
from generators.expressions import EXPRESSIONS, REGION_NAMES, express, load_tables
from generators.expressions import fdt, fit, recipes, targets
from generators.expressions.frame import face_frame, find_openings
from generators.faces import FaceSet, load_face_model, study_faces

# Bounds on the fit residual |fit - target| / |target - neutral| (measured:
# template 0.11-0.21, held-out identities 0.15-0.25; see docs/expressions.md).
MAX_RELATIVE_RESIDUAL_TEMPLATE = 0.25
MAX_RELATIVE_RESIDUAL_HELDOUT = 0.30
MAX_ERROR_MM = 6.0


@pytest.fixture(scope="module")
def model():
    return load_face_model()


@pytest.fixture(scope="module")
def neutral(model):
    return model.fine(model.template)


@pytest.fixture(scope="module")
def identities():
    return study_faces(3)[1]


@pytest.fixture(scope="module")
def tables():
    return load_tables()


@pytest.fixture(scope="module")
def regions():
    return fdt.builtin_regions()


def relative_residual(tables, expression, x0, x1, regions):
    r = fit.residuals(tables, expression, x0[None], x1[None], regions)
    return r["relative_rms"], r["max_error_mm"]


@pytest.mark.parametrize("expression", EXPRESSIONS)
def test_tables_reproduce_their_targets_on_the_template(expression, model, neutral, tables, regions):
    truth = neutral + targets.expression_offsets_fine(expression)
    rel, max_err = relative_residual(tables, expression, neutral, truth, regions)
    assert rel < MAX_RELATIVE_RESIDUAL_TEMPLATE
    assert max_err < MAX_ERROR_MM
    # the stored report says the same
    stored = tables.meta["expressions"][expression]["residual"]["template"]["relative_rms"]
    assert rel == pytest.approx(stored, rel=1e-6)
    # and the table explains most of the motion: far better than no motion (residual 1)
    moved = express(neutral, expression, 1.0)
    assert np.linalg.norm(moved - truth) < 0.3 * np.linalg.norm(truth - neutral)


def test_tables_generalise_to_identities_they_were_not_fitted_on(tables, regions):
    for expression in EXPRESSIONS:
        x0, x1 = fit.training_pairs(expression, 3, seed=999, include_template=False)
        r = fit.residuals(tables, expression, x0, x1, regions)
        assert r["relative_rms"] < MAX_RELATIVE_RESIDUAL_HELDOUT, expression
        assert r["max_error_mm"] < MAX_ERROR_MM, expression


def test_refitting_reproduces_the_stored_table(tables, regions):
    x0, x1 = fit.training_pairs("happy", fdt.TRAIN_IDENTITIES, fdt.TRAIN_SEED)
    d = fit.fit_expression(x0, x1, regions)
    np.testing.assert_allclose(d, tables.displacement["happy"], atol=1e-8)


@pytest.mark.parametrize("expression", EXPRESSIONS + ("neutral", "smile"))
def test_strength_zero_returns_the_input_exactly(expression, identities):
    v = identities[0]
    out = express(v, expression, 0.0)
    assert np.array_equal(out, v)
    assert out is not v
    # also for a face far from the built-in pose and scale
    moved = Rotation.from_euler("xyz", [20, -35, 10], degrees=True).apply(v) * 7.0 + [3.0, -1.0, 2.0]
    assert np.array_equal(express(moved, expression, 0), moved)


def test_strength_is_monotonic(neutral, identities):
    ts = np.linspace(0.0, 2.0, 9)
    for v in (neutral, identities[1]):
        openings = find_openings(neutral, load_face_model().faces)
        for expression in EXPRESSIONS:
            moved = [express(v, expression, t) for t in ts]
            rms = [np.sqrt(np.mean(np.sum((m - v) ** 2, axis=1))) for m in moved]
            assert np.all(np.diff(rms) > 0), expression
        # feature measures move one way: a smile lifts the mouth corners, surprise opens the mouth
        frame = face_frame(v, openings)
        mouth = openings.mouth
        corners = mouth[np.argsort(frame.to_frame(v[mouth])[:, 0])[[0, -1]]]
        lift = [frame.to_frame(express(v, "happy", t)[corners])[:, 1].mean() for t in ts]
        assert np.all(np.diff(lift) > 0)
        opening = [np.ptp(frame.to_frame(express(v, "surprise", t)[mouth])[:, 1]) for t in ts]
        assert np.all(np.diff(opening) > 0)
        sad_corners = [frame.to_frame(express(v, "sad", t)[corners])[:, 1].mean() for t in ts]
        assert np.all(np.diff(sad_corners) < 0)


def test_express_is_the_interpolated_table_of_eqs_5_and_6(identities, tables, regions):
    v = identities[2]
    for t in (0.5, 1.0, 1.7):
        a = fdt.evaluate_table(v, tables.table("anger", t), regions)
        np.testing.assert_allclose(a, express(v, "anger", t), atol=1e-12)
    # t = 0 is the identity table, t = 1 the stored FDT
    ident = tables.table("fear", 0.0)
    assert np.allclose(ident, fdt.IDENTITY_TABLE[None])
    assert np.allclose(tables.table("fear", 1.0) - fdt.IDENTITY_TABLE[None], tables.displacement["fear"])


def test_tables_act_in_the_face_frame(identities):
    v = identities[1]
    rot = Rotation.from_euler("xyz", [15, 40, -5], degrees=True)
    scale, shift = 3.5, np.array([0.2, -4.0, 1.0])

    def similar(x):
        return rot.apply(x) * scale + shift

    for expression in ("happy", "surprise"):
        np.testing.assert_allclose(express(similar(v), expression, 1.3), similar(express(v, expression, 1.3)),
                                   atol=1e-9)


def test_bad_input_is_refused(neutral):
    with pytest.raises(BadInput, match="unknown expression 'grin'"):
        express(neutral, "grin", 1.0)
    for t in (-0.1, fdt.MAX_STRENGTH + 0.5, float("nan"), "strong"):
        with pytest.raises(BadInput, match="strength"):
            express(neutral, "happy", t)
    with pytest.raises(BadInput, match="vertices"):
        express(neutral[:100], "happy", 1.0)
    bad = neutral.copy()
    bad[3, 1] = np.inf
    with pytest.raises(BadInput, match="non-finite"):
        express(bad, "happy", 1.0)


def test_aliases_name_the_same_expression(neutral):
    assert np.array_equal(express(neutral, "smile", 1.2), express(neutral, "happy", 1.2))
    assert np.array_equal(express(neutral, "neutral", 1.2), neutral)


def test_sixteen_smooth_regions(model, neutral, regions):
    w = regions.weights
    assert w.shape == (model.n_vertices, 16) and len(REGION_NAMES) == 16
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(np.bincount(regions.labels, minlength=16) > 20)
    # smooth: a weight changes by at most ~|edge| / sigma along an edge (a hard
    # border would jump by 1 on the shortest edge)
    e = np.concatenate([model.faces[:, [0, 1]], model.faces[:, [1, 2]], model.faces[:, [2, 0]]])
    u = face_frame(neutral, regions.openings).to_frame(neutral)
    length = np.linalg.norm(u[e[:, 0]] - u[e[:, 1]], axis=1)
    jump = np.abs(w[e[:, 0]] - w[e[:, 1]]).max(axis=1)
    assert np.max(jump / length) * fdt.BLEND_SIGMA < 1.0
    assert jump[length < np.median(length)].max() < 0.25
    # every region is the strongest weight somewhere deep inside it (near 1)
    assert np.all(w.max(axis=0) > 0.95)
    # left and right regions mirror each other on the symmetric template
    from scipy.spatial import cKDTree

    side = np.abs(u[:, 0]) > 1e-6                         # midline vertices tie between sides
    dist, mirror = cKDTree(u).query(u * [-1.0, 1.0, 1.0])
    assert dist[side].max() < 1e-9
    swap = {i: REGION_NAMES.index(n.replace("_left", "_right")) if n.endswith("_left") else
            REGION_NAMES.index(n.replace("_right", "_left")) if n.endswith("_right") else i
            for i, n in enumerate(REGION_NAMES)}
    mirrored = np.array([swap[int(i)] for i in regions.labels[mirror]])
    assert np.mean(mirrored[side] == regions.labels[side]) > 0.995
    for i, name in enumerate(REGION_NAMES):
        if name.endswith("_left"):
            assert u[regions.labels == i, 0].mean() > 0.2


def test_lips_stay_apart_across_the_mouth_slit(neutral, regions):
    mouth = regions.openings.mouth
    u = face_frame(neutral, regions.openings).to_frame(neutral)
    middle = mouth[np.abs(u[mouth, 0]) < 0.3]
    labels = regions.labels[middle]
    upper = u[middle, 1] > 0.5 * (u[middle, 1].max() + u[middle, 1].min())
    assert 5 < upper.sum() < len(middle) - 5
    assert np.all(labels[upper] == REGION_NAMES.index("upper_lip"))
    assert np.all(labels[~upper] == REGION_NAMES.index("lower_lip"))


def test_another_topology_gets_its_own_regions(model):
    """A user face set in another topology (here the coarse mask) works too."""
    coarse = model.template * 0.1
    members = np.stack([coarse, coarse * 1.02])
    rest = np.tile([0.0, 0.0, 0.0, 1.0], (len(coarse), 1))
    face_set = FaceSet(members, model.coarse_faces, rest, np.zeros(0, dtype=np.int64))
    assert np.array_equal(express(coarse, "happy", 0.0, face_set=face_set), coarse)
    out = express(coarse, "happy", 1.0, face_set=face_set)
    # the coarse mask's vertices are the fine mask's even vertices (Loop keeps them,
    # smoothed): the smile lifts the same mouth corners by a similar amount
    openings = find_openings(coarse, model.coarse_faces)
    mouth = openings.mouth
    corners = mouth[np.argsort(coarse[mouth, 0])[[0, -1]]]
    assert np.all(out[corners, 1] - coarse[corners, 1] > 0.004)
    with pytest.raises(BadInput, match="topology"):
        express(model.fine(model.template), "happy", 1.0, face_set=face_set)


def test_recipes_use_existing_targets():
    for expression in EXPRESSIONS:
        weights = recipes.target_weights(expression)
        assert weights
        for name in weights:
            assert targets.faceunit_path(name).exists(), name
    assert "AU6" in recipes.EXPRESSION_RECIPES["happy"] and "AU12" in recipes.EXPRESSION_RECIPES["happy"]
    assert set(recipes.EXPRESSION_RECIPES["surprise"]) == {"AU1", "AU2", "AU5", "AU26"}


def test_exaggeration_keeps_the_surface_mostly_unfolded(model, identities):
    def normals(v):
        t = v[model.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    v = identities[0]
    for expression in EXPRESSIONS:
        flipped = np.einsum("ij,ij->i", normals(v), normals(express(v, expression, 1.5))) < 0
        assert flipped.mean() < 0.01, expression
