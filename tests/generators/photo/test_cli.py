"""`caristudy faces from-photo`: files written, exit codes and messages."""
import json

import numpy as np
import pytest

from caristudy.cli import main
from tests.generators.photo.conftest import needs_mediapipe

pytestmark = needs_mediapipe


def _run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    captured = capsys.readouterr()
    return exc.value.code, captured.out, captured.err


@pytest.fixture(scope="module")
def photo_files(tmp_path_factory, astronaut):
    from PIL import Image

    folder = tmp_path_factory.mktemp("photos")
    Image.fromarray(astronaut).save(folder / "astronaut.jpg", quality=95)
    from skimage import data

    Image.fromarray(data.coffee()).save(folder / "coffee.png")
    Image.fromarray(np.concatenate([astronaut, astronaut], axis=1)).save(folder / "two.png")
    Image.fromarray(astronaut).resize((150, 150)).save(folder / "tiny.png")
    return folder


def test_from_photo_writes_a_coloured_mesh_of_the_face_set(photo_files, tmp_path, capsys, face_set):
    from plyfile import PlyData

    from generators.faces import read_mesh

    out = tmp_path / "face.ply"
    overlay = tmp_path / "overlay.png"
    code, stdout, _ = _run(["faces", "from-photo", str(photo_files / "astronaut.jpg"), "--out", str(out),
                            "--texture-style", "orange", "--overlay", str(overlay)], capsys)
    assert code == 0
    summary = json.loads(stdout)
    assert summary["texture_style"] == "orange"
    assert summary["reprojection_error_px"] < 3.5     # 3.0 px measured (docs/photo.md)
    assert abs(summary["camera"]["yaw_deg"]) < 10
    vertices, faces = read_mesh(out)
    assert vertices.shape == (face_set.n_vertices, 3)
    assert np.array_equal(faces, face_set.faces)
    ply = PlyData.read(str(out))["vertex"]
    rgb = np.column_stack([ply["red"], ply["green"], ply["blue"]]).astype(int)
    assert (rgb[:, 0] >= rgb[:, 2]).mean() > 0.95  # orange: red over blue
    from PIL import Image

    assert Image.open(overlay).size[0] >= 512


@pytest.mark.parametrize("name, message", [("coffee.png", "no face found"),
                                           ("two.png", "2 faces found"),
                                           ("tiny.png", "too small"),
                                           ("missing.png", "no such file")])
def test_bad_photos_exit_2_naming_the_problem(photo_files, tmp_path, capsys, name, message):
    code, _, err = _run(["faces", "from-photo", str(photo_files / name), "--out", str(tmp_path / "f.ply")],
                        capsys)
    assert code == 2
    assert err.startswith("error: ") and message in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_bad_options_exit_2(photo_files, tmp_path, capsys):
    code, _, _ = _run(["faces", "from-photo", str(photo_files / "astronaut.jpg"), "--out",
                       str(tmp_path / "f.ply"), "--texture-style", "purple"], capsys)
    assert code == 2
    code, _, err = _run(["faces", "from-photo", str(photo_files / "astronaut.jpg"), "--out",
                         str(tmp_path / "f.stl")], capsys)
    assert code == 2 and "unsupported mesh format" in err
