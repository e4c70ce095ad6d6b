"""The committed model: caricatures of held-out identities, and the method's interface."""
import importlib.util
import subprocess
import sys

import numpy as np
import pytest
import torch

from caristudy_common.errors import BadInput
from generators.deep.evaluate import DomainClassifier, summary
from generators.deep.method import PARAMS, caricaturize
from generators.deep.model import DEFAULT_MODEL_DIR, load_model
from generators.faces import default_face_set, load_face_model, read_mesh, write_mesh
from generators.faces.sampling import identity_vertices, sample_identities

HELD_OUT_SEED = 2024     # the built-in population is seed 1, the caricature set seed 2
N_HELD_OUT = 24
MAX_MEDIAN_FLIPPED = 20  # flipped triangles per face (of 15,040): the "about the stage-1 model's 19"
MAX_FLIPPED = 200        # on any one face


@pytest.fixture(scope="module")
def face_set():
    return default_face_set()


@pytest.fixture(scope="module")
def model():
    return load_model()


@pytest.fixture(scope="module")
def held_out():
    fm = load_face_model()
    return identity_vertices(sample_identities(fm, N_HELD_OUT, HELD_OUT_SEED), fm)


@pytest.fixture(scope="module")
def classifier(face_set):
    return DomainClassifier.fit(face_set.vertices, face_set.caricatures.vertices)


def test_classifier_tells_held_out_faces_from_held_out_caricatures(classifier, held_out):
    from generators.faces.sampling import sample_caricatures

    fm = load_face_model()
    caricatures = identity_vertices(sample_caricatures(fm, N_HELD_OUT, HELD_OUT_SEED)[0], fm)
    assert (classifier.decision(held_out) < 0).mean() >= 0.95
    assert (classifier.decision(caricatures) > 0).mean() >= 0.95


@pytest.mark.parametrize("source", ["dataset", "latent"])
def test_outputs_are_caricatures_that_keep_their_identity(model, face_set, held_out, classifier, source):
    outputs = np.stack([caricaturize(v, face_set=face_set, seed=i, style_source=source)
                        for i, v in enumerate(held_out)])
    s = summary(classifier, held_out, outputs)
    assert s["inputs_caricature_fraction"] <= 0.05, s
    # measured on the committed model: dataset 0.83, latent 0.96 (inputs: 0.0)
    assert s["outputs_caricature_fraction"] >= 0.75, s
    assert s["outputs_mean_decision"] > s["inputs_mean_decision"] + 1.5, s
    assert s["identity_kept_fraction"] >= 0.95, s


def test_reference_styles_caricature_and_differ(model, face_set, held_out, classifier):
    # one reference caricature per face (built-in caricature i for face i)
    refs = face_set.caricatures.vertices[:len(held_out)]
    out = np.stack([caricaturize(v, face_set=face_set, style_reference=r) for v, r in zip(held_out, refs)])
    s = summary(classifier, held_out, out)
    # measured on the committed model: 0.75 of the outputs, mean decision -1.49 -> +0.72
    assert s["outputs_caricature_fraction"] >= 0.65, s
    assert s["outputs_mean_decision"] > s["inputs_mean_decision"] + 1.5, s
    assert s["identity_kept_fraction"] >= 0.95, s
    # two styles give two different caricatures of the same face
    a = np.stack([caricaturize(v, face_set=face_set, style_reference=refs[0]) for v in held_out[:6]])
    b = np.stack([caricaturize(v, face_set=face_set, style_reference=refs[7]) for v in held_out[:6]])
    gap = np.sqrt(((a - b) ** 2).sum(-1).mean(-1))
    assert gap.min() > 2e-4, gap


def test_output_keeps_topology_and_is_deterministic(model, face_set, held_out):
    v = held_out[0]
    out = caricaturize(v, face_set=face_set, seed=7)
    assert out.shape == v.shape and out.dtype == np.float64 and np.isfinite(out).all()
    assert np.array_equal(out, caricaturize(v, face_set=face_set, seed=7))
    assert not np.allclose(out, caricaturize(v, face_set=face_set, seed=8))
    assert np.allclose(caricaturize(v, face_set=face_set, seed=7, strength=0.0), v, atol=1e-12)
    half = caricaturize(v, face_set=face_set, seed=7, strength=0.5)
    assert np.allclose(half, (v + out) / 2, atol=1e-9)


