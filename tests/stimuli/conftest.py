"""Shared fixtures: the built-in study faces and one small offscreen renderer."""
from __future__ import annotations

import numpy as np
import pytest

SIZE = 128  # small images keep the suite fast; the geometry tests only need a few pixels


@pytest.fixture(scope="session")
def faces():
    """(names, vertices (3, n, 3), triangles) of three built-in study identities."""
    from generators.faces import load_face_model, study_faces

    names, vertices, _ = study_faces(n=3)
    return names, np.asarray(vertices), np.asarray(load_face_model().faces)


@pytest.fixture(scope="session")
def renderer():
    from stimuli.render import Renderer

    with Renderer(SIZE) as r:
        yield r


@pytest.fixture(scope="session")
def generator_methods():
    """The caricature methods the build tests generate, and why none when empty.

    Only edfm is built in the tests (its quality flags, a self-intersection
    test of every result, take seconds per mesh).
    """
    import generators

    listed = [m for m in ("edfm",) if m in generators.METHODS]
    return listed, "" if listed else "generators does not list edfm"
