"""The face data layer: built-in face set, sampling, regions, border, user folders."""
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from caristudy_common.errors import BadInput
from generators.faces import REGION_NAMES, FaceSet, default_face_set, load_face_model, study_faces
from generators.faces.faceset import boundary_loops
from generators.faces.meshio import write_mesh
from generators.faces.sampling import identity_vertices, sample_identities
from generators.faces.subdivision import subdivision_matrix


@pytest.fixture(scope="module")
def model():
    return load_face_model()


@pytest.fixture(scope="module")
def face_set():
    return default_face_set()


def test_mask_is_one_manifold_component_with_four_openings(model):
    mesh = trimesh.Trimesh(model.template, model.coarse_faces, process=False)
    assert len(mesh.split(only_watertight=False)) == 1
    assert mesh.is_winding_consistent
    assert len(boundary_loops(model.coarse_faces)) == 4  # contour, mouth, two eyes
    assert 1800 <= len(model.template) <= 2100
    assert model.n_vertices >= 7000
    # the mask faces the viewer (+z)
    assert mesh.face_normals.mean(axis=0)[2] > 0.5


def test_subdivision_matrix_reproduces_trimesh(model):
    S, faces = subdivision_matrix(model.coarse_faces, len(model.template))
    fine, fine_faces = trimesh.remesh.subdivide_loop(model.template, model.coarse_faces)
    np.testing.assert_allclose(S @ model.template, fine, atol=1e-12)
    assert np.array_equal(faces, fine_faces)
    np.testing.assert_allclose(np.asarray(S.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    ico = trimesh.creation.icosphere(2)
    S2, _ = subdivision_matrix(ico.faces, len(ico.vertices))
    v2, _ = trimesh.remesh.subdivide_loop(ico.vertices, ico.faces)
    np.testing.assert_allclose(S2 @ ico.vertices, v2, atol=1e-12)


def test_sampling_is_reproducible_and_identities_differ(model):
    a = identity_vertices(sample_identities(model, 5, seed=3), model)
    b = identity_vertices(sample_identities(model, 5, seed=3), model)
    c = identity_vertices(sample_identities(model, 5, seed=4), model)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    pairwise = np.linalg.norm((a[:, None] - a[None]).reshape(5, 5, -1), axis=2)
    assert pairwise[~np.eye(5, dtype=bool)].min() > 1e-3  # metres, summed over vertices


def test_study_faces_are_twelve_four_female(model):
    names, vertices, identities = study_faces()
    assert names[0] == "id01" and len(names) == 12
    assert vertices.shape == (12, model.n_vertices, 3)
    assert sum(i.gender < 0.5 for i in identities) == 4
    # a plausible adult face: ~12-20 cm wide and ~16-26 cm tall
    extent = vertices.max(axis=1) - vertices.min(axis=1)
    assert np.all((extent[:, 0] > 0.10) & (extent[:, 0] < 0.22))
    assert np.all((extent[:, 1] > 0.14) & (extent[:, 1] < 0.28))


def test_region_weights_sum_to_one_and_sit_where_they_should(face_set):
    w = face_set.regions
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)
    assert (w >= 0).all()
    mean = face_set.stats.mean
    tip = np.argmax(mean[:, 2])
    assert np.argmax(w[tip]) == REGION_NAMES.index("nose")
    loops = sorted(boundary_loops(face_set.faces), key=len, reverse=True)[1:]
    mouth, *eyes = sorted(loops, key=lambda l: mean[l, 1].mean())
    assert w[mouth, REGION_NAMES.index("mouth")].mean() > 0.5
    for eye in eyes:
        assert w[eye, REGION_NAMES.index("eyes")].mean() > 0.5
    forehead = np.argmax(mean[:, 1])
    assert np.argmax(w[forehead]) == REGION_NAMES.index("rest")


def test_border_is_boundary_loops_plus_nostrils(face_set):
    on_loop = np.zeros(face_set.n_vertices, dtype=bool)
    for loop in boundary_loops(face_set.faces):
        on_loop[loop] = True
    border = np.zeros_like(on_loop)
    border[face_set.border] = True
    assert on_loop[~border].sum() == 0  # every boundary vertex is fixed
    extra = np.flatnonzero(border & ~on_loop)
    assert 2 <= len(extra) <= 150
    mean = face_set.stats.mean
    tip = np.argmax(mean[:, 2])
    # the nostril pits: in the nose region, below the tip, on both sides
    assert (face_set.regions[extra, REGION_NAMES.index("nose")] > 0.5).all()
    assert (mean[extra, 1] < mean[tip, 1]).all()
    assert (mean[extra, 0] < 0).any() and (mean[extra, 0] > 0).any()


def test_population_and_caricature_set(face_set):
    assert len(face_set) >= 1000 and len(face_set.caricatures) >= 1000
    assert np.array_equal(face_set.caricatures.faces, face_set.faces)
    stats = face_set.stats
    assert stats.components.shape[1] == 3 * face_set.n_vertices
    assert np.all(np.diff(stats.eigenvalues) <= 1e-15)
    gram = stats.components @ stats.components.T
    np.testing.assert_allclose(gram, np.eye(len(gram)), atol=1e-8)
    # caricatures are further from the mean than faces (in PCA space)
    faces_d = np.median(stats.mahalanobis(face_set.vertices[:200]))
    car_d = np.median(stats.mahalanobis(face_set.caricatures.vertices[:200]))
    assert car_d > 1.5 * faces_d


# ---- user folders ---------------------------------------------------------

@pytest.fixture()
def good_folder(tmp_path, model):
    names, vertices, _ = study_faces(n=3)
    for n, v in zip(names, vertices):
        write_mesh(tmp_path / f"{n}.ply", v, model.faces)
    return tmp_path


def test_user_folder_loads_with_regions_from_openings(good_folder, model):
    fs = FaceSet.from_folder(good_folder)
    assert len(fs) == 3 and fs.n_vertices == model.n_vertices
    np.testing.assert_allclose(fs.regions.sum(axis=1), 1.0)
    tip = np.argmax(fs.vertices.mean(axis=0)[:, 2])
    assert np.argmax(fs.regions[tip]) == REGION_NAMES.index("nose")


def _corrupt(folder, name, vertices, faces):
    write_mesh(folder / name, vertices, faces)


@pytest.mark.parametrize("problem, message", [
    ("vertex_count", "vertices"),
    ("triangles", "triangles differ"),
    ("nan", "non-finite"),
    ("degenerate", "degenerate"),
    ("non_manifold", "non-manifold"),
    ("not_a_mesh", "not a"),
])
def test_bad_folder_names_the_file_and_problem(good_folder, model, problem, message):
    v, f = study_faces(n=1)[1][0], model.faces.copy()
    name = "zz_bad.ply"
    if problem == "vertex_count":
        write_mesh(good_folder / name, v[:-10], f[(f < len(v) - 10).all(axis=1)])
    elif problem == "triangles":
        f2 = f.copy()
        f2[0] = f2[0][::-1]
        write_mesh(good_folder / name, v, f2)
    elif problem == "nan":
        v = v.copy()
        v[5, 1] = np.nan
        write_mesh(good_folder / name, v, f)
        # all files share triangles, so the NaN is what must be caught
    elif problem == "degenerate":
        v = v.copy()
        a, b, c = f[7]
        v[c] = (v[a] + v[b]) / 2  # collinear -> zero area
        write_mesh(good_folder / name, v, f)
    elif problem == "non_manifold":
        for p in good_folder.glob("*.ply"):
            p.unlink()
        extra = np.array([[f[0, 0], f[0, 1], f[100, 2]]])
        write_mesh(good_folder / name, v, np.concatenate([f, extra]))
    elif problem == "not_a_mesh":
        (good_folder / name).write_text("this is not a mesh\n")
    with pytest.raises(BadInput, match=message) as err:
        FaceSet.from_folder(good_folder)
    assert name in str(err.value)


def test_empty_folder_is_refused(tmp_path):
    with pytest.raises(BadInput, match="no .ply or .obj"):
        FaceSet.from_folder(tmp_path)


def test_cli_sample_and_check(tmp_path):
    out = tmp_path / "ids"
    cmd = [sys.executable, "-m", "caristudy.cli"]
    r = subprocess.run(cmd + ["faces", "sample", "--n", "3", "--seed", "0", "--out", str(out), "--size", "96"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.glob("*.ply")) == ["id01.ply", "id02.ply", "id03.ply"]
    assert (out / "contact_sheet.png").stat().st_size > 1000
    r = subprocess.run(cmd + ["faces", "check", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and json.loads(r.stdout)["meshes"] == 3
    # the sidecar restores the built-in fixed vertices (nostrils included)
    fs = FaceSet.from_folder(out)
    np.testing.assert_array_equal(fs.border, load_face_model().border)
    (out / "id02.ply").write_text("garbage")
    r = subprocess.run(cmd + ["faces", "check", str(out)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "id02.ply" in r.stderr and "Traceback" not in r.stderr