def test_outputs_exaggerate_like_the_caricature_set_without_ripples(model, face_set, held_out, classifier):
    """Issue #16 item 3: the raw output (no smoothing) moves as far from its input as the
    stand-in caricatures lie from their sources, and is no rougher than they are."""
    from generators.deep.evaluate import caricature_pairs, displacements_mm, roughness

    sources, cars = caricature_pairs(100)
    outputs = np.stack([caricaturize(v, face_set=face_set, seed=i) for i, v in enumerate(held_out)])
    disp, car_disp = displacements_mm(held_out, outputs), displacements_mm(sources, cars)
    # measured on the committed model: see docs/deep.md (Measured)
    assert np.median(disp) >= 0.8 * np.median(car_disp), (np.median(disp), np.median(car_disp))
    s = summary(classifier, held_out, outputs)
    assert s["outputs_caricature_fraction"] >= 0.9, s
    assert s["identity_kept_fraction"] == 1.0, s
    rough = roughness(outputs - held_out, model.transfer, model.transfer.work_faces)
    car_rough = roughness(cars - sources, model.transfer, model.transfer.work_faces)
    assert np.median(rough) <= np.median(car_rough), (np.median(rough), np.median(car_rough))


def test_smoothing_keeps_the_large_scale_change(face_set, held_out, classifier):
    raw = np.stack([caricaturize(v, face_set=face_set, seed=i) for i, v in enumerate(held_out[:8])])
    smooth = np.stack([caricaturize(v, face_set=face_set, seed=i, smoothing=1.0)
                       for i, v in enumerate(held_out[:8])])
    s = summary(classifier, held_out[:8], smooth)
    assert s["outputs_mean_decision"] > s["inputs_mean_decision"] + 0.8, s
    assert s["identity_kept_fraction"] == 1.0, s
    # the raw displacement is already smooth: smoothing keeps most of it
    d_raw = np.sqrt(((raw - held_out[:8]) ** 2).sum(-1).mean(-1))
    d_smooth = np.sqrt(((smooth - held_out[:8]) ** 2).sum(-1).mean(-1))
    assert (d_smooth > 0.75 * d_raw).all() and (d_smooth < d_raw).all()


def test_rigid_motion_of_the_input_moves_the_output_alike(face_set, held_out):
    v = held_out[1]
    a = np.radians(20)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = v @ rot.T + np.array([0.3, -1.0, 0.2])
    out = caricaturize(v, face_set=face_set, seed=1)
    out_moved = caricaturize(moved, face_set=face_set, seed=1)
    assert np.abs(out_moved - (out @ rot.T + np.array([0.3, -1.0, 0.2]))).max() < 1e-6


def test_reference_file_equals_reference_array(face_set, held_out, tmp_path):
    ref = face_set.caricatures.vertices[3]
    path = write_mesh(tmp_path / "ref.ply", ref, face_set.faces)
    from_file = caricaturize(held_out[2], face_set=face_set, style_reference=str(path))
    from_array = caricaturize(held_out[2], face_set=face_set, style_reference=read_mesh(path)[0])
    assert np.allclose(from_file, from_array)


def test_bad_inputs_raise_bad_input(face_set, held_out, tmp_path):
    v = held_out[0]
    with pytest.raises(BadInput, match="vertices"):
        caricaturize(v[:-5], face_set=face_set)
    with pytest.raises(BadInput, match="no trained model"):
        caricaturize(v, face_set=face_set, model_dir=str(tmp_path / "nowhere"))
    garbage = tmp_path / "garbage.ply"
    garbage.write_text("this is not a mesh")
    with pytest.raises(BadInput, match="garbage.ply"):
        caricaturize(v, face_set=face_set, style_reference=str(garbage))
    small = write_mesh(tmp_path / "small.ply", load_face_model().template * 0.1, load_face_model().coarse_faces)
    with pytest.raises(BadInput, match="topology"):
        caricaturize(v, face_set=face_set, style_reference=str(small))
    with pytest.raises(BadInput, match="style_source"):
        caricaturize(v, face_set=face_set, style_source="nonsense")
    with pytest.raises(BadInput, match="strength"):
        caricaturize(v, face_set=face_set, strength=-1)
    with pytest.raises(BadInput, match="unknown parameter"):
        caricaturize(v, face_set=face_set, gamma=1)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "model.pt").write_bytes(b"not a torch file")
    with pytest.raises(BadInput, match="readable model"):
        caricaturize(v, face_set=face_set, model_dir=str(broken))


