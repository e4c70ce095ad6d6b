"""Animation export, sheets and the click commands (stimuli.animation)."""
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from caristudy.commands.expressions import animate_command, expressions, sheet_command
from caristudy_common.errors import BadInput
from generators.faces import load_face_model, study_faces
from stimuli import animation


@pytest.fixture(scope="module", autouse=True)
def single_threaded_blas():
    """Expressions are small matrix products: one BLAS thread is fastest on a shared machine."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def face():
    return study_faces(1)[1][0], load_face_model().faces


def test_gif_holds_every_frame(tmp_path):
    images = [np.full((24, 24, 3), 20 * i, dtype=np.uint8) for i in range(5)]
    path = animation.write_animation(tmp_path / "a.gif", images, fps=10, hold=2, bounce=True)
    with Image.open(path) as gif:
        assert gif.info["loop"] == 0
        colours, total = [], 0
        for k in range(gif.n_frames):
            gif.seek(k)
            colours.append(int(np.asarray(gif.convert("L"))[0, 0]))
            total += gif.info["duration"]
    # held ends, the sweep, and back down; Pillow merges repeated frames into longer ones
    assert total == (2 + 5 + 2 + 3) * 100
    assert colours == [0, 20, 40, 60, 80, 60, 40, 20]
    with pytest.raises(BadInput, match=".gif or .mp4"):
        animation.write_animation(tmp_path / "a.avi", images)
    with pytest.raises(BadInput, match="no such folder"):
        animation.write_animation(tmp_path / "missing" / "a.gif", images)


def test_animate_renders_a_gif(face, tmp_path):
    pytest.importorskip("pyrender")
    v, f = face
    path = animation.animate(v, f, "surprise", tmp_path / "s.gif", t_max=1.5, n_frames=3, size=64)
    with Image.open(path) as gif:
        assert gif.size == (64, 64)
        frames = []
        for k in range(gif.n_frames):          # held frames are merged: t = 0, 0.75, 1.5, 0.75
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")).astype(int))
    assert len(frames) == 4
    assert np.abs(frames[0] - frames[2]).sum() > np.abs(frames[0] - frames[1]).sum() > 0
    assert np.array_equal(frames[1], frames[3])


def test_commands(tmp_path):
    pytest.importorskip("pyrender")
    runner = CliRunner()
    result = runner.invoke(expressions, ["list"])
    assert result.exit_code == 0
    assert "happy: AU6 cheek raiser" in result.output and "mouthSmileLeft" in result.output
    out = tmp_path / "smile.gif"
    result = runner.invoke(animate_command, ["--expression", "smile", "--identity", "id02", "--out", str(out),
                                             "--frames", "2", "--size", "48"])
    assert result.exit_code == 0, result.output
    assert out.exists()
    result = runner.invoke(animate_command, ["--expression", "grin", "--out", str(out)])
    assert isinstance(result.exception, BadInput) and "unknown expression" in str(result.exception)
    result = runner.invoke(sheet_command, ["--out", str(tmp_path / "s.png"), "--strengths", "1,x"])
    assert isinstance(result.exception, BadInput)
    result = runner.invoke(animate_command, ["--expression", "sad", "--identity", "id99", "--out", str(out)])
    assert isinstance(result.exception, BadInput) and "id99" in str(result.exception)


def test_expression_sheet_has_a_row_per_expression(face):
    pytest.importorskip("pyrender")
    v, f = face
    sheet = animation.expression_sheet(v, f, strengths=(1.0,), expressions=("happy", "sad"), size=48)
    # neutral + one strength per row, a row-label strip on the left, a column-label strip on top
    assert sheet.size == (72 + 2 * 48, 18 + 2 * 48)
    with pytest.raises(BadInput, match="style"):
        animation.expression_sheet(v, f, strengths=(1.0,), expressions=("happy",), style="oil", size=48)
