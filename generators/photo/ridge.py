"""Helpers both photo regressors share: ridge maps on standardised features, folds over
identities, and the stored models of the built-in face set.

:mod:`generators.photo.calibrate` (the landmark regressor) and
:mod:`generators.photo.image_regressor` (the pixel regressor) sit above this
module and :mod:`generators.photo.fit` above both, so the imports run one way.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from caristudy_common.cache import LRUCache


def standardised_map(features, feature_mean, feature_scale, weights, target_mean) -> np.ndarray:
    """(..., K) a ridge map on standardised features: ``((x - mean) / scale) @ weights + target_mean``."""
    return ((np.asarray(features, float) - feature_mean) / feature_scale) @ weights + target_mean


def group_folds(groups: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """(m,) fold of each sample: whole groups (identities) are dealt to ``folds`` folds in a seeded random order."""
    g = np.asarray(groups)
    ids = np.unique(g)
    fold_of = dict(zip(np.random.default_rng(seed).permutation(ids), np.arange(len(ids)) % folds))
    return np.array([fold_of[i] for i in g])


def standardised_ridge(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple:
    """Ridge regression of ``y`` (m, K) on standardised ``x`` (m, p) with weight ``alpha``.

    Returns (feature_mean, feature_scale, weights, target_mean), the arguments of
    :func:`standardised_map` after the features (a constant feature keeps scale 1).
    """
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    z = (x - mean) / scale
    ym = y.mean(axis=0)
    u, s, vt = np.linalg.svd(z, full_matrices=False)
    return mean, scale, vt.T @ ((s / (s**2 + alpha))[:, None] * (u.T @ (y - ym))), ym


_LOADED = LRUCache(4)   # path of a stored regressor -> the loaded regressor


def stored_for(model, cls, path):
    """``cls.load(path)`` (loaded once) when the file exists and belongs to ``model``'s
    face set and size, else None.  Shared by the stored shape and image regressors."""
    path = Path(path)
    if not path.exists():
        return None
    reg = _LOADED.get_or_build(path, lambda: cls.load(path))
    return reg if same_model(reg.topology_key, model_key(model)) else None


#: seed of the fixed directions a landmark model is projected on for its key
KEY_SEED = 20261223
#: two keys' projections agree within this share of their largest one
KEY_TOLERANCE = 1e-9


def model_key(model) -> str:
    """Fingerprint of a landmark model (a regressor belongs to one): its
    correspondence's topology, its number of components and its mean and PCA
    basis projected on fixed seeded directions (61 numbers, 12 digits).

    Compared with :func:`same_model`, within :data:`KEY_TOLERANCE`, not as a
    hash of the raw bits: the same face set built on one BLAS thread or two
    differed in 4 of the basis's 1.4 million float32 values (7.9e-17 at most),
    which a hash cannot tell from another face set.
    """
    key = model.__dict__.get("_regressor_key")
    if key is None:
        rng = np.random.default_rng(KEY_SEED)
        mean = np.asarray(model.mean, np.float64).ravel()
        basis = np.asarray(model.basis, np.float64)
        projections = np.concatenate([[mean @ rng.standard_normal(mean.size)],
                                      rng.standard_normal(len(basis)) @ basis])
        key = (f"{model.correspondence.topology_key}:{model.n_components}:"
               + ",".join(f"{x:.12e}" for x in projections))
        object.__setattr__(model, "_regressor_key", key)
    return key


def same_model(key, other) -> bool:
    """Whether two :func:`model_key` strings name the same landmark model: the
    same topology and size, projections within :data:`KEY_TOLERANCE`.

    >>> same_model("t:2:1.0,2.0", "t:2:1.0,2.0000000000001"), same_model("t:2:1.0,2.0", "t:3:1.0,2.0")
    (True, False)
    """
    head, _, numbers = str(key).rpartition(":")
    other_head, _, other_numbers = str(other).rpartition(":")
    if head != other_head:
        return False
    try:
        a = np.array(numbers.split(","), np.float64)
        b = np.array(other_numbers.split(","), np.float64)
    except ValueError:  # a key of the older, hashed form
        return numbers == other_numbers
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= KEY_TOLERANCE * np.abs(a).max()))