def test_params_are_declared():
    names = {p.name for p in PARAMS}
    assert {"seed", "style_reference", "strength", "model_dir"} <= names
    assert (DEFAULT_MODEL_DIR / "model.pt").is_file()
    assert sum(f.stat().st_size for f in DEFAULT_MODEL_DIR.rglob("*") if f.is_file()) < 20e6


@pytest.mark.skipif(importlib.util.find_spec("generators.registry") is None,
                    reason="the method registry (generators.registry) is not in this checkout yet")
def test_generate_command_runs_deep(face_set, tmp_path):
    names, verts = ["a"], default_face_set().vertices[:1]
    src = write_mesh(tmp_path / "in.ply", verts[0], face_set.faces)
    ref = write_mesh(tmp_path / "ref.ply", face_set.caricatures.vertices[5], face_set.faces)
    out = tmp_path / "out.ply"
    run = subprocess.run([sys.executable, "-m", "caristudy.cli", "generate", "--method", "deep", "--input",
                          str(src), "--output", str(out), "--set", f"style_reference={ref}"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    v, f = read_mesh(out)
    assert np.array_equal(f, face_set.faces) and v.shape == verts[0].shape
    expected = caricaturize(verts[0], face_set=face_set, style_reference=str(ref))
    assert np.abs(v - expected).max() < 1e-6
    bad = subprocess.run([sys.executable, "-m", "caristudy.cli", "generate", "--method", "deep", "--input",
                          str(src), "--output", str(out), "--set", f"style_reference={tmp_path / 'none.ply'}"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("error:") and "Traceback" not in bad.stderr
    del names


def test_sheet_command_renders_identities_by_styles(tmp_path):
    from click.testing import CliRunner
    from PIL import Image

    from caristudy.commands.deep import deep

    out = tmp_path / "sheet.png"
    result = CliRunner().invoke(deep, ["sheet", "--out", str(out), "--identities", "1", "--styles", "0,1",
                                       "--size", "64"])
    assert result.exit_code == 0, result.output
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[1] == 3 * 64 and img.shape[0] > 2 * 64       # header row + one identity, 3 columns
    # every cell of the identity row shows a face (not just background)
    row = img[-64:]
    for c in range(3):
        cell = row[:, c * 64:(c + 1) * 64]
        assert (np.abs(cell.astype(int) - cell[0, 0].astype(int)).sum(-1) > 30).mean() > 0.1
    bad = CliRunner().invoke(deep, ["sheet", "--out", str(out), "--styles", "a,b"])
    assert bad.exit_code != 0 and "--styles" in str(bad.exception)


def test_caricature_pairs_redraw_the_built_in_set(face_set):
    from generators.deep.evaluate import caricature_pairs, displacements_mm

    sources, cars = caricature_pairs(4)
    assert np.abs(cars - face_set.caricatures.vertices[:4]).max() < 1e-12
    d = displacements_mm(sources, cars)
    assert d.shape == (4,) and (d > 0.5).all() and (d < 20).all()


def test_outputs_do_not_fold(face_set, held_out):
    """The raw output turns (almost) no triangle over: the model committed before the fold
    term had a median of 64.5 flipped triangles (of 15,040) on these 24 faces, up to 334, and
    123.5 on the 12 study identities; the stage-1 model 19 there."""
    from generators.operators import turned_over
    from generators.faces import study_faces

    _, study, _ = study_faces()
    for inputs in (held_out, study):
        outputs = np.stack([caricaturize(v, face_set=face_set, seed=i) for i, v in enumerate(inputs)])
        flipped = turned_over(inputs, outputs, face_set.faces).sum(axis=-1)
        # measured on the committed model: see docs/deep.md (Measured)
        assert np.median(flipped) <= MAX_MEDIAN_FLIPPED and flipped.max() <= MAX_FLIPPED, flipped
