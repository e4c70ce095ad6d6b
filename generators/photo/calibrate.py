"""A shape regressor calibrated on renders: what MediaPipe's landmarks say about the shape.

MediaPipe's landmark network carries its own shape prior: on renders of known
faces its landmarks follow the true faces' deviations from the mean only in
part, and the geometric fit (:func:`generators.photo.fit.fit_landmarks`)
inherits that.  The relation between what the detector returns and the true
shape can be measured, though: render identities of the face set's own
distribution (not the population's, not the benchmark's), run the detector and
the fit, and estimate the linear minimum-mean-square-error map from

- the detector's 3D landmarks (x, y and its relative depth z), freed of the
  pose by a similarity alignment to the mean face's landmarks (468 x 3), and
- the geometric fit's standardised PCA coefficients (K),

to the true identity's coefficients (ridge regression on standardised
features; its weight is chosen by cross-validation over identities).  Every
training render also enters mirrored (the mirrored detection, the mirrored
true face), and a prediction is averaged with the mirrored prediction of the
mirrored detection, so a mirrored photo gives the mirrored face.  The fit
then centres its shape prior on the regressor's shape and refits.

The training renders come from the caller (``benchmarks/photo_shape.py
--calibrate``): the generators render nothing.  The result for the built-in
face set is stored as ``data/shape_regressor.npz``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from generators.alignment import umeyama
from generators.photo.ridge import group_folds, standardised_map, standardised_ridge, stored_for

DATA_FILE = Path(__file__).parent / "data" / "shape_regressor.npz"
FORMAT_VERSION = 1
RIDGE_ALPHAS = (0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0)   # candidate weights (standardised features)
CV_FOLDS = 5


def shape_features(points: np.ndarray, depth: np.ndarray, coefficients: np.ndarray, model) -> np.ndarray:
    """(468 * 3 + K,) features of one detection: pose-free landmarks (metres) and the fit's coefficients.

    points : (468, 2) px; depth : (468,) MediaPipe's relative depth (px); coefficients : (K,)
    model : :class:`generators.photo.fit.LandmarkModel`
    """
    obs = np.column_stack([points[:, 0], -points[:, 1], -np.asarray(depth, float)])  # y up, z to the viewer
    s, rot, t = umeyama(obs, model.landmark_mean, np.ones(len(obs)))
    aligned = s * obs @ rot.T + t - model.landmark_mean
    return np.concatenate([aligned.ravel(), np.asarray(coefficients, float)])


@dataclass(frozen=True, eq=False)
class MirrorMaps:
    """How a mirror image (x -> -x) acts on the landmarks and on the PCA coefficients.

    landmarks : (468,) index of each landmark's mirror partner
    matrix, offset : the mirrored face of coefficients a has coefficients ``matrix @ a + offset``
    (least squares in the basis; the population is nearly symmetric, so nearly exact)
    """

    landmarks: np.ndarray
    matrix: np.ndarray
    offset: np.ndarray

    @classmethod
    def of(cls, model) -> "MirrorMaps":
        cached = model.__dict__.get("_mirror_maps")
        if cached is None:
            from generators.photo.correspondence import vertex_mirror

            mean = model.mean
            idx = vertex_mirror(mean)
            centre = float(np.median(mean[:, 0]))
            n, k = len(mean), model.n_components
            basis = model.basis.reshape(n, 3, k)
            mirrored = basis[idx] * np.array([-1.0, 1.0, 1.0])[None, :, None]
            mean_m = mean[idx] * [-1.0, 1.0, 1.0] + [2 * centre, 0.0, 0.0]
            sol, *_ = np.linalg.lstsq(model.basis, np.column_stack([mirrored.reshape(3 * n, k),
                                                                   (mean_m - mean).ravel()]), rcond=None)
            cached = cls(landmarks=np.asarray(model.correspondence.mirror, np.int64), matrix=sol[:, :k],
                         offset=sol[:, k])
            object.__setattr__(model, "_mirror_maps", cached)
        return cached

    def detection(self, points, depth, coefficients, image_width: float) -> tuple:
        """The detection and fit a mirrored photo would give: points (468, 2), depth, coefficients."""
        m = self.landmarks
        pts = np.column_stack([image_width - points[m, 0], points[m, 1]])
        return pts, np.asarray(depth, float)[m], self.coefficients(coefficients)

    def coefficients(self, a) -> np.ndarray:
        return self.matrix @ np.asarray(a, float) + self.offset


def predict_shape(regressor, points, depth, coefficients, image_width: float, model) -> np.ndarray:
    """The regressor's coefficients, averaged with those of the mirrored detection mirrored back
    (so that a mirrored photo gives the mirrored face)."""
    maps = MirrorMaps.of(model)
    direct = regressor.predict(shape_features(points, depth, coefficients, model))
    mirrored = regressor.predict(shape_features(*maps.detection(points, depth, coefficients, image_width), model))
    return 0.5 * (direct + maps.coefficients(mirrored))


@dataclass(frozen=True, eq=False)
class ShapeRegressor:
    """Ridge map from :func:`shape_features` to standardised PCA coefficients.

    feature_mean, feature_scale : (p,); weights : (p, K); target_mean : (K,)
    alpha : the ridge weight cross-validation chose; cv_rms_m : its held-out vertex RMS (m)
    topology_key : :func:`generators.photo.ridge.model_key` of the landmark model it belongs to; n_train : training renders (identities: n_identities)
    """

    feature_mean: np.ndarray
    feature_scale: np.ndarray
    weights: np.ndarray
    target_mean: np.ndarray
    alpha: float
    cv_rms_m: float
    topology_key: str
    n_train: int
    n_identities: int

    @property
    def n_components(self) -> int:
        return self.weights.shape[1]

    def predict(self, features: np.ndarray) -> np.ndarray:
        return standardised_map(features, self.feature_mean, self.feature_scale, self.weights, self.target_mean)

    def save(self, path) -> Path:
        path = Path(path)
        np.savez_compressed(path, format_version=FORMAT_VERSION, feature_mean=self.feature_mean,
                            feature_scale=self.feature_scale, weights=self.weights,
                            target_mean=self.target_mean, alpha=self.alpha, cv_rms_m=self.cv_rms_m,
                            topology_key=self.topology_key, n_train=self.n_train,
                            n_identities=self.n_identities)
        return path

    @classmethod
    def load(cls, path) -> "ShapeRegressor":
        with np.load(path) as z:
            if int(z["format_version"]) != FORMAT_VERSION:
                raise BadInput(f"{path}: shape regressor format {int(z['format_version'])}, "
                               f"expected {FORMAT_VERSION}")
            return cls(feature_mean=z["feature_mean"], feature_scale=z["feature_scale"], weights=z["weights"],
                       target_mean=z["target_mean"], alpha=float(z["alpha"]), cv_rms_m=float(z["cv_rms_m"]),
                       topology_key=str(z["topology_key"]), n_train=int(z["n_train"]),
                       n_identities=int(z["n_identities"]))


def train_shape_regressor(features: np.ndarray, targets: np.ndarray, groups: np.ndarray, basis: np.ndarray,
                          topology_key: str, *, alphas=RIDGE_ALPHAS, folds: int = CV_FOLDS,
                          seed: int = 0) -> ShapeRegressor:
    """Ridge regression of true coefficients on features, its weight chosen by grouped cross-validation.

    features : (m, p); targets : (m, K) true standardised coefficients; groups : (m,) identity of
    each render (a fold holds all renders of its identities); basis : (3n, K) the PCA basis
    (the cross-validated error is the vertex RMS, in metres).
    """
    x, y, g = np.asarray(features, float), np.asarray(targets, float), np.asarray(groups)
    if not (len(x) == len(y) == len(g)) or len(np.unique(g)) < folds:
        raise BadInput(f"need matching features/targets/groups over at least {folds} identities")
    fold = group_folds(g, folds, seed)
    n = basis.shape[0] // 3
    sq = {alpha: [] for alpha in alphas}
    for f in range(folds):
        tr, te = fold != f, fold == f
        # one SVD per fold serves every weight (what standardised_ridge computes for each)
        mean, scale = x[tr].mean(axis=0), x[tr].std(axis=0)
        scale = np.where(scale > 0, scale, 1.0)
        ym = y[tr].mean(axis=0)
        u, sv, vt = np.linalg.svd((x[tr] - mean) / scale, full_matrices=False)
        uty = u.T @ (y[tr] - ym)
        zte = ((x[te] - mean) / scale) @ vt.T
        for alpha in alphas:
            pred = zte @ ((sv / (sv**2 + alpha))[:, None] * uty) + ym
            diff = (pred - y[te]) @ basis.T                    # (m_te, 3n) vertex offsets
            sq[alpha].append((diff.reshape(len(diff), n, 3) ** 2).sum(axis=2).mean(axis=1))
    errors = {alpha: float(np.sqrt(np.median(np.concatenate(sq[alpha])))) for alpha in alphas}
    best = min(errors, key=errors.get)
    mean, scale, w, ym = standardised_ridge(x, y, best)
    return ShapeRegressor(feature_mean=mean, feature_scale=scale, weights=w, target_mean=ym, alpha=float(best),
                          cv_rms_m=errors[best], topology_key=str(topology_key), n_train=len(x),
                          n_identities=len(np.unique(g)))


def default_regressor(model):
    """The stored regressor when it belongs to ``model``'s face set and size, else None."""
    return stored_for(model, ShapeRegressor, DATA_FILE)
