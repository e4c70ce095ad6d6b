"""Sela et al. 2015: a dense reference implementation, neutral parameter,
fixed vertices, equivariance, monotonic distinctiveness, any mesh."""
import numpy as np
import pytest
import trimesh

from caristudy_common.errors import BadInput
from generators import caricaturize
from generators import operators as op
from generators import sela as sela_module
from generators.quality import distinctiveness
from generators.sela import sela

from .conftest import bumpy_grid, random_rotation


def dense_sela(x0, faces, gamma, beta=0.0, reference=None, *, smoothing=0.0, clip_percentile=100.0,
               curvature_floor=0.0, normalize=True, fixed=None):
    """Sela with dense matrices and per-triangle loops, written from the
    formulas (gradient through the metric tensor J (J^T J)^-1, angles by
    arccos), independently of generators.operators, in the input's own
    metric.  s_f = |K_f|^gamma_f, K_f the mean over the face's interior
    corners of angle defect / barycentric area, on the unit-area mesh; with
    the default ``normalize`` s is divided by its area-weighted mean (the
    unit-free reading), without it this is the unit-area reading."""
    n, nf = len(x0), len(faces)

    def grad_and_area(x):
        G = np.zeros((3 * nf, n))
        area = np.zeros(nf)
        for t, (i, j, k) in enumerate(faces):
            J = np.column_stack([x[j] - x[i], x[k] - x[i]])
            P = J @ np.linalg.inv(J.T @ J)            # grad = P [phi_j - phi_i, phi_k - phi_i]
            G[3 * t:3 * t + 3, j] += P[:, 0]
            G[3 * t:3 * t + 3, k] += P[:, 1]
            G[3 * t:3 * t + 3, i] -= P[:, 0] + P[:, 1]
            area[t] = 0.5 * np.linalg.norm(np.cross(J[:, 0], J[:, 1]))
        return G, area

    G, area = grad_and_area(x0)
    A3 = np.repeat(area, 3)
    L = G.T @ (A3[:, None] * G)
    defect = np.full(n, 2 * np.pi)
    varea = np.zeros(n)
    edge_count = {}
    for t, tri in enumerate(faces):
        for c in range(3):
            p, q, r = x0[tri[c]], x0[tri[(c + 1) % 3]], x0[tri[(c + 2) % 3]]
            u, w = (q - p) / np.linalg.norm(q - p), (r - p) / np.linalg.norm(r - p)
            defect[tri[c]] -= np.arccos(np.clip(u @ w, -1, 1))
            varea[tri[c]] += area[t] / 3
            e = tuple(sorted((tri[c], tri[(c + 1) % 3])))
            edge_count[e] = edge_count.get(e, 0) + 1
    boundary = sorted({i for e, c in edge_count.items() if c == 1 for i in e})
    interior = np.ones(n, bool)
    interior[boundary] = False
    if smoothing:
        H = np.diag(varea) + smoothing ** 2 * area.sum() * L
        kv = np.linalg.solve(H, defect * interior) / np.linalg.solve(H, varea * interior)
        kf = np.abs(kv[faces].mean(axis=1)) * area.sum()
    else:
        kf = np.zeros(nf)
        for t, tri in enumerate(faces):
            inner = [v for v in tri if interior[v]]
            if inner:
                kf[t] = abs(np.mean([defect[v] / varea[v] for v in inner])) * area.sum()
    high = np.percentile(kf, clip_percentile) if clip_percentile < 100 else np.inf
    low = max(curvature_floor, sela_module.TINY_CURVATURE)
    kf = np.clip(kf, low, max(high, low))
    exponent = np.full(nf, gamma)
    if beta:
        _, ref_area = grad_and_area(reference)
        exponent += beta * np.log((area / area.sum()) / (ref_area / ref_area.sum()))
    s = kf ** exponent
    if not smoothing:
        s[[not any(interior[v] for v in tri) for tri in faces]] = 1.0
    if normalize:
        s /= (area @ s) / area.sum()
    field = (G @ x0) * np.repeat(s, 3)[:, None]
    b = G.T @ (A3[:, None] * field)
    fixed = boundary if fixed is None else sorted(fixed)
    free = np.setdiff1d(np.arange(n), fixed)
    x = x0.copy()
    x[free] = np.linalg.solve(L[np.ix_(free, free)], b[free] - L[np.ix_(free, fixed)] @ x0[fixed])
    return x, s


