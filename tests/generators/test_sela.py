"""Sela et al. 2015: a dense reference implementation, neutral parameter,
fixed vertices, equivariance, monotonic distinctiveness, any mesh."""
import numpy as np
import pytest
import trimesh

from caristudy_common.errors import BadInput
from generators import caricaturize
from generators import sela as sela_module
from generators.quality import distinctiveness
from generators.sela import sela

from .conftest import bumpy_grid, random_rotation


def dense_sela(x0, faces, gamma, beta=0.0, reference=None):
    """Sela with dense matrices and per-triangle loops, written from the
    formulas (gradient through the metric tensor J (J^T J)^-1, angles by
    arccos), independently of generators.operators."""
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
    H = np.diag(varea) + sela_module.SMOOTHING_LENGTH ** 2 * area.sum() * L
    kv = np.linalg.solve(H, defect * interior) / np.linalg.solve(H, varea * interior)
    kf = np.abs(kv[faces].mean(axis=1)) * area.sum()
    high = max(np.percentile(kf, sela_module.CLIP_PERCENTILE), sela_module.CURVATURE_FLOOR)
    kf = np.clip(kf, sela_module.CURVATURE_FLOOR, high)
    exponent = np.full(nf, gamma)
    if beta:
        _, ref_area = grad_and_area(reference)
        exponent += beta * np.log((area / area.sum()) / (ref_area / ref_area.sum()))
    s = kf ** exponent
    s /= (area @ s) / area.sum()
    field = (G @ x0) * np.repeat(s, 3)[:, None]
    b = G.T @ (A3[:, None] * field)
    free = np.flatnonzero(interior)
    x = x0.copy()
    x[free] = np.linalg.solve(L[np.ix_(free, free)], b[free] - L[np.ix_(free, boundary)] @ x0[boundary])
    return x, s


def test_matches_dense_reference_on_a_small_mesh():
    v, f = bumpy_grid()
    expected, s = dense_sela(v, f, 0.35)
    assert s.std() > 0.1 and s.max() / s.min() > 2     # the scale field is not trivial
    assert np.abs(expected - v).max() > 0.01            # and the result differs from the input
    np.testing.assert_allclose(sela(v, f, gamma=0.35), expected, atol=1e-8)


def test_reference_variant_matches_dense_reference():
    v, f = bumpy_grid()
    ref, _ = bumpy_grid(seed=5)
    ref = ref * np.array([1.0, 1.0, 0.6])
    expected, _ = dense_sela(v, f, 0.1, beta=0.3, reference=ref)
    np.testing.assert_allclose(sela(v, f, gamma=0.1, beta=0.3, reference=ref), expected, atol=1e-8)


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


def test_distinctiveness_grows_with_gamma_and_beta(face_set, faces_of_study):
    for x in faces_of_study[1][:3]:
        d = [distinctiveness(caricaturize("sela", x, face_set=face_set, gamma=g), face_set)
             ["distance_from_mean"] for g in (0.0, 0.1, 0.2, 0.3, 0.4)]
        assert np.all(np.diff(d) > 0), d
        d = [distinctiveness(caricaturize("sela", x, face_set=face_set, gamma=0, beta=b), face_set)
             ["distance_from_mean"] for b in (0.0, 0.2, 0.4)]
        assert np.all(np.diff(d) > 0), d


def test_negative_beta_moves_towards_the_mean(face_set, faces_of_study):
    x = faces_of_study[1][1]
    before = distinctiveness(x, face_set)["distance_from_mean"]
    after = distinctiveness(caricaturize("sela", x, face_set=face_set, gamma=0, beta=-0.3),
                            face_set)["distance_from_mean"]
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
