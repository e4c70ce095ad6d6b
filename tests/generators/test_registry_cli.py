"""The registry (`caricaturize`, METHODS, parameters, presets) and the
`caristudy generate` command."""
import json

import numpy as np
import pytest
import trimesh

from caristudy_common.errors import BadInput
from generators import METHODS, STUDY_METHODS, caricaturize, method_params, method_presets, registry
from generators.faces import read_mesh, write_mesh
from tests.helpers import run_cli


def test_method_ids_are_the_contract():
    assert STUDY_METHODS == ("edfm", "sela", "geo1", "geo2", "deep")
    assert set(METHODS) == {"edfm", "sela", "geo1", "geo2", "deep", "geo"}
    for m in ("edfm", "sela", "geo", "geo1", "geo2"):
        params = method_params(m)
        assert params and all(p.help for p in params)
    assert method_presets("geo") == ("geo1", "geo2")
    assert method_presets("sela") == ()


def test_bad_requests_raise_bad_input(face_set, faces_of_study):
    x = faces_of_study[1][0]
    with pytest.raises(BadInput, match="unknown method"):
        caricaturize("cubism", x, face_set=face_set)
    with pytest.raises(BadInput, match="unknown parameter 'gama'"):
        caricaturize("sela", x, face_set=face_set, gama=0.3)
    with pytest.raises(BadInput, match="factor"):
        caricaturize("edfm", x, face_set=face_set, factor="lots")
    with pytest.raises(BadInput, match="unknown preset"):
        caricaturize("sela", x, face_set=face_set, preset="geo1")
    with pytest.raises(BadInput, match="vertices"):
        caricaturize("edfm", x[:-10], face_set=face_set)
    sphere = trimesh.creation.icosphere(2)
    with pytest.raises(BadInput, match="topology"):
        caricaturize("geo1", sphere.vertices, face_set=face_set, faces=sphere.faces)


def test_the_input_is_not_modified(face_set, faces_of_study):
    x = faces_of_study[1][0].copy()
    before = x.copy()
    for m in ("edfm", "sela", "geo1", "geo2"):
        y = caricaturize(m, x, face_set=face_set)
        assert y is not x and y.shape == x.shape
    np.testing.assert_array_equal(x, before)


def test_deep_without_its_module_is_bad_input(face_set, faces_of_study, monkeypatch):
    monkeypatch.setattr(registry, "DEEP_MODULE", "generators.no_such_deep_module")
    with pytest.raises(BadInput, match="deep model is not available"):
        caricaturize("deep", faces_of_study[1][0], face_set=face_set)
    with pytest.raises(BadInput, match="deep model is not available"):
        method_params("deep")


@pytest.fixture(scope="module")
def face_file(tmp_path_factory, face_set, faces_of_study):
    path = tmp_path_factory.mktemp("generate") / "id02.ply"
    write_mesh(path, faces_of_study[1][1], face_set.faces)
    return path


def test_generate_writes_the_caricature_and_prints_flags(face_file, face_set, faces_of_study, tmp_path):
    out = tmp_path / "geo1.ply"
    result = run_cli("generate", "--method", "geo", "--preset", "geo1", "--set", "k=30",
                     "--input", str(face_file), "--output", str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    flags = report["quality"]
    for key in ("flipped_triangles", "self_intersections", "fixed_vertex_movement", "scale_drift",
                "log_area_ratio_spread", "distinctiveness_before", "distinctiveness_after", "ok"):
        assert key in flags
    assert report["params"]["curvature_full"] == 4.0 and report["params"]["k"] == 30
    v, f = read_mesh(out)
    np.testing.assert_array_equal(f, face_set.faces)
    expected = caricaturize("geo1", faces_of_study[1][1], face_set=face_set, k=30)
    np.testing.assert_allclose(v, expected, atol=1e-12)   # PLY keeps float64
    assert flags["distinctiveness_after"]["mahalanobis"] > flags["distinctiveness_before"]["mahalanobis"]


def test_generate_sela_on_another_mesh(tmp_path):
    sphere = trimesh.creation.icosphere(3)
    keep = sphere.vertices[sphere.faces].mean(axis=1)[:, 2] < 0.5
    cap = trimesh.Trimesh(sphere.vertices * [1.0, 1.3, 0.9], sphere.faces[keep], process=False)
    cap.remove_unreferenced_vertices()
    src = tmp_path / "cap.ply"
    write_mesh(src, cap.vertices, cap.faces)
    result = run_cli("generate", "--method", "sela", "--set", "gamma=0.2", "--input", str(src),
                     "--output", str(tmp_path / "out.obj"))
    assert result.returncode == 0, result.stderr
    flags = json.loads(result.stdout)["quality"]
    assert flags["fixed_vertex_movement"] == 0.0 and flags["distinctiveness_after"] is None


@pytest.mark.parametrize("args, message", [
    (["--method", "cubism"], "unknown method"),
    (["--method", "sela", "--set", "gamma=0.9"], "outside its range"),
    (["--method", "sela", "--set", "gamma"], "name=value"),
    (["--method", "edfm", "--preset", "geo2"], "unknown preset"),
    (["--method", "edfm", "--input", "missing.ply"], "no such file"),
])
def test_generate_bad_input_exits_2_with_one_line(face_file, tmp_path, args, message):
    full = ["generate", "--input", str(face_file), "--output", str(tmp_path / "o.ply")]
    if "--input" in args:
        i = args.index("--input")
        full[2] = str(tmp_path / args[i + 1])
        args = args[:i] + args[i + 2:]
    result = run_cli(*full, *args)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert message in result.stderr and "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_generate_wrong_topology_exits_2(tmp_path):
    sphere = trimesh.creation.icosphere(2)
    src = tmp_path / "sphere.ply"
    write_mesh(src, sphere.vertices, sphere.faces)
    result = run_cli("generate", "--method", "edfm", "--input", str(src), "--output",
                     str(tmp_path / "o.ply"))
    assert result.returncode == 2 and "topology" in result.stderr
    assert "Traceback" not in result.stderr
