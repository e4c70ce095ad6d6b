"""The paper's rule-based method: gradient-PCA curvature module, kNN
proportion module, regional knobs, presets of Table 1."""
import numpy as np
import pytest
from sklearn.neighbors import KNeighborsRegressor

from caristudy_common.errors import BadInput
from generators import caricaturize, method_params, operators as op, resolve_params
from generators.curvature_pca import fit_curvature_model
from generators.geo import GEO_REGIONS, geo_model
from generators.quality import distinctiveness

from .conftest import random_rotation

TABLE_1 = {  # the paper's Table 1, typed in from the paper
    "geo1": {"curvature": (0.5, 0, 0, 0, 4), "proportion": (1, 0.5, 0.75, 0, 0.75)},
    "geo2": {"curvature": (0, 0, 3, 2, 8), "proportion": (0, 1.75, 0, 0, 0)},
}


def table_values(preset):
    return {f"{module}_{region}": float(v) for module, row in TABLE_1[preset].items()
            for region, v in zip(("eyes", "nose", "mouth", "rest", "full"), row)}


@pytest.fixture(scope="module")
def model(face_set):
    return geo_model(face_set)


def test_presets_are_table_1(face_set, faces_of_study, model):
    x = faces_of_study[1][0]
    for preset in ("geo1", "geo2"):
        expected = table_values(preset)
        defaults = {p.name: p.default for p in method_params(preset)}
        assert {k: defaults[k] for k in expected} == expected
        assert defaults["k"] == 40
        resolved = resolve_params("geo", preset=preset)
        assert {k: resolved[k] for k in expected} == expected
        np.testing.assert_array_equal(caricaturize(preset, x, face_set=face_set),
                                      caricaturize("geo", x, face_set=face_set, **expected))
    # a preset is a starting point: --set overrides it
    assert resolve_params("geo1", {"curvature_full": "2"})["curvature_full"] == 2.0


def test_curvature_factor_is_the_papers_formula(face_set, faces_of_study, model):
    """t' = t * max(f * sigma, 1) with f the knob itself: f = 1 changes no
    score (the input back), f = 2 doubles the first component's score; the
    gain multiplies f and defaults to 1."""
    x = faces_of_study[1][1]
    np.testing.assert_allclose(caricaturize("geo", x, face_set=face_set, curvature_full=1.0), x,
                               atol=1e-9)
    two = caricaturize("geo", x, face_set=face_set, curvature_full=2.0)
    assert np.abs(two - x).max() > 1e-4
    # the score changes of f = 2: (2 sigma - 1) t on the components with sigma > 1/2
    from generators.alignment import fit_rigid
    aligned = fit_rigid(x, face_set.stats.mean).apply(x)
    terms = model.curvature.coefficients(aligned, {"full": 2.0})
    (rows, dt), = terms
    j = model.curvature.names.index("full")
    lo = model.curvature.starts[j]
    sigma = model.curvature.sigma[lo:rows.stop]
    assert rows.start == lo and np.all(sigma > 0.5) and model.curvature.sigma[rows.stop] <= 0.5
    t = model.curvature.project[rows] @ aligned.ravel().astype(np.float32) - model.curvature.offset[rows]
    np.testing.assert_allclose(dt, (2.0 * sigma - 1.0) * t, rtol=1e-5, atol=1e-6 * np.abs(t).max())
    assert np.isclose(dt[0], t[0], rtol=1e-5)           # first component: t' = 2 t
    # the gain is explicit and neutral by default
    np.testing.assert_array_equal(two, caricaturize("geo", x, face_set=face_set, curvature_full=2.0,
                                                    curvature_gain=1.0))
    np.testing.assert_allclose(caricaturize("geo", x, face_set=face_set, curvature_full=4.0,
                                            curvature_gain=0.5), two, atol=1e-12)
    assert resolve_params("geo2")["curvature_gain"] == 1.0


