"""generators.operators.vertex_normals: the one vertex-normal function of renders, sketches and photos."""
import numpy as np
import trimesh

from generators.operators import vertex_normals


def test_vertex_normals_are_unit_and_area_weighted():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(mesh.vertices) * [1.0, 2.0, 0.5]          # an ellipsoid: the weighting matters
    f = np.asarray(mesh.faces)
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    # the sum of the incident triangles' normals times their areas (trimesh weights by angle)
    tri = trimesh.Trimesh(v, f, process=False)
    summed = np.zeros_like(v)
    for face, normal, area in zip(f, tri.face_normals, tri.area_faces):
        summed[face] += normal * area
    np.testing.assert_allclose(n, summed / np.linalg.norm(summed, axis=1, keepdims=True), atol=1e-12)
    assert (np.einsum("ij,ij->i", n, v) > 0).all()            # outward on a convex surface


def test_an_unused_vertex_gets_a_zero_normal():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]])
    n = vertex_normals(v, np.array([[0, 1, 2]]))
    np.testing.assert_array_equal(n[:3], [[0, 0, 1]] * 3)
    np.testing.assert_array_equal(n[3], [0, 0, 0])
