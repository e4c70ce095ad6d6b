"""Registration of scans in another topology and unit to the face set's topology.

The held-out scans are built-in identities sampled with a seed the population
does not use, with the top of the forehead cut off, remeshed (subdivided and
decimated) and scaled to millimetres, written as OBJ.  One end-to-end run of
the `register` command over three of them (~30 s) checks the acceptance
figures; the rest are cheap checks of the pieces.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from caristudy_common.errors import BadInput
from generators import registration as reg
from generators.photo.landmarks import mediapipe_available

# only what places landmarks needs MediaPipe: the cheap checks run without it
needs_mediapipe = pytest.mark.skipif(not mediapipe_available(),
                                     reason="registration places landmarks with MediaPipe")

HELD_OUT_SEED = 20261   # the population is seed 1, the study seed 0
N_SCANS = 3
SCAN_VERTICES = 8000
MEDIAN_DISTANCE_MAX = 0.005   # of the scan's extent (the acceptance figure)


@pytest.fixture(scope="module")
def scan_folder(tmp_path_factory, face_set):
    import trimesh

    from generators.faces import load_face_model, sampling

    model = load_face_model()
    identities = sampling.sample_identities(model, N_SCANS, seed=HELD_OUT_SEED)
    truth = sampling.identity_vertices(identities, model)
    folder = tmp_path_factory.mktemp("scans")
    for i, v in enumerate(truth):
        sv, sf = reg.synthetic_scan(v, face_set.faces, target_vertices=SCAN_VERTICES)
        colors = None
        if i == 0:   # a coloured scan: red rises with height, to follow onto the registered face
            t = (sv[:, 1] - sv[:, 1].min()) / np.ptp(sv[:, 1])
            colors = np.column_stack([t * 255, np.full(len(t), 90), np.full(len(t), 60)]).astype(np.uint8)
        trimesh.Trimesh(sv, sf, vertex_colors=colors, process=False).export(folder / f"scan{i}.obj")
    return folder


@pytest.fixture(scope="module")
def registered(scan_folder, tmp_path_factory):
    from caristudy.commands.register import register

    pytest.importorskip("mediapipe", reason="registration places landmarks with MediaPipe")

    out = tmp_path_factory.mktemp("registered")
    result = CliRunner().invoke(register, [str(scan_folder), "--out", str(out)])
    assert result.exit_code == 0, result.output + repr(result.exception)
    return out, result.output


def test_registered_folder_is_a_face_set_in_the_builtin_topology(registered, face_set):
    from generators.faces import FaceSet

    out, _ = registered
    fs = FaceSet.from_folder(out)
    assert len(fs) == N_SCANS and fs.topology_key == face_set.topology_key
    assert np.allclose(fs.regions, face_set.regions, atol=1e-6)
    assert np.array_equal(np.sort(fs.border), np.sort(face_set.border))
    assert (out / "registration.png").stat().st_size > 10_000


def test_registered_faces_lie_on_their_scans_and_nearest_their_own(registered, scan_folder):
    from stimuli.registration import read_scan
    from generators.faces import read_mesh

    out, output = registered
    report = json.loads((out / "registration.json").read_text())["faces"]
    assert [json.loads(line)["face"] for line in output.splitlines()[:N_SCANS]] == list(report)
    faces = None
    scans, fitted = [], []
    for name, row in report.items():
        print(f"{name}: median scan -> registered distance {row['median_distance']:.3f} mm "
              f"= {row['median_distance_fraction']:.3%} of its extent, 95th pct "
              f"{row['p95_distance']:.3f} mm, landmark error {row['landmark_error']:.2f} mm")
        assert row["units"] == "millimetres" and row["scale_per_metre"] == 1000.0
        assert row["orientation"] == "facing +z"
        assert row["median_distance_fraction"] < MEDIAN_DISTANCE_MAX
        assert row["coverage"] > 0.8
        v, f, _ = read_scan(scan_folder / row["file"])
        m = np.asarray(row["scan_to_registered"])
        scans.append((v @ m[:3, :3].T + m[:3, 3], row["scale_per_metre"]))
        rv, faces = read_mesh(out / f"{name}.ply")
        fitted.append(rv)
    # each scan is nearest its own registered face (distances in the registered frame)
    cross = np.array([[np.median(reg.surface_distances(sv, rv, faces)[0]) for rv in fitted]
                      for sv, _ in scans])
    print("median distance (mm), scan rows x registered columns:\n", np.round(cross * 1000, 2))
    assert (cross.argmin(axis=1) == np.arange(N_SCANS)).all()
    assert (np.diag(cross) * 3 < np.sort(cross, axis=1)[:, 1]).all()


def test_scan_colours_are_kept(registered):
    from plyfile import PlyData

    out, _ = registered
    ply = PlyData.read(str(out / "scan0.ply"))["vertex"]
    red, y = np.asarray(ply["red"], float), np.asarray(ply["y"], float)
    assert np.corrcoef(red, y)[0, 1] > 0.9
    assert np.abs(np.asarray(ply["green"], int) - 90).max() <= 1
    assert "red" not in PlyData.read(str(out / "scan1.ply"))["vertex"].data.dtype.names


@needs_mediapipe
def test_a_sphere_is_refused_naming_the_file(tmp_path):
    import trimesh

    from caristudy.commands.register import register

    folder = tmp_path / "scans"
    folder.mkdir()
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=90.0)
    sphere.export(folder / "ball.obj")
    result = CliRunner().invoke(register, [str(folder), "--out", str(tmp_path / "out")])
    assert isinstance(result.exception, BadInput), result.output
    assert "ball.obj" in str(result.exception) and "not a face" in str(result.exception)


def test_an_output_folder_with_other_meshes_is_refused(tmp_path):
    import trimesh

    from caristudy.commands.register import register

    (tmp_path / "scans").mkdir()
    trimesh.creation.icosphere(subdivisions=4).export(tmp_path / "scans" / "a.obj")
    (tmp_path / "out").mkdir()
    trimesh.creation.icosphere(subdivisions=1).export(tmp_path / "out" / "old.ply")
    result = CliRunner().invoke(register, [str(tmp_path / "scans"), "--out", str(tmp_path / "out")])
    assert isinstance(result.exception, BadInput) and "old.ply" in str(result.exception)


def test_far_too_few_vertices_are_refused():
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(BadInput, match="far too few vertices"):
        reg.check_scan(ico.vertices, ico.faces, "tiny.obj")


@pytest.mark.parametrize("scale, unit", [(1.0, "metres"), (1000.0, "millimetres"), (93.0, "centimetres"),
                                         (41.0, "inches"), (300.0, "unknown")])
def test_units_are_detected_from_the_similarity_scale(scale, unit):
    name, per_metre = reg.detect_units(scale)
    assert name == unit
    assert per_metre == (scale if unit == "unknown" else reg.UNITS[unit])


def test_orientations_are_rotations_that_turn_their_face_to_plus_z():
    for name, rot in reg.ORIENTATIONS.items():
        assert np.allclose(rot @ rot.T, np.eye(3)) and np.isclose(np.linalg.det(rot), 1.0), name
        axis = {"x": 0, "y": 1, "z": 2}[name.split()[1][1]]
        facing = np.zeros(3)
        facing[axis] = 1.0 if name.split()[1][0] == "+" else -1.0
        assert np.allclose(rot @ facing, [0.0, 0.0, 1.0]), name
        up = [0.0, 0.0, 1.0] if "z up" in name else [0.0, 1.0, 0.0]
        assert np.allclose(rot @ up, [0.0, 1.0, 0.0]), name


def test_camera_rays_pass_through_their_pixels():
    cam = reg.PinholeCamera(centre=(0.1, 0.2, 0.3), distance=2.0, fov_deg=25.0, size=512)
    origins, directions = cam.rays(np.array([[256.0, 256.0], [0.0, 0.0]]))
    assert np.allclose(origins, [0.1, 0.2, 2.3]) and np.allclose(directions[0], [0.0, 0.0, -1.0])
    # the top-left corner's ray leaves at half the field of view in x and y
    tan_half = np.tan(np.radians(12.5))
    assert np.allclose(directions[1] / -directions[1, 2], [-tan_half, tan_half, -1.0])


@needs_mediapipe
def test_a_build_with_register_true_gets_all_five_methods(scan_folder, tmp_path):
    """`[build] faces = SCANS, register = true`: the scans, in their own topology and in
    millimetres, get every method, and the manifest says they were registered."""
    from stimuli.build import build_set
    from stimuli.config import load_config
    from stimuli.manifest import read_manifest

    study = tmp_path / "study.toml"
    study.write_text(f'[build]\nfaces = "{scan_folder}"\nregister = true\nidentities = 2\n'
                     'size = 64\n[build.params.geo1]\ncurvature_gain = 0.25\n'
                     '[build.params.geo2]\ncurvature_gain = 0.25\n', encoding="utf-8")
    report = build_set(load_config(study), tmp_path / "set", workers=1, progress=False)
    assert not report.failures, report.summary()
    rows = read_manifest(tmp_path / "set")
    assert {r["method"] for r in rows} == {"original", "edfm", "sela", "geo1", "geo2", "deep"}
    assert all("registered to the built-in topology" in r["source"] for r in rows)


def test_register_needs_faces(tmp_path):
    from stimuli.config import load_config

    study = tmp_path / "study.toml"
    study.write_text("[build]\nregister = true\n", encoding="utf-8")
    with pytest.raises(BadInput, match="register = true needs faces"):
        load_config(study)