def test_curvature_factor_via_the_command_line(face_set, faces_of_study, tmp_path):
    import json
    import subprocess
    import sys

    from generators.faces import read_mesh, write_mesh

    src = tmp_path / "in.ply"
    write_mesh(src, faces_of_study[1][3], face_set.faces)
    out = {}
    for f in ("1", "2"):
        dst = tmp_path / f"out{f}.ply"
        run = subprocess.run([sys.executable, "-m", "caristudy.cli", "generate", "--method", "geo",
                              "--set", f"curvature_full={f}", "--input", str(src), "--output", str(dst)],
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr
        assert json.loads(run.stdout)["params"]["curvature_full"] == float(f)
        out[f] = read_mesh(dst)[0]
    x = read_mesh(src)[0]
    assert np.abs(out["1"] - x).max() < 1e-9
    assert np.abs(out["2"] - x).max() > 1e-4


def test_all_knobs_zero_return_the_input(face_set, faces_of_study, model):
    x = faces_of_study[1][1]
    np.testing.assert_allclose(caricaturize("geo", x, face_set=face_set), x, atol=1e-9)
    near = caricaturize("geo", x, face_set=face_set, proportion_full=1e-9)
    assert np.abs(near - x).max() < 1e-9


def test_curvature_module_keeps_fixed_vertices_and_is_equivariant(face_set, faces_of_study, model):
    x = faces_of_study[1][2]
    knobs = {"curvature_full": 6.0, "curvature_mouth": 4.0}
    y = caricaturize("geo", x, face_set=face_set, **knobs)
    assert np.abs(y[face_set.border] - x[face_set.border]).max() < 1e-12
    assert np.abs(y - x).max() > 1e-3
    R = random_rotation(7)
    t = np.array([-0.3, 0.2, 1.0])
    knobs.update(proportion_nose=1.0)
    moved = caricaturize("geo", x @ R.T + t, face_set=face_set, **knobs)
    np.testing.assert_allclose(moved, caricaturize("geo", x, face_set=face_set, **knobs) @ R.T + t,
                               atol=1e-9)


def test_distinctiveness_grows_with_both_modules(face_set, faces_of_study, model):
    for x in faces_of_study[1][:3]:
        for name, values in (("curvature_full", (0, 2, 4, 8)), ("proportion_full", (0, 0.5, 1, 2))):
            d = [distinctiveness(caricaturize("geo", x, face_set=face_set, **{name: v}), face_set)
                 for v in values]
            m = [e["mahalanobis"] for e in d]
            r = [e["distance_from_mean"] for e in d]
            assert np.all(np.diff(m) > 0) and np.all(np.diff(r) > 0), (name, m, r)


def test_regional_knobs_act_regionally(face_set, faces_of_study, model):
    masks = {r: face_set.region_mask(r) for r in ("eyes", "nose", "mouth")}
    for x in faces_of_study[1][:3]:
        def moved(**knobs):
            m = np.linalg.norm(caricaturize("geo", x, face_set=face_set, **knobs) - x, axis=1)
            return {r: m[mask].mean() for r, mask in masks.items()}

        both = moved(curvature_nose=8.0, proportion_nose=1.75)
        assert both["nose"] > 3 * both["eyes"], both
        prop = moved(proportion_nose=1.75)
        assert prop["nose"] > 3 * prop["eyes"], prop
        # the curvature module rebuilds the whole mesh from its gradients, so
        # a regional change spreads further, but the region still leads
        curv = moved(curvature_nose=10.0)
        assert curv["nose"] > 2 * curv["eyes"], curv
        for region in masks:
            curv = moved(**{f"curvature_{region}": 10.0})
            assert curv[region] > 1.2 * max(curv[r] for r in masks if r != region), (region, curv)


def test_knn_matches_scikit_learn(face_set, faces_of_study, model):
    prop = model.proportion
    cars = prop.standardize(face_set.caricatures.vertices).reshape(len(face_set.caricatures), -1)
    for region in ("full", "nose"):
        w = np.repeat(prop.weights[prop.names.index(region)], 3)
        reg = KNeighborsRegressor(n_neighbors=40, metric="cosine", weights="distance",
                                  algorithm="brute").fit(cars * w, cars * w)
        for x in faces_of_study[1][:2]:
            s = prop.standardize(x).ravel()
            idx, wts = prop.neighbours(x, region, 40)
            ref_idx = reg.kneighbors((s * w)[None], return_distance=False)[0]
            assert set(idx) == set(ref_idx)
            # the cosine is taken in the population's principal subspace (99.9999 %
            # of its energy): the same neighbours, weights equal to ~1e-4
            expected = reg.predict((s * w)[None])[0]
            np.testing.assert_allclose(wts @ (cars[idx] * w), expected,
                                       atol=1e-4 * np.abs(expected).max())


def test_curvature_fit_equals_the_explicit_gradient_pca(face_set):
    """The vertex-domain fit against a PCA of the explicit (m, 9f) gradient matrix."""
    X = face_set.vertices[:25]
    f = face_set.faces
    nose = face_set.regions[f].mean(axis=1)[:, 1]
    fitted = fit_curvature_model(X, f, {"full": np.ones(len(f)), "nose": nose}, progress=False)
    E = op.edge_operator(f, face_set.n_vertices)
    G = np.stack([(E @ x).ravel() for x in X])
    mean, sd = G.mean(axis=0), G.std(axis=0, ddof=1)
    probe = face_set.vertices[700]
    g = (E @ probe).ravel()
    for j, w in enumerate((np.ones(len(f)), nose)):
        w9 = np.repeat(w, 9)
        _, S, Vt = np.linalg.svd((G - mean) / sd * w9, full_matrices=False)
        lo, hi = fitted.starts[j], fitted.starts[j + 1]
        np.testing.assert_allclose(fitted.sigma[lo:hi], S[:hi - lo] / S[0], rtol=1e-5)
        scores = ((g - mean) / sd * w9) @ Vt[:hi - lo].T
        ours = fitted.project[lo:hi].astype(float) @ probe.ravel() - fitted.offset[lo:hi]
        # principal directions are defined up to sign
        np.testing.assert_allclose(np.abs(ours), np.abs(scores), atol=1e-4 * np.abs(scores).max())


def test_bad_knobs_are_refused(face_set, faces_of_study):
    x = faces_of_study[1][0]
    with pytest.raises(BadInput, match="curvature_full"):
        caricaturize("geo", x, face_set=face_set, curvature_full=50)
    with pytest.raises(BadInput, match="unknown parameter"):
        caricaturize("geo1", x, face_set=face_set, curvature_chin=1)
    with pytest.raises(BadInput, match="k="):
        caricaturize("geo", x, face_set=face_set, proportion_full=1, k=5000)
    knobs = [p for p in method_params("geo") if p.name not in ("k", "curvature_gain")]
    assert len(knobs) == 2 * len(GEO_REGIONS) == 10
    with pytest.raises(BadInput, match="curvature_gain"):
        caricaturize("geo", x, face_set=face_set, curvature_gain=1.5)
    # the largest knob stays within the components the fit kept
    from generators.curvature_pca import MAX_FACTOR
    from generators.geo import MAX_CURVATURE
    assert MAX_CURVATURE <= MAX_FACTOR


def test_precomputed_reconstruction_equals_the_back_substitution(faces_of_study, model):
    from generators.curvature_pca import exaggerate_curvature

    x = faces_of_study[1][4]
    weights = {"full": 3.0, "mouth": 2.5, "eyes": 2.0}
    solved = exaggerate_curvature(x, model.curvature, model.solver, weights)
    fast = exaggerate_curvature(x, model.curvature, model.solver, weights, model.shifts)
    assert np.abs(solved - x).max() > 1e-3
    np.testing.assert_allclose(fast, solved, atol=1e-7)   # float32 shifts
