"""The normalised face frame the Facial Deformation Tables live in.

Every mask of a face set has the same openings (outer contour, mouth slit,
two eyes), so three landmarks can be read off any identity: the centres of
the two eye openings and of the mouth opening.  The frame puts their centroid
at the origin, +x from the right eye to the left eye (the character's left),
+y from the mouth up to the eyes, +z out of the face, and divides by their RMS
distance from the centroid (about 4 cm on an adult).  A table fitted on one
face then applies to any identity, at any position, rotation and scale: the
landmarks follow the identity, so the polynomials act on its own features.

Landmark detection needs the usual face-set orientation only roughly (+y up:
of the inner openings, the two highest are the eyes).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from caristudy_common.errors import BadInput


@dataclass(frozen=True)
class Openings:
    """Boundary loops of a facial mask topology (vertex index arrays)."""

    contour: np.ndarray
    mouth: np.ndarray
    eye_left: np.ndarray
    eye_right: np.ndarray


def _loops(faces: np.ndarray) -> list:
    from generators.faces.faceset import boundary_loops

    return boundary_loops(faces)


@lru_cache(maxsize=8)
def _openings_cached(faces_bytes: bytes, n_faces: int, reference_bytes: bytes) -> Openings:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(n_faces, 3)
    reference = np.frombuffer(reference_bytes, dtype=np.float64).reshape(-1, 3)
    loops = sorted(_loops(faces), key=len, reverse=True)
    if len(loops) < 4:
        raise BadInput(f"expressions need a facial mask with an outer contour, a mouth opening and "
                       f"two eye openings; this topology has {len(loops)} boundary loops")
    inner = sorted(loops[1:4], key=lambda l: reference[l, 1].mean())
    mouth, eyes = inner[0], inner[1:]
    eyes = sorted(eyes, key=lambda l: reference[l, 0].mean())
    return Openings(contour=loops[0], mouth=mouth, eye_left=eyes[1], eye_right=eyes[0])


def find_openings(reference: np.ndarray, faces: np.ndarray) -> Openings:
    """The four openings of a mask, named from a reference shape (+y up, +x = character's left)."""
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    reference = np.ascontiguousarray(reference, dtype=np.float64)
    return _openings_cached(faces.tobytes(), len(faces), reference.tobytes())


@dataclass(frozen=True)
class FaceFrame:
    """Similarity transform to normalised face coordinates: ``u = R (x - origin) / scale``.

    origin : (3,), rotation : (3, 3) rows = frame axes in world coordinates, scale : float
    """

    origin: np.ndarray
    rotation: np.ndarray
    scale: float

    def to_frame(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x) - self.origin) @ self.rotation.T / self.scale

    def vector_to_world(self, d: np.ndarray) -> np.ndarray:
        """Displacements in frame units -> world displacements."""
        return self.scale * (np.asarray(d) @ self.rotation)

    def from_frame(self, u: np.ndarray) -> np.ndarray:
        return self.origin + self.vector_to_world(u)


def landmarks(vertices: np.ndarray, openings: Openings) -> dict:
    """Centres of the left eye, right eye and mouth openings."""
    v = np.asarray(vertices, dtype=float)
    return {"eye_left": v[openings.eye_left].mean(axis=0),
            "eye_right": v[openings.eye_right].mean(axis=0),
            "mouth": v[openings.mouth].mean(axis=0)}


def face_frame(vertices: np.ndarray, openings: Openings) -> FaceFrame:
    """The normalised frame of one identity (see the module docstring)."""
    lm = landmarks(vertices, openings)
    el, er, m = lm["eye_left"], lm["eye_right"], lm["mouth"]
    origin = (el + er + m) / 3.0
    ex = el - er
    if np.linalg.norm(ex) <= 0:
        raise BadInput("the two eye openings coincide: cannot place the face frame")
    ex = ex / np.linalg.norm(ex)
    up = (el + er) / 2.0 - m
    ey = up - (up @ ex) * ex
    if np.linalg.norm(ey) <= 0:
        raise BadInput("the mouth lies on the line through the eyes: cannot place the face frame")
    ey = ey / np.linalg.norm(ey)
    ez = np.cross(ex, ey)
    scale = float(np.sqrt(np.mean([np.sum((p - origin) ** 2) for p in (el, er, m)])))
    return FaceFrame(origin=origin, rotation=np.stack([ex, ey, ez]), scale=scale)