@pytest.mark.parametrize("normalize", [True, False])
def test_matches_dense_reference_on_a_small_mesh(normalize):
    v, f = bumpy_grid()
    expected, s = dense_sela(v, f, 0.35, normalize=normalize)
    assert s.std() > 0.1 and s.max() / s.min() > 2     # the scale field is not trivial
    assert np.abs(expected - v).max() > 0.01            # and the result differs from the input
    np.testing.assert_allclose(sela(v, f, gamma=0.35, normalize=normalize), expected, atol=1e-8)


def test_reference_variant_matches_dense_reference():
    v, f = bumpy_grid()
    ref, _ = bumpy_grid(seed=5)
    ref = ref * np.array([1.0, 1.0, 0.6])
    expected, _ = dense_sela(v, f, 0.1, beta=0.3, reference=ref)
    np.testing.assert_allclose(sela(v, f, gamma=0.1, beta=0.3, reference=ref), expected, atol=1e-8)
    # with every regularisation on as well
    kw = dict(sela_module.SUGGESTED, curvature_floor=30.0)
    expected, _ = dense_sela(v, f, 0.1, beta=0.3, reference=ref, **kw)
    np.testing.assert_allclose(sela(v, f, gamma=0.1, beta=0.3, reference=ref, **kw), expected,
                               atol=1e-8)


def test_default_is_the_unit_free_reading_by_direct_computation():
    """The unit-area field s_f = |K_f|^gamma on the unit-area mesh, computed
    here directly from angle defects, with no smoothing, clip or floor; the
    default divides it by its area-weighted mean (the unit-free reading) and
    uses the input's own metric."""
    from generators.registry import method_params

    defaults = {p.name: p.default for p in method_params("sela")}
    assert defaults == {"gamma": 0.3, "beta": 0.0, "smoothing": 0.0, "clip_percentile": 100.0,
                        "curvature_floor": 0.0, "normalize": True, "metric": "input"}
    v, f = bumpy_grid(7, seed=2)
    ops = sela_module.SelaOperators(v, f, op.boundary_vertices(f))
    gamma = 0.3
    s = sela_module.scale_field(v, f, ops, gamma, normalize=False)
    area = op.face_areas(v, f)
    angles = op.corner_angles(v, f)
    inner = np.ones(len(v), bool)
    inner[op.boundary_vertices(f)] = False
    for t in (0, 17, 40, len(f) - 1):          # a few triangles, by hand
        ks = []
        for c, vert in enumerate(f[t]):
            if inner[vert]:
                at = np.flatnonzero((f == vert).any(axis=1))
                defect = 2 * np.pi - sum(angles[a][list(f[a]).index(vert)] for a in at)
                ks.append(defect / (area[at].sum() / 3))
        expected = abs(np.mean(ks)) ** gamma * area.sum() ** gamma if ks else 1.0
        assert np.isclose(s[t], expected, rtol=1e-12), t
    # unnormalised (the unit-area reading): the mean scale is not 1
    assert abs(area @ s / area.sum() - 1) > 0.05
    unit_free = sela_module.scale_field(v, f, ops, gamma, normalize=True)
    np.testing.assert_allclose(unit_free, s / (area @ s / area.sum()), rtol=1e-13)
    np.testing.assert_allclose(sela(v, f), sela(v, f, gamma=0.3, normalize=True), atol=0)


@pytest.mark.parametrize("option, value", [("smoothing", 0.1), ("clip_percentile", 80.0),
                                           ("curvature_floor", 30.0), ("normalize", False)])
