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
    return reg if reg.topology_key == model_key(model) else None


def model_key(model) -> str:
    """Fingerprint of a landmark model's mean and PCA basis (a regressor belongs to one)."""
    import hashlib

    key = model.__dict__.get("_regressor_key")
    if key is None:
        digest = hashlib.sha1(np.ascontiguousarray(model.mean, np.float32).tobytes())
        digest.update(np.ascontiguousarray(model.basis, np.float32).tobytes())
        key = f"{model.correspondence.topology_key}:{model.n_components}:{digest.hexdigest()[:16]}"
        object.__setattr__(model, "_regressor_key", key)
    return key
