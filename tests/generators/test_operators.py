"""Mesh operators: gradient, divergence, cotangent Laplacian, edge operator,
constrained solves and the per-topology cache."""
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import trimesh

from generators import operators as op

from .conftest import bumpy_grid


def test_gradient_of_linear_functions_is_exact_and_tangent():
    v, f = bumpy_grid()
    G = op.gradient_operator(v, f)
    a = np.array([0.3, -1.2, 0.7])
    grad = (G @ (v @ a)).reshape(-1, 3)
    normals, _ = op.face_normals_areas(v, f)
    # the gradient of x -> a.x on a triangle is a projected onto its plane
    expected = a - (normals @ a)[:, None] * normals
    np.testing.assert_allclose(grad, expected, atol=1e-12)
    np.testing.assert_allclose(G @ np.ones(len(v)), 0.0, atol=1e-12)


def test_divergence_of_gradient_is_the_cotangent_laplacian():
    mesh = trimesh.creation.icosphere(2)
    v = mesh.vertices * np.array([1.0, 0.7, 1.3])
    L = op.cotangent_laplacian(v, mesh.faces)
    DG = op.divergence_operator(v, mesh.faces) @ op.gradient_operator(v, mesh.faces)
    assert abs(DG - L).max() < 1e-12
    assert abs(L - L.T).max() < 1e-14
    np.testing.assert_allclose(L @ np.ones(len(v)), 0.0, atol=1e-12)
    # Dirichlet energy of a function: u^T L u = sum_f A_f |grad u|^2
    u = np.sin(3 * v[:, 0]) + v[:, 1] ** 2
    grad = (op.gradient_operator(v, mesh.faces) @ u).reshape(-1, 3)
    energy = np.sum(op.face_areas(v, mesh.faces) * np.sum(grad ** 2, axis=1))
    assert np.isclose(u @ L @ u, energy, rtol=1e-12)
    # on a sphere the Laplacian of the coordinates points along the normal
    hn = L @ mesh.vertices
    assert np.all(np.einsum("ij,ij->i", hn, mesh.vertices) > 0)


def test_edge_operator_gives_the_triangles_edge_vectors():
    v, f = bumpy_grid(5)
    E = op.edge_operator(f, len(v))
    edges = (E @ v).reshape(-1, 3, 3)
    np.testing.assert_allclose(edges[:, 0], v[f[:, 1]] - v[f[:, 0]])
    np.testing.assert_allclose(edges[:, 2], v[f[:, 0]] - v[f[:, 2]])
    np.testing.assert_allclose(edges.sum(axis=1), 0.0, atol=1e-15)


def test_corner_angles_sum_to_pi_and_vertex_areas_to_the_total():
    v, f = bumpy_grid()
    np.testing.assert_allclose(op.corner_angles(v, f).sum(axis=1), np.pi, atol=1e-12)
    assert np.isclose(op.vertex_areas(v, f).sum(), op.face_areas(v, f).sum())
    assert len(op.boundary_vertices(f)) == 4 * 9 - 4


def test_corner_angles_match_each_corners_own_arctan2():
    # the fast path derives the third angle from the other two; check every
    # corner against the textbook formula, on a mesh with obtuse triangles
    mesh = trimesh.creation.icosphere(2)
    v = mesh.vertices * np.array([2.5, 0.4, 1.0])
    f = mesh.faces
    angles = op.corner_angles(v, f)
    for k in range(3):
        p, q, r = v[f[:, k]], v[f[:, (k + 1) % 3]], v[f[:, (k + 2) % 3]]
        u, w = q - p, r - p
        expected = np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.sum(u * w, axis=1))
        np.testing.assert_allclose(angles[:, k], expected, atol=1e-14)
    assert (angles > np.pi / 2).any()
    # a zero-area triangle gets angles 0, 0, pi instead of NaN
    flat = op.corner_angles(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2]]))
    np.testing.assert_allclose(np.sort(flat[0]), [0, 0, np.pi], atol=1e-15)


def test_weighted_laplacian_is_divergence_of_the_scaled_gradient():
    v, f = bumpy_grid()
    rng = np.random.default_rng(3)
    w = rng.uniform(0.5, 2.0, size=len(f))
    x = rng.normal(size=(len(v), 3))
    G, D = op.gradient_operator(v, f), op.divergence_operator(v, f)
    Lw = op.WeightedLaplacian(v, f)
    np.testing.assert_allclose(Lw.matrix(w) @ x, D @ ((G @ x) * np.repeat(w, 3)[:, None]),
                               atol=1e-12)
    assert abs(Lw.matrix(np.ones(len(f))) - op.cotangent_laplacian(v, f)).max() < 1e-12


def test_constrained_solver_uses_cholesky_and_falls_back_to_lu():
    v, f = bumpy_grid()
    L = op.cotangent_laplacian(v, f)
    assert op.ConstrainedSolver(L, op.boundary_vertices(f)).method == "cholesky"
    # symmetric but indefinite: Cholesky fails, the LU still solves it exactly
    indefinite = (L - 2.0 * sp.identity(len(v))).tocsr()
    solver = op.ConstrainedSolver(indefinite, [0])
    assert solver.method == "lu"
    rhs = np.random.default_rng(4).normal(size=(len(v), 2))
    x = solver.solve(rhs, np.zeros((1, 2)))
    np.testing.assert_allclose((indefinite @ x)[1:], rhs[1:], atol=1e-9)


def test_constrained_solver_matches_a_direct_solve():
    v, f = bumpy_grid()
    L = op.cotangent_laplacian(v, f)
    fixed = op.boundary_vertices(f)
    solver = op.ConstrainedSolver(L, fixed)
    rng = np.random.default_rng(1)
    rhs = rng.normal(size=(len(v), 3))
    xb = rng.normal(size=(len(fixed), 3))
    x = solver.solve(rhs, xb)
    free = solver.free
    direct = spla.spsolve(L[free][:, free].tocsc(), rhs[free] - L[free][:, fixed] @ xb)
    np.testing.assert_allclose(x[free], direct, atol=1e-10)
    np.testing.assert_array_equal(x[fixed], xb)
    # a change of the right-hand side only: the correction is the difference
    delta = rng.normal(size=(len(v), 3))
    np.testing.assert_allclose(solver.correction(delta), solver.solve(rhs + delta, xb) - x, atol=1e-10)


def test_cache_builds_once_per_key():
    calls = []

    def build():
        calls.append(1)
        return object()

    key = ("test", op.array_key(np.arange(5)))
    first = op.cached(key, build)
    assert op.cached(key, build) is first
    assert op.cached(("test", op.array_key(np.arange(6))), build) is not first
    assert len(calls) == 2
