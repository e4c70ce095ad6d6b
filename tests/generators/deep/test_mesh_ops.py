"""Spiral sequences, the decimation hierarchy and the subdivision transfer."""
import numpy as np
import pytest
import trimesh

from generators.deep.mesh_ops import (SPIRAL_LENGTH, Hierarchy, build_hierarchy, cached_hierarchy,
                                      ordered_rings, spiral_sequences)
from generators.deep.transfer import transfer_for
from generators.faces import default_face_set, load_face_model


@pytest.fixture(scope="module")
def model():
    return load_face_model()


@pytest.fixture(scope="module")
def hierarchy(model):
    coarse_m = 0.1 * model.template
    return build_hierarchy(coarse_m, model.coarse_faces), coarse_m


def _adjacency(faces, n):
    mesh = trimesh.Trimesh(np.zeros((n, 3)), faces, process=False)
    nbrs = [set() for _ in range(n)]
    for a, b in mesh.edges_unique:
        nbrs[a].add(b)
        nbrs[b].add(a)
    return nbrs


def test_spirals_start_at_their_vertex_and_walk_real_neighbours(model):
    faces, n = model.coarse_faces, len(model.template)
    spirals = spiral_sequences(faces, model.template)
    nbrs = _adjacency(faces, n)
    assert spirals.shape == (n, SPIRAL_LENGTH)
    assert np.array_equal(spirals[:, 0], np.arange(n))
    for v in range(n):
        s = spirals[v].tolist()
        assert len(set(s)) == len(s), f"vertex {v}: repeated entries {s}"
        ring = nbrs[v]
        # the one-ring comes first (whole when it fits), then vertices of the second ring
        k = min(len(ring), SPIRAL_LENGTH - 1)
        assert set(s[1:1 + k]) <= ring and len(set(s[1:1 + k])) == k
        two_ring = set().union(*(nbrs[u] for u in ring)) - {v}
        assert set(s[1 + k:]) <= two_ring - ring


def test_one_ring_is_in_cyclic_order(model):
    faces, n = model.coarse_faces, len(model.template)
    rings = ordered_rings(faces, n)
    nbrs = _adjacency(faces, n)
    interior = np.ones(n, bool)
    interior[np.unique(_boundary(faces))] = False
    for v in np.flatnonzero(interior):
        r = rings[v]
        assert set(r) == nbrs[v]
        # consecutive ring vertices are joined by an edge (they span a triangle with v)
        for a, b in zip(r, r[1:] + r[:1]):
            assert b in nbrs[a], f"vertex {v}: ring {r} is not cyclic"


def _boundary(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return uniq[counts == 1].ravel()


def test_hierarchy_levels_shrink_by_about_four(hierarchy):
    h, _ = hierarchy
    assert h.levels == 4
    for a, b in zip(h.sizes, h.sizes[1:]):
        assert 2.5 < a / b < 5.5
    for l in range(h.levels - 1):
        assert np.unique(h.down[l]).size == h.sizes[l + 1]           # a vertex subset
        assert np.allclose(h.up_weight[l].sum(axis=1), 1.0)
        assert h.up_index[l].max() < h.sizes[l + 1]
        assert h.spirals[l + 1].max() < h.sizes[l + 1]


def test_down_up_round_trip_of_a_smooth_field_is_close_to_identity(hierarchy):
    h, verts = hierarchy
    for l in range(h.levels - 1):
        field = np.sin(verts[:, 0] * 12) + np.cos(verts[:, 1] * 9) + 0.5 * verts[:, 2] * 10
        back = h.up_matrix(l) @ (h.down_matrix(l) @ field)
        err = np.abs(back - field) / np.ptp(field)
        # measured: mean 0.15% / 0.5% / 1.4% of the range at levels 0 / 1 / 2
        assert err.mean() < 0.02, (l, err.mean())
        assert np.percentile(err, 99) < 0.12, (l, np.percentile(err, 99))
        # the kept vertices come back exactly
        assert np.allclose(back[h.down[l]], field[h.down[l]])
        # a rough field is not reproduced: the test can fail
        noise = np.random.default_rng(0).normal(size=len(field))
        assert np.abs(h.up_matrix(l) @ (h.down_matrix(l) @ noise) - noise).mean() > 0.3
        verts = verts[h.down[l]]


def test_hierarchy_cache_round_trip(hierarchy, tmp_path, monkeypatch):
    monkeypatch.setenv("CARISTUDY_CACHE", str(tmp_path))
    h, verts = hierarchy
    model = load_face_model()
    first = cached_hierarchy(verts, model.coarse_faces, "test-key")
    assert list(tmp_path.joinpath("deep").glob("hierarchy_*.npz"))
    again = cached_hierarchy(verts, model.coarse_faces, "test-key")
    back = Hierarchy.from_arrays(first.to_arrays())
    for a, b, c in ((first, again, back),):
        assert a.sizes == b.sizes == c.sizes == h.sizes
        for l in range(a.levels):
            assert np.array_equal(a.spirals[l], b.spirals[l])
            assert np.array_equal(a.spirals[l], h.spirals[l])   # deterministic construction


def test_subdivision_transfer_is_exact_on_builtin_faces(model):
    fs = default_face_set()
    t = transfer_for(fs.faces, fs.n_vertices, fs.topology_key)
    assert t.subdivision is not None and t.n_work == len(model.template)
    fine = fs.vertices[:5]
    work = t.down(fine)
    assert work.shape == (5, len(model.template), 3)
    assert np.abs(t.up(work) - fine).max() < 1e-9
    # an unknown topology works on its own vertices
    other = transfer_for(fs.faces[:-1], fs.n_vertices, "other")
    assert other.subdivision is None and np.array_equal(other.down(fine), fine)


def test_uniform_laplacian_is_the_umbrella_operator(model):
    import scipy.sparse as sp

    from generators.deep.mesh_ops import uniform_laplacian

    faces, n = model.coarse_faces, len(model.template)
    idx, w = uniform_laplacian(faces, n)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(float)
    lap = sp.identity(n) - sp.diags(1 / np.asarray(adj.sum(1)).ravel()) @ adj
    d = np.random.default_rng(0).normal(size=(n, 3))
    assert np.allclose(d - (d[idx] * w[:, :, None]).sum(1), lap @ d)
    assert np.allclose(w.sum(1), 1.0)
    # constant and linear fields have no Laplacian on a flat patch; the operator kills constants
    assert np.allclose((np.ones((n, 3))[idx] * w[:, :, None]).sum(1), 1.0)
