"""`caristudy generate` with an expression and with a photo as input."""
import subprocess
import sys

import numpy as np
import pytest

from generators.faces import load_face_model, read_mesh, study_faces, write_mesh

CLI = [sys.executable, "-m", "caristudy.cli", "generate"]


@pytest.fixture(scope="module")
def face(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gen")
    write_mesh(folder / "id01.ply", study_faces(n=1)[1][0], load_face_model().faces)
    return folder


def run(*args):
    return subprocess.run(CLI + list(args), capture_output=True, text=True)


def test_expression_is_applied_after_the_caricature(face):
    plain = face / "plain.ply"
    zero = face / "zero.ply"
    smile = face / "smile.ply"
    assert run("--method", "edfm", "--input", str(face / "id01.ply"), "--output", str(plain)).returncode == 0
    r = run("--method", "edfm", "--input", str(face / "id01.ply"), "--output", str(zero),
            "--expression", "smile", "--strength", "0")
    assert r.returncode == 0, r.stderr
    r = run("--method", "edfm", "--input", str(face / "id01.ply"), "--output", str(smile),
            "--expression", "smile", "--strength", "1.5")
    assert r.returncode == 0, r.stderr
    p, z, s = (read_mesh(x)[0] for x in (plain, zero, smile))
    np.testing.assert_allclose(z, p, atol=1e-12)  # t = 0 is the caricature itself
    assert np.abs(s - p).max() > 1e-3  # a visible expression (metres)


def test_bad_expression_and_strength_exit_2(face):
    for extra in (["--expression", "grin"], ["--expression", "smile", "--strength", "99"]):
        r = run("--method", "sela", "--input", str(face / "id01.ply"), "--output", str(face / "x.ply"), *extra)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert not (face / "x.ply").exists()


def test_photo_input_gives_a_textured_caricature(face):
    pytest.importorskip("mediapipe", reason="needs the photo extra (MediaPipe)")
    from skimage import data, io

    photo = face / "astronaut.png"
    io.imsave(photo, data.astronaut())
    out = face / "astronaut_sela.ply"
    r = run("--method", "sela", "--input-photo", str(photo), "--output", str(out))
    assert r.returncode == 0, r.stderr
    import trimesh

    mesh = trimesh.load(out, process=False)
    assert len(mesh.vertices) == load_face_model().n_vertices
    colors = np.asarray(mesh.visual.vertex_colors)[:, :3]
    assert colors.std() > 5  # the photo's colours, not one flat value
    r = run("--method", "sela", "--input-photo", str(face / "id01.ply"), "--output", str(out))
    assert r.returncode == 2
