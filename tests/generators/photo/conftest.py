"""Shared fixtures: the built-in face set and skimage's astronaut (a public-domain NASA portrait)."""
import numpy as np
import pytest

from generators.photo import mediapipe_available

needs_mediapipe = pytest.mark.skipif(
    not mediapipe_available(),
    reason="MediaPipe is not installed (optional extra: pip install 'caricature-study[photo]')")


@pytest.fixture(scope="session")
def face_set():
    from generators.faces import default_face_set

    return default_face_set()


@pytest.fixture(scope="session")
def astronaut():
    data = pytest.importorskip("skimage.data", reason="scikit-image is not installed (photo extra)")
    return np.ascontiguousarray(data.astronaut())


@pytest.fixture(scope="session")
def astronaut_face(astronaut, face_set):
    if not mediapipe_available():
        pytest.skip("MediaPipe is not installed (optional extra: pip install 'caricature-study[photo]')")
    from generators.photo import face_from_photo

    return face_from_photo(astronaut, face_set=face_set)


@pytest.fixture(scope="session")
def mirrored_face(astronaut, face_set):
    if not mediapipe_available():
        pytest.skip("MediaPipe is not installed (optional extra: pip install 'caricature-study[photo]')")
    from generators.photo import face_from_photo

    return face_from_photo(np.ascontiguousarray(astronaut[:, ::-1]), face_set=face_set)
