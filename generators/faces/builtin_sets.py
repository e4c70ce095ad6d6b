"""The built-in face set: a sampled population with a stand-in caricature set,
and the study's identities.  Meshes are cached (coarse, aligned) in the cache
directory; building them from a cold cache takes a few seconds."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from tqdm import tqdm

from caristudy_common.cache import disk_cached_arrays
from caristudy_common.paths import cache_dir
from generators.faces import albedo, face_model, sampling
from generators.faces.faceset import FaceSet

POPULATION_SIZE = 1000
CARICATURE_SET_SIZE = 1000
POPULATION_SEED = 1
CARICATURE_SEED = 2
STUDY_SEED = 0
CARICATURE_DESCRIPTION = (
    "built-in stand-in caricature set (no 3D caricature data set can be downloaded here): "
    "sampled identities with their most distinctive modifiers exaggerated 1.5-3x, one of "
    "Redman's five head types, and sometimes one feature enlarged")


def _coarse_cached(kind: str, n: int, seed: int, make) -> np.ndarray:
    path = cache_dir("faces") / f"{kind}_v{face_model.MODEL_VERSION}_n{n}_s{seed}.npz"

    def build():
        model = face_model.load_face_model()
        identities = make(model)
        return {"coarse": np.stack([
            sampling.procrustes_align(sampling.coarse_vertices(i, model), model.template)
            for i in tqdm(identities, desc=f"building {kind}", unit="face", disable=n < 200,
                          leave=False)])}

    return disk_cached_arrays(path, build)["coarse"]


def builtin_caricatures(n: int = CARICATURE_SET_SIZE, seed: int = CARICATURE_SEED) -> FaceSet:
    model = face_model.load_face_model()
    coarse = _coarse_cached("caricatures", n, seed,
                            lambda m: sampling.sample_caricatures(m, n, seed)[0])
    return FaceSet(model.fine(coarse), model.faces, model.regions, model.border,
                   tuple(f"caricature{i:04d}" for i in range(n)), description=CARICATURE_DESCRIPTION,
                   uv=albedo.mask_uv())


def builtin_population(n: int = POPULATION_SIZE, seed: int = POPULATION_SEED,
                       caricatures: int = CARICATURE_SET_SIZE) -> FaceSet:
    """The population the statistics come from, with the caricature set attached."""
    model = face_model.load_face_model()
    coarse = _coarse_cached("population", n, seed, lambda m: sampling.sample_identities(m, n, seed))
    car = builtin_caricatures(caricatures) if caricatures else None
    return FaceSet(model.fine(coarse), model.faces, model.regions, model.border,
                   tuple(f"face{i:04d}" for i in range(n)), car,
                   description=f"built-in population of {n} identities sampled from anny "
                               f"{face_model.anny_data.ANNY_VERSION} (seed {seed})",
                   uv=albedo.mask_uv())


@lru_cache(maxsize=1)
def default_face_set() -> FaceSet:
    """The built-in face set every generator uses by default (cached in memory)."""
    return builtin_population()


def study_faces(n: int = 12, seed: int = STUDY_SEED):
    """The study's identities (default 12: 4 female, 8 male).

    Returns
    -------
    names : list of str, ``id01``, ``id02``, ...
    vertices : (n, v, 3) float64
    identities : list of sampling.Identity
    """
    model = face_model.load_face_model()
    identities = sampling.study_identities(model, seed=seed, n=n)
    vertices = sampling.identity_vertices(identities, model)
    names = [f"id{i + 1:02d}" for i in range(n)]
    return names, vertices, identities
