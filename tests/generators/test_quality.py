"""Quality flags: flipped triangles, self-intersections, fixed vertices,
scale drift, area spread, distinctiveness, JSON."""
import json
import numpy as np
import trimesh

from generators import caricaturize, quality_flags
from generators.quality import count_self_intersections, self_intersecting_pairs

from .conftest import bumpy_grid


def test_self_intersection_test_is_exact_on_simple_cases():
    # two triangles crossing through each other's interior
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                  [0.2, 0.2, -0.5], [0.3, 0.2, 0.5], [0.2, 0.3, 0.5]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    assert self_intersecting_pairs(v, f).tolist() == [[0, 1]]
    # moved apart they do not touch
    v2 = v.copy()
    v2[3:] += [2.0, 0, 0]
    assert count_self_intersections(v2, f) == 0
    # a closed sphere has none; pushing a cap through the other side makes some
    sphere = trimesh.creation.icosphere(3)
    assert count_self_intersections(sphere.vertices, sphere.faces) == 0
    dented = sphere.vertices.copy()
    cap = dented[:, 2] > 0.8
    dented[cap, 2] -= 1.8
    pairs = self_intersecting_pairs(dented, sphere.faces)
    assert len(pairs) > 10
    shared = [len(set(sphere.faces[a]) & set(sphere.faces[b])) for a, b in pairs]
    assert max(shared) == 0


def test_flags_of_an_unchanged_face(face_set, faces_of_study):
    x = faces_of_study[1][2]
    flags = quality_flags(x, x.copy(), face_set)
    json.dumps(flags)
    assert flags["flipped_triangles"] == 0 and flags["fixed_vertex_movement"] == 0
    assert flags["scale_drift"] == 0 and flags["log_area_ratio_spread"] == 0
    assert flags["self_intersections"] == flags["self_intersections_original"]
    assert flags["distinctiveness_before"] == flags["distinctiveness_after"]
    assert flags["ok"] is True and flags["tripped"] == []


def test_flags_see_a_broken_result(face_set, faces_of_study):
    x = faces_of_study[1][2]
    broken = x.copy()
    broken[face_set.border[:5], 2] += 0.01        # fixed vertices moved by 1 cm
    flags = quality_flags(x, broken, face_set, expect_fixed=True)
    assert np.isclose(flags["fixed_vertex_movement"], 0.01)
    assert flags["ok"] is False and flags["tripped"] == ["fixed_vertex_movement"]
    # mirrored in z, a triangle with normal (a, b, c) gets (-a, -b, c): turned
    # over exactly where c^2 < a^2 + b^2
    from generators.operators import face_normals_areas
    n, _ = face_normals_areas(x, face_set.faces)
    sideways = int(np.count_nonzero(n[:, 2] ** 2 < n[:, 0] ** 2 + n[:, 1] ** 2))
    assert 0 < sideways < len(n)
    assert quality_flags(x, x * [1, 1, -1], face_set)["flipped_triangles"] == sideways
    grown = quality_flags(x, 1.5 * x, face_set)
    assert np.isclose(grown["scale_drift"], 0.5) and grown["ok"] is False
    assert grown["tripped"] == ["scale_drift"]
    assert grown["log_area_ratio_spread"] < 1e-9   # uniform growth spreads nothing


def test_sela_folds_at_high_gamma_and_is_clean_when_regularised(face_set, faces_of_study):
    """The DESIGN note: gamma ~0.3 clear (with the regularisations), ~0.6 folds
    (thousands of flipped triangles); the unit-area reading at 0.3 is flagged
    (it inflates the face and folds ~3 % of its area)."""
    from generators.sela import SUGGESTED, UNIT_AREA, mean_face_operators, sela

    x = faces_of_study[1][1]
    ops = mean_face_operators(face_set)
    clean = quality_flags(x, caricaturize("sela", x, face_set=face_set, **SUGGESTED), face_set,
                          expect_fixed=True)
    plain = quality_flags(x, caricaturize("sela", x, face_set=face_set, **UNIT_AREA), face_set,
                          expect_fixed=True)
    assert not plain["ok"] and plain["flipped_area_fraction"] > 0.01
    folded = quality_flags(x, sela(x, face_set.faces, gamma=0.8, operators=ops, **SUGGESTED),
                           face_set)
    assert clean["ok"] and clean["flipped_triangles"] < 0.01 * len(face_set.faces)
    assert folded["flipped_triangles"] > 1000 and not folded["ok"]


def test_other_topology_has_no_distinctiveness():
    v, f = bumpy_grid()
    flags = quality_flags(v, v * 1.01, faces=f)
    assert flags["distinctiveness_before"] is None and flags["fixed_vertex_movement"] > 0
