"""Previews: frontal and study views, turntable GIFs."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from caristudy_common.errors import BadInput
from stimuli.preview import load_inputs, render_views, save_turntable, save_views, turntable_frames
from stimuli.render import RenderSettings

SMALL = RenderSettings(size=64)


def test_turntable_gif_sweeps_and_loops(tmp_path, faces):
    _, vertices, triangles = faces
    frames = turntable_frames(vertices[0], triangles, frames=6, sweep=60, settings=SMALL)
    assert len(frames) == 6 and all(f.shape == (64, 64, 3) for f in frames)
    assert not np.array_equal(frames[0], frames[3]), "the face turns"
    # -60 ... +60 and back: frame k and frame 6 - k show the same yaw
    assert np.array_equal(frames[1], frames[5]) and np.array_equal(frames[2], frames[4])
    path = save_turntable(frames, tmp_path / "turn.gif")
    with Image.open(path) as gif:
        assert gif.n_frames == 6 and gif.info.get("loop") == 0
    with pytest.raises(BadInput, match="gif"):
        save_turntable(frames, tmp_path / "turn.avi")


def test_study_and_frontal_views_of_builtin_ids(tmp_path):
    meshes, triangles = load_inputs(["id02", "id01"])
    assert [label for label, _ in meshes] == ["id02", "id01"]
    images = render_views(meshes, triangles, views=("study", "frontal"), settings=SMALL)
    assert [label for label, _ in images] == ["id02 study", "id01 study", "id02 frontal", "id01 frontal"]
    assert not np.array_equal(images[0][1], images[2][1])
    sheet = save_views(images, tmp_path / "views.png")
    with Image.open(sheet) as im:
        assert im.size[0] == 4 * 64
    with pytest.raises(BadInput, match="built-in identities are"):
        load_inputs(["id00"])
    with pytest.raises(BadInput, match="no such file"):
        load_inputs([str(tmp_path / "nope.ply")])
    with pytest.raises(BadInput, match="unknown view"):
        render_views(meshes, triangles, views=("profile",), settings=SMALL)
