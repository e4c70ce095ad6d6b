"""EDFM on vertex positions (Blanz & Vetter 1999): exaggerate the difference
from the mean face in the population's PCA space.

The input, rigidly aligned onto the population mean, has PCA scores ``t``;
the caricature scales them by ``factor``.  The part of the face outside the
PCA subspace (the population keeps 99.999 % of its variance) is left as it
is, so ``factor = 1`` returns the input exactly and ``factor = 0`` gives the
mean face plus that residual.
"""
from __future__ import annotations

import weakref

import numpy as np

from generators.alignment import in_frame
from caristudy_common.params import Param, resolve
from caristudy_common.threads import one_blas_thread

SUMMARY = "EDFM on vertex positions in the population's PCA space (Blanz & Vetter 1999)"

DEFAULT_FACTOR = 1.5   # 2 crumples the nostrils and lips of some study faces
MAX_FACTOR = 4.0

PARAMS = (
    Param("factor", DEFAULT_FACTOR, 0.0, MAX_FACTOR,
          help="scale of the PCA scores (1 = the input, 0 = the mean face, >1 exaggerates)"),
)


class EdfmModel:
    """The population's PCA, with its components kept as float32 for speed
    (a face is two dense products with them; float32 halves the memory read
    and changes the result by ~1e-7 of the exaggeration)."""

    def __init__(self, stats):
        self.mean = np.asarray(stats.mean, float)
        self.components = np.ascontiguousarray(stats.components, dtype=np.float32)


def edfm(vertices, faces=None, *, model: EdfmModel, factor: float = DEFAULT_FACTOR) -> np.ndarray:
    """EDFM caricature of ``vertices`` (n, 3); ``faces`` is unused (the
    population fixes the topology) and accepted for a uniform signature."""
    v = np.asarray(vertices, float)
    if factor == 1.0:
        return v.copy()
    mean = model.mean
    comps = model.components

    def exaggerate(aligned):
        scores = comps @ (aligned - mean).ravel().astype(np.float32)
        return aligned + (factor - 1.0) * (scores @ comps).astype(np.float64).reshape(-1, 3)

    return in_frame(v, mean, exaggerate)


_MODELS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def edfm_model(face_set) -> EdfmModel:
    """The PCA model of ``face_set``'s population (built once per face set)."""
    model = _MODELS.get(face_set)
    if model is None:
        model = _MODELS[face_set] = EdfmModel(face_set.stats)
    return model


@one_blas_thread()  # the same bits on every machine (caristudy_common.threads)
def caricaturize(vertices, *, face_set, **params) -> np.ndarray:
    """The registry's entry point: EDFM of ``vertices`` (n, 3, the face set's
    topology) with ``face_set``'s population; ``params`` see :data:`PARAMS`.

    >>> from generators.faces import default_face_set
    >>> face_set = default_face_set()
    >>> face = face_set.vertices[0]
    >>> bool((caricaturize(face, face_set=face_set, factor=1.0) == face).all())   # factor 1: the face
    True
    >>> caricaturize(face, face_set=face_set, factor=1.5).shape
    (7664, 3)
    """
    values = resolve("edfm", PARAMS, params)
    return edfm(vertices, face_set.faces, model=edfm_model(face_set), **values)