def test_each_regularisation_matches_the_reference_and_changes_the_result(option, value):
    v, f = bumpy_grid()
    off, _ = dense_sela(v, f, 0.35)
    on, s_on = dense_sela(v, f, 0.35, **{option: value})
    np.testing.assert_allclose(sela(v, f, gamma=0.35, **{option: value}), on, atol=1e-8)
    assert np.abs(on - off).max() > 1e-3, option


def test_registry_options_differ_from_the_default(face_set, faces_of_study):
    """Every regularisation, switched on through the registry, and the
    unit-area reading change the built-in face; the default is the unit-free
    reading in the input's own metric with every regularisation off."""
    x = faces_of_study[1][5]
    default = caricaturize("sela", x, face_set=face_set)
    np.testing.assert_array_equal(default, caricaturize(
        "sela", x, face_set=face_set, smoothing=0.0, clip_percentile=100.0, curvature_floor=0.0,
        normalize=True, metric="input"))
    changes = {k: v for k, v in sela_module.SUGGESTED.items() if k != "normalize"}
    for option, value in [*changes.items(), *sela_module.UNIT_AREA.items(), ("metric", "mean")]:
        on = caricaturize("sela", x, face_set=face_set, **{option: value})
        assert np.sqrt(np.mean(np.sum((on - default) ** 2, axis=1))) > 2e-4, option
    # the default's operators are the input's own (cached per input)
    ops = sela_module.SelaOperators(x, face_set.faces, face_set.border)
    np.testing.assert_allclose(default, sela(x, face_set.faces, operators=ops), atol=1e-12)
    assert sela_module.input_operators(x, face_set.faces, face_set.border) is \
        sela_module.input_operators(x.copy(), face_set.faces, face_set.border)


def test_quality_flags_tell_the_unit_area_reading_from_the_default(face_set, faces_of_study):
    """The unit-area reading at the default gamma inflates and folds the
    built-in faces (interpenetrating features, a drifting scale); the flags
    say so.  The default (unit-free) reading is clean, and so is the old
    default with all four regularisations."""
    from generators.quality import quality_flags

    x = faces_of_study[1][5]
    unit_area = quality_flags(x, caricaturize("sela", x, face_set=face_set, **sela_module.UNIT_AREA),
                              face_set, expect_fixed=True)
    assert not unit_area["ok"]
    assert unit_area["self_intersections"] > unit_area["self_intersections_original"] + 300
    assert unit_area["scale_drift"] > 0.05
    for params in ({}, sela_module.SUGGESTED):
        tamed = quality_flags(x, caricaturize("sela", x, face_set=face_set, **params), face_set,
                              expect_fixed=True)
        assert tamed["ok"] and abs(tamed["scale_drift"]) < unit_area["scale_drift"], params


def test_neutral_parameters_return_the_input(face_set, faces_of_study):
    x = faces_of_study[1][0]
    np.testing.assert_allclose(caricaturize("sela", x, face_set=face_set, gamma=0.0), x, atol=1e-9)
    # the solve path itself is continuous at gamma = 0
    near = caricaturize("sela", x, face_set=face_set, gamma=1e-9)
    assert np.abs(near - x).max() < 1e-9


def test_fixed_vertices_stay_and_the_face_changes(face_set, faces_of_study):
    x = faces_of_study[1][2]
    y = caricaturize("sela", x, face_set=face_set)
    np.testing.assert_array_equal(y[face_set.border], x[face_set.border])
    assert np.abs(y - x).max() > 5e-3   # metres: a visible caricature


def test_equivariant_under_rotation_translation_and_scale(face_set, faces_of_study):
    x = faces_of_study[1][3]
    R = random_rotation(3)
    t = np.array([0.4, -1.0, 2.5])
    base = caricaturize("sela", x, face_set=face_set, gamma=0.3, beta=0.2)
    moved = caricaturize("sela", 1.7 * x @ R.T + t, face_set=face_set, gamma=0.3, beta=0.2)
    np.testing.assert_allclose(moved, 1.7 * base @ R.T + t, atol=1e-9)


