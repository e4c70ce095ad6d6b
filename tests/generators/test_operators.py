"""Mesh operators: gradient, divergence, cotangent Laplacian, edge operator,
constrained solves and the per-topology cache."""
import numpy as np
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
