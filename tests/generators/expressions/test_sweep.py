"""Strength sweeps of an expression (generators.expressions.sweep)."""
import numpy as np
import pytest

from caristudy_common.errors import BadInput
from generators.expressions import express, sweep
from generators.faces import study_faces


@pytest.fixture(scope="module")
def face():
    return study_faces(1)[1][0]


def test_frames_sweep_the_strength(face):
    v = face
    ts, frames = sweep.expression_frames(v, "smile", t_max=1.5, n_frames=7)
    np.testing.assert_allclose(ts, np.linspace(0, 1.5, 7))
    assert np.array_equal(frames[0], v)
    np.testing.assert_allclose(frames[-1], express(v, "happy", 1.5))
    step = [np.abs(b - a).max() for a, b in zip(frames, frames[1:])]
    assert np.allclose(step, step[0])          # even steps: the map is linear in t
    with pytest.raises(BadInput, match="frames"):
        sweep.strengths(1.5, 1)
    with pytest.raises(BadInput, match="above 0"):
        sweep.strengths(0.0, 5)