def test_a_rigid_motion_of_the_input_moves_the_output_rigidly_through_the_cli(tmp_path, face_set,
                                                                             faces_of_study):
    """The default (the input's own metric): ``caristudy generate --method
    sela`` of a rotated and translated study face (a held-out identity) is
    the rotated and translated caricature, to 1e-9 of the face's extent
    (measured in-process: 5.4e-13; ``metric=mean`` gives 1.9e-13, rigid
    motions commute with its fixed weights too)."""
    from generators.faces import read_mesh, write_mesh
    from tests.helpers import run_cli

    x = faces_of_study[1][6]
    R = random_rotation(11)
    t = np.array([0.31, -0.12, 0.57])
    write_mesh(tmp_path / "face.ply", x, face_set.faces)
    write_mesh(tmp_path / "moved.ply", x @ R.T + t, face_set.faces)
    outputs = []
    for name in ("face", "moved"):
        r = run_cli("generate", "--method", "sela", "--input", tmp_path / f"{name}.ply",
                    "--output", tmp_path / f"{name}_sela.ply")
        assert r.returncode == 0, r.stderr
        outputs.append(read_mesh(tmp_path / f"{name}_sela.ply")[0])
    base, moved = outputs
    extent = np.linalg.norm(x.max(axis=0) - x.min(axis=0))
    assert np.abs(base - x).max() > 1e-3 * extent                  # a caricature, not the input
    assert np.abs(moved - (base @ R.T + t)).max() < 1e-9 * extent


def test_distinctiveness_grows_with_gamma_and_beta(face_set, faces_of_study):
    for x in faces_of_study[1][:3]:
        d = [distinctiveness(caricaturize("sela", x, face_set=face_set, gamma=g), face_set)
             ["distance_from_mean"] for g in (0.0, 0.1, 0.2, 0.3, 0.4)]
        assert np.all(np.diff(d) > 0), d
        d = [distinctiveness(caricaturize("sela", x, face_set=face_set, gamma=0, beta=b), face_set)
             ["distance_from_mean"] for b in (0.0, 0.2, 0.4)]
        assert np.all(np.diff(d) > 0), d


def test_negative_beta_moves_towards_the_mean_with_the_floor(face_set, faces_of_study):
    """beta's sign means "towards / away from the reference" only where
    |K| * area > 1 (log |K| > 0); the paper's formula has |K| below 1 on flat
    parts, where the sign flips, and the unnormalised field inflates the face
    whatever the sign.  With the regularisations (floor 1, normalised) it holds."""
    x = faces_of_study[1][1]
    before = distinctiveness(x, face_set)["distance_from_mean"]
    after = distinctiveness(caricaturize("sela", x, face_set=face_set, gamma=0, beta=-0.3,
                                         **sela_module.SUGGESTED), face_set)["distance_from_mean"]
    assert after < before


def test_works_on_any_mesh_and_rejects_beta_there(face_set):
    mesh = trimesh.creation.icosphere(3)
    keep = mesh.vertices[mesh.faces].mean(axis=1)[:, 2] < 0.6   # an open cap
    sub = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    sub.remove_unreferenced_vertices()
    v = sub.vertices * np.array([1.0, 1.4, 0.8])
    out = caricaturize("sela", v, face_set=face_set, faces=sub.faces, gamma=0.3)
    assert out.shape == v.shape and np.isfinite(out).all()
    assert np.abs(out - v).max() > 1e-3
    with pytest.raises(BadInput, match="beta"):
        caricaturize("sela", v, face_set=face_set, faces=sub.faces, beta=0.2)


def test_out_of_range_gamma_is_refused(face_set, faces_of_study):
    with pytest.raises(BadInput, match="gamma"):
        caricaturize("sela", faces_of_study[1][0], face_set=face_set, gamma=0.8)
