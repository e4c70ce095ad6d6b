"""Shape from the face crop's pixels: a linear map calibrated on renders (the pixels' share of 3D-CariNet).

MediaPipe's landmarks carry little of a face's shape beyond what the
calibrated landmark regressor (:mod:`generators.photo.calibrate`) takes from
them; the pixels carry more: the shading of the nose, the cheeks, the eyes
and the mouth, and the face's outline where the oval reaches it.  This model
reads the face crop, aligned by the landmarks (centre, roll and scale), in
grey, masked to the landmarks' hull (MediaPipe's face oval: hair, ears, the
background and a render's outline do not count, so that renders and photos
look alike to it), area-averaged to ``PIXELS`` px and standardised
(brightness and contrast do not count), the same pixels times the fitted
yaw and times the two components of the light's direction (estimated from the
crop itself by a linear map trained on the renders' known lights: how a face's
shading looks depends on where the light comes from), the landmark
regressor's estimate, the fitted pose and the light's estimate, and predicts
that estimate's error in standardised PCA coefficients: ridge regression on
standardised features, its weight chosen by cross-validation over
identities.  Every training render also enters as its mirror image, and a
prediction is averaged with the mirrored prediction of the mirrored crop, so
a mirrored photo gives the mirrored face (up to MediaPipe's asymmetry).  A
correction larger than the training renders' (its norm beyond their 99th
percentile: a crop unlike theirs) is scaled down to that size.

A small CNN on the same crops (3D-CariNet's way) was tried first: on 225
identities (573 training renders) it took the landmarks' estimate's
held-out error from 2.80 to 2.63 mm, where this linear map on 250 took it
from 2.71 to 2.15 mm; on one CPU core it was not pursued (docs/photo.md).

The training renders come from the caller (``benchmarks/photo_shape.py
--train-image``; the generators render nothing); the result for the built-in
face set is stored as ``data/image_regressor.npz``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from caristudy_common.errors import BadInput
from generators.photo.ridge import group_folds, standardised_map, stored_for

DATA_FILE = Path(__file__).parent / "data" / "image_regressor.npz"
FORMAT_VERSION = 2          # 2: the pixels' weights also vary with the light's estimated direction
CROP_PX = 112               # side of the aligned crop (px)
CROP_HALF_SIDE = 2.9        # crop half side in units of the landmarks' RMS radius
CROP_RAISE = 0.35           # crop centre above the landmarks' centroid (same units): the forehead
ROLL_PAIR = (33, 263)       # MediaPipe's outer eye corners: the crop's horizontal
PIXELS = 40                 # side of the crop the linear model reads (area-averaged from CROP_PX)
RIDGE_ALPHAS = (10.0, 30.0, 100.0, 300.0, 1000.0)   # candidate weights (standardised features)
CV_FOLDS = 5
STATS_BLOCK = 2000          # renders whose features are held at once while training
LIMIT_QUANTILE = 0.99       # a correction is capped at this quantile of the training renders' corrections
LIGHT_PIXELS = 20           # side of the crop the light's direction is estimated from
LIGHT_RIDGE = 10.0          # ridge weight of that estimate (standardised pixels; well determined, not tuned)


def crop_transform(points: np.ndarray) -> np.ndarray:
    """(2, 3) affine map from photo pixels to crop pixels, from the 468 landmarks.

    The crop is centred above the landmarks' centroid, turned so that the outer
    eye corners are level and scaled by the landmarks' RMS radius: symmetric in
    the landmarks, so the crop of a mirrored photo is the mirrored crop.
    """
    pts = np.asarray(points, float)
    c = pts.mean(axis=0)
    radius = float(np.sqrt(((pts - c) ** 2).sum(axis=1).mean()))
    d = pts[ROLL_PAIR[1]] - pts[ROLL_PAIR[0]]
    if d[0] < 0:
        d = -d
    ang = np.arctan2(d[1], d[0])
    s = (CROP_PX / 2.0) / (CROP_HALF_SIDE * radius)
    cos, sin = np.cos(ang) * s, np.sin(ang) * s
    rot = np.array([[cos, sin], [-sin, cos]])               # photo -> crop, roll removed
    # the centre sits CROP_RAISE radii "up" in the face's frame
    up = np.array([np.sin(ang), -np.cos(ang)])
    centre = c + CROP_RAISE * radius * up
    t = np.array([CROP_PX / 2.0, CROP_PX / 2.0]) - rot @ centre
    return np.column_stack([rot, t])


def aligned_crop(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(CROP_PX, CROP_PX) uint8 grey crop of the photo around the face (see :func:`crop_transform`).

    image : (h, w, 3) uint8 RGB; points : (468, 2) landmark pixels
    """
    import cv2

    m = crop_transform(points)
    scale = float(np.hypot(m[0, 0], m[0, 1]))
    grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    # shrink first (area average) so that the warp does not alias
    factor = int(np.floor(0.5 / scale)) if scale < 0.5 else 1
    if factor > 1:
        grey = cv2.resize(grey, (grey.shape[1] // factor, grey.shape[0] // factor), interpolation=cv2.INTER_AREA)
        m = m.copy()
        m[:, :2] *= factor
    return cv2.warpAffine(grey, m, (CROP_PX, CROP_PX), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def mask_crop(crop: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The crop with everything outside the landmarks' convex hull (MediaPipe's face oval) set
    to the median inside: hair, ears, background and the outline of a render's mask do not count.

    crop : (CROP_PX, CROP_PX) uint8 (:func:`aligned_crop`); points : (468, 2) the landmarks it was cut by
    """
    import cv2

    m = crop_transform(points)
    hull = cv2.convexHull((np.asarray(points, float) @ m[:, :2].T + m[:, 2]).astype(np.float32))
    inside = np.zeros(np.shape(crop), np.uint8)
    cv2.fillConvexPoly(inside, np.round(hull.reshape(-1, 2)).astype(np.int32), 1)
    crop = np.asarray(crop, np.uint8)
    if not inside.any():
        return crop
    return np.where(inside > 0, crop, np.uint8(np.median(crop[inside > 0]))).astype(np.uint8)


def face_crop(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(CROP_PX, CROP_PX) uint8: :func:`aligned_crop` masked to the face (:func:`mask_crop`)."""
    return mask_crop(aligned_crop(image, points), points)


def similarity_tangent(mean: np.ndarray) -> np.ndarray:
    """(3n, 7) vertex displacements of the mean face under small translations, rotations and a scaling."""
    x = np.asarray(mean, float) - np.asarray(mean, float).mean(axis=0)
    n = len(x)
    cols = [np.tile(e, n) for e in np.eye(3)]
    cols += [np.cross(e, x).ravel() for e in np.eye(3)]
    cols.append(x.ravel())
    return np.column_stack(cols)


def pose_features(rotation: np.ndarray) -> np.ndarray:
    """(3,) the fitted head's yaw, pitch and roll in units of 30 degrees."""
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = Rotation.from_matrix(np.asarray(rotation, float)).as_euler("YXZ", degrees=True)
    return np.array([yaw, pitch, roll]) / 30.0


def standardised_pixels(crop: np.ndarray, side: int) -> np.ndarray:
    """(side^2,) the crop area-averaged to ``side`` px, zero mean and unit spread (brightness and
    contrast do not count)."""
    import cv2

    small = cv2.resize(np.asarray(crop, np.uint8), (side, side), interpolation=cv2.INTER_AREA).astype(float)
    return ((small - small.mean()) / max(small.std(), 1e-3)).ravel()


def light_features(crop: np.ndarray) -> np.ndarray:
    """(LIGHT_PIXELS^2 + 1,) what the light's direction is estimated from: the crop's standardised
    pixels at LIGHT_PIXELS px and a constant."""
    return np.append(standardised_pixels(crop, LIGHT_PIXELS), 1.0)


def pixel_features(crop: np.ndarray, base: np.ndarray, pose: np.ndarray, light: np.ndarray) -> np.ndarray:
    """(4 PIXELS^2 + K + 5,) features of one crop: its standardised pixels at PIXELS px, the same
    times the yaw and times each of the light direction's two components (how the face looks
    depends on the turn of the head and on where the light comes from), the landmarks' estimate
    ``base`` (K,), the fitted ``pose`` (3,, :func:`pose_features`) and ``light`` (2,, the
    estimated direction: :func:`estimate_light`)."""
    small = standardised_pixels(crop, PIXELS)
    pose, light = np.asarray(pose, float), np.asarray(light, float)
    return np.concatenate([small, small * pose[0], small * light[0], small * light[1], np.asarray(base, float),
                           pose, light])


def estimate_light(crop: np.ndarray, light_weights: np.ndarray, light_range: np.ndarray) -> np.ndarray:
    """(2,) the light's direction in this crop by the map ``light_weights`` (:func:`train_light_map`),
    clipped to ``light_range`` (2, 2), the training lights' lowest and highest: a photo lit from
    beyond them is read as lit from their edge, not extrapolated."""
    return np.clip(light_features(crop) @ light_weights, *light_range)


_POSE_MIRROR = np.array([-1.0, 1.0, -1.0])   # yaw and roll change sign in a mirror image
_LIGHT_MIRROR = np.array([-1.0, 1.0])        # and the light's x


def feature_pair(crop: np.ndarray, base: np.ndarray, mirrored_base: np.ndarray, pose: np.ndarray,
                 light_of) -> tuple:
    """(:func:`pixel_features` of the crop, of its mirror image): the mirror image with the
    mirrored estimate ``mirrored_base``, the mirrored pose and its own light ``light_of(crop)``."""
    flipped = crop[:, ::-1]
    return (pixel_features(crop, base, pose, light_of(crop)),
            pixel_features(flipped, mirrored_base, pose * _POSE_MIRROR, light_of(flipped)))


@dataclass(frozen=True, eq=False)
class ImageRidge:
    """Ridge map from :func:`pixel_features` to the correction of the landmarks' estimate.

    feature_mean, feature_scale : (p,); weights : (p, K); target_mean : (K,)
    mirror_matrix (K, K), mirror_offset (K,) : the coefficients' mirror map
    light_weights (LIGHT_PIXELS^2 + 1, 2) : linear map from :func:`light_features` to the light's
    direction (the x, right, and y, up, components of the unit vector towards it in the face's
    frame; 0, 0 for light from the camera); light_range (2, 2) : the lowest and highest of the
    training renders' light directions (mirrored included), which an estimate is clipped to
    alpha : the ridge weight cross-validation chose; cv_rms_mm / base_cv_rms_mm / mean_cv_rms_mm :
    held-out vertex RMS (after a linearised similarity) of the corrected estimate, of the
    landmarks' estimate and of the mean face; correction_limit : ``LIMIT_QUANTILE`` of the norms of
    the training renders' corrections (standardised coefficients); topology_key; n_train renders
    of n_identities
    """

    feature_mean: np.ndarray
    feature_scale: np.ndarray
    weights: np.ndarray
    target_mean: np.ndarray
    mirror_matrix: np.ndarray
    mirror_offset: np.ndarray
    light_weights: np.ndarray
    light_range: np.ndarray
    alpha: float
    cv_rms_mm: float
    base_cv_rms_mm: float
    mean_cv_rms_mm: float
    correction_limit: float
    topology_key: str
    n_train: int
    n_identities: int

    @property
    def n_components(self) -> int:
        return self.weights.shape[1]

    def mirror(self, a: np.ndarray) -> np.ndarray:
        return np.asarray(a, float) @ self.mirror_matrix.T + self.mirror_offset

    def light(self, crop: np.ndarray) -> np.ndarray:
        """(2,) the light's estimated direction in this crop (:func:`estimate_light`)."""
        return estimate_light(crop, self.light_weights, self.light_range)

    def correction(self, features: np.ndarray) -> np.ndarray:
        return standardised_map(features, self.feature_mean, self.feature_scale, self.weights, self.target_mean)

    def predict(self, image: np.ndarray, points: np.ndarray, base: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """(K,) ``base`` (the landmarks' estimate) corrected from the photo's face crop, averaged
        with the mirrored correction of the mirrored crop.

        image : (h, w, 3) uint8; points : (468, 2) landmarks; base : (K,); rotation : (3, 3) fitted
        """
        crop = face_crop(image, points)
        pose = pose_features(rotation)
        base = np.asarray(base, float)
        x, xm = feature_pair(crop, base, self.mirror(base), pose, self.light)
        direct, mirrored = self.correction(x), self.correction(xm)
        # corrections are differences of coefficients: they mirror by the linear part alone
        delta = 0.5 * (direct + mirrored @ self.mirror_matrix.T)
        # a crop unlike the training renders' (a real photo's skin, hair, make-up) can ask for a
        # correction larger than any of theirs: it is capped at what the renders needed
        size = float(np.linalg.norm(delta))
        return base + delta * min(1.0, self.correction_limit / size) if size > 0 else base

    def save(self, path) -> Path:
        path = Path(path)
        np.savez_compressed(path, format_version=FORMAT_VERSION, pixels=PIXELS, crop_px=CROP_PX,
                            light_pixels=LIGHT_PIXELS, light_weights=self.light_weights,
                            light_range=self.light_range,
                            feature_mean=self.feature_mean.astype(np.float32),
                            feature_scale=self.feature_scale.astype(np.float32),
                            weights=self.weights.astype(np.float32), target_mean=self.target_mean,
                            mirror_matrix=self.mirror_matrix, mirror_offset=self.mirror_offset, alpha=self.alpha,
                            cv_rms_mm=self.cv_rms_mm, base_cv_rms_mm=self.base_cv_rms_mm,
                            mean_cv_rms_mm=self.mean_cv_rms_mm, correction_limit=self.correction_limit,
                            topology_key=self.topology_key,
                            n_train=self.n_train, n_identities=self.n_identities)
        return path

    @classmethod
    def load(cls, path) -> "ImageRidge":
        with np.load(path) as z:
            version = int(z["format_version"])
            if version != FORMAT_VERSION or int(z["pixels"]) != PIXELS or int(z["crop_px"]) != CROP_PX \
                    or int(z["light_pixels"]) != LIGHT_PIXELS:
                raise BadInput(f"{path}: image regressor format {version} ({int(z['pixels'])} px), "
                               f"expected {FORMAT_VERSION} ({PIXELS} px, light from {LIGHT_PIXELS} px)")
            f = {k: z[k].astype(float) for k in ("feature_mean", "feature_scale", "weights", "target_mean",
                                                "mirror_matrix", "mirror_offset", "light_weights",
                                                "light_range")}
            return cls(**f, alpha=float(z["alpha"]), cv_rms_mm=float(z["cv_rms_mm"]),
                       base_cv_rms_mm=float(z["base_cv_rms_mm"]), mean_cv_rms_mm=float(z["mean_cv_rms_mm"]),
                       correction_limit=float(z["correction_limit"]),
                       topology_key=str(z["topology_key"]), n_train=int(z["n_train"]),
                       n_identities=int(z["n_identities"]))


def train_light_map(crops: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """(LIGHT_PIXELS^2 + 1, 2) ridge map from :func:`light_features` to the light's direction.

    crops : (m, CROP_PX, CROP_PX) uint8; lights : (m, 2) each render's light direction (x right,
    y up).  Every render also enters mirrored, its light's x negated, so that the map is
    (nearly) mirror-symmetric.
    """
    lights = np.asarray(lights, float)
    if lights.shape != (len(crops), 2) or not np.isfinite(lights).all():
        raise BadInput(f"lights must be ({len(crops)}, 2) finite directions, got shape {lights.shape}")
    x = _mirrored_light_features(crops)
    y = _with_mirrored_lights(lights)
    penalty = LIGHT_RIDGE * np.eye(x.shape[1])
    penalty[-1, -1] = 0.0                       # the constant is not shrunk
    return np.linalg.solve(x.T @ x + penalty, x.T @ y)


def train_image_ridge(crops: np.ndarray, base: np.ndarray, rotations: np.ndarray, targets: np.ndarray,
                      groups: np.ndarray, basis: np.ndarray, mean: np.ndarray, mirror_matrix: np.ndarray,
                      mirror_offset: np.ndarray, topology_key: str, *, lights: np.ndarray, alphas=RIDGE_ALPHAS,
                      folds: int = CV_FOLDS, seed: int = 0) -> ImageRidge:
    """Ridge regression of the landmarks' estimate's error on :func:`pixel_features`, its weight
    chosen by grouped cross-validation.

    crops : (m, CROP_PX, CROP_PX) uint8 (:func:`face_crop`); base : (m, K) the landmarks' estimate
    (:func:`generators.photo.calibrate.predict_shape`); rotations : (m, 3, 3) the fitted camera's;
    targets : (m, K) true coefficients; groups : (m,) identity of each render (a fold holds whole
    identities); basis : (3n, K) PCA basis (metres); mean : (n, 3) mean face; mirror_matrix,
    mirror_offset : the coefficients' mirror map; lights : (m, 2) each render's light direction
    (:func:`train_light_map`: the ridge's features use the direction estimated from the crop, as a
    photo's do; the light map is fitted once on every render, a negligible leak into the
    cross-validation for its 2 x 401 weights).  Every render also enters mirrored; the error is the
    vertex RMS after removing what a similarity (linearised at the mean) removes.
    """
    crops, base, targets = np.asarray(crops), np.asarray(base, float), np.asarray(targets, float)
    m, k = base.shape
    g = np.asarray(groups)
    if not (len(crops) == len(rotations) == len(targets) == len(g) == m) or crops.shape[1:] != (CROP_PX, CROP_PX) \
            or len(np.unique(g)) < folds:
        raise BadInput(f"need matching crops ({CROP_PX} px) / base / rotations / targets / groups over at least "
                       f"{folds} identities")
    mm, mo = np.asarray(mirror_matrix, float), np.asarray(mirror_offset, float)
    light_weights = train_light_map(crops, lights)
    light_range = _light_range(_with_mirrored_lights(np.asarray(lights, float)))
    renders = _Renders(crops=crops, base=base, pose=np.stack([pose_features(r) for r in rotations]),
                       mirror_matrix=mm, mirror_offset=mo, light_weights=light_weights, light_range=light_range)
    y = targets - base
    chol = _similarity_free_factor(basis, mean, k)
    fold = group_folds(g, folds, seed)
    # sufficient statistics per fold (renders and their mirror images), in blocks so that the
    # features are never held all at once: a fold's training statistics are the totals less its
    # own.  The features are computed again where a model predicts (its held-out fold; the final
    # model on every render, for the limit) rather than kept.
    stats = [_sufficient_statistics(renders, y, np.flatnonzero(fold == f)) for f in range(folds)]
    total = [sum(parts) for parts in zip(*stats)]
    residual = _held_out_residuals(renders, y, fold, stats, total, alphas)
    errors = {a: _vertex_rms_mm(residual[a], chol) for a in alphas}
    best = min(errors, key=errors.get)
    final = _ridge_from_statistics(total, (best,))
    mu, sd, w, ymu = final[best]
    limit = _correction_limit(_mirrored_predictions(final, renders, np.arange(m))[best])
    return ImageRidge(feature_mean=mu, feature_scale=sd, weights=w, target_mean=ymu, mirror_matrix=mm,
                      mirror_offset=mo, light_weights=light_weights, light_range=light_range, alpha=float(best),
                      cv_rms_mm=errors[best], base_cv_rms_mm=_vertex_rms_mm(y, chol),
                      mean_cv_rms_mm=_vertex_rms_mm(targets, chol), correction_limit=limit,
                      topology_key=str(topology_key), n_train=m, n_identities=len(np.unique(g)))


def _with_mirrored_lights(lights: np.ndarray) -> np.ndarray:
    """(2m, 2) the lights (m, 2) followed by their mirror images' (x negated)."""
    return np.vstack([lights, lights * _LIGHT_MIRROR])


def _mirrored_light_features(crops: np.ndarray) -> np.ndarray:
    """(2m, LIGHT_PIXELS^2 + 1) :func:`light_features` of the crops (m, CROP_PX, CROP_PX), then of
    their mirror images."""
    return np.stack([light_features(c) for c in crops] + [light_features(c[:, ::-1]) for c in crops])


def _light_range(lights: np.ndarray) -> np.ndarray:
    """(2, 2) the lowest and the highest of the light directions (m, 2)."""
    return np.stack([lights.min(axis=0), lights.max(axis=0)])


def _similarity_free_factor(basis: np.ndarray, mean: np.ndarray, k: int) -> np.ndarray:
    """(K, K) factor ``chol`` of the coefficients' metric: ``|d @ chol|`` of a coefficient
    difference d (K,) is its vertex RMS in mm once what a similarity (linearised at ``mean``,
    (n, 3)) removes is projected out of the basis (3n, K, metres)."""
    n = basis.shape[0] // 3
    sim = similarity_tangent(mean)
    b = np.asarray(basis, float)
    b = b - sim @ np.linalg.lstsq(sim, b, rcond=None)[0]
    return np.linalg.cholesky(b.T @ b * (1e6 / n) + 1e-12 * np.eye(k))


def _vertex_rms_mm(d: np.ndarray, chol: np.ndarray) -> float:
    """Vertex RMS (mm) over the coefficient differences d (m, K) in the metric ``chol``
    (:func:`_similarity_free_factor`)."""
    return float(np.sqrt(np.mean(((d @ chol) ** 2).sum(axis=1))))


def _correction_limit(corrections: np.ndarray) -> float:
    """``LIMIT_QUANTILE`` of the norms of the corrections (m, K)."""
    return float(np.quantile(np.linalg.norm(corrections, axis=1), LIMIT_QUANTILE))


@dataclass(frozen=True, eq=False)
class _Renders:
    """Training renders as the ridge's features see them.

    crops : (m, CROP_PX, CROP_PX) uint8; base : (m, K) the landmarks' estimate; pose : (m, 3)
    (:func:`pose_features`); mirror_matrix (K, K), mirror_offset (K,) : the coefficients' mirror
    map; light_weights, light_range : the light map (:func:`estimate_light`)
    """

    crops: np.ndarray
    base: np.ndarray
    pose: np.ndarray
    mirror_matrix: np.ndarray
    mirror_offset: np.ndarray
    light_weights: np.ndarray
    light_range: np.ndarray

    def light(self, crop: np.ndarray) -> np.ndarray:
        return estimate_light(crop, self.light_weights, self.light_range)

    def features(self, rows) -> tuple:
        """((r, p), (r, p)) the direct and the mirrored :func:`feature_pair` of the renders ``rows``."""
        mm, mo = self.mirror_matrix, self.mirror_offset
        pairs = [feature_pair(self.crops[i], self.base[i], self.base[i] @ mm.T + mo, self.pose[i], self.light)
                 for i in rows]
        return np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])


def _blocks(rows: np.ndarray):
    """The renders ``rows`` in blocks of ``STATS_BLOCK``."""
    return (rows[i:i + STATS_BLOCK] for i in range(0, len(rows), STATS_BLOCK))


def _sufficient_statistics(renders: _Renders, y: np.ndarray, rows: np.ndarray) -> list:
    """[count, sum x (p,), sum x x^T (p, p), sum x y^T (p, K), sum y (K,)] over the renders ``rows``
    and their mirror images, accumulated in blocks (:func:`_blocks`); y : (m, K) the targets."""
    mm = renders.mirror_matrix
    st = None
    for part in _blocks(rows):
        x, xm = renders.features(part)
        xx, yy = np.vstack([x, xm]), np.vstack([y[part], y[part] @ mm.T])
        block = [len(xx), xx.sum(axis=0), xx.T @ xx, xx.T @ yy, yy.sum(axis=0)]
        st = block if st is None else [a + c for a, c in zip(st, block)]
    return st


def _ridge_from_statistics(st: list, alphas) -> dict:
    """{alpha: (feature_mean, feature_scale, weights, target_mean)} ridge on standardised features
    from the sufficient statistics ``st`` (:func:`_sufficient_statistics`), for each of ``alphas``."""
    count, sx, sxx, sxy, sy = st
    mu, ymu = sx / count, sy / count
    centred = sxx - count * np.outer(mu, mu)
    sd = np.sqrt(np.clip(np.diag(centred), 0.0, None) / count)
    sd = np.where(sd > 0, sd, 1.0)
    evals, evecs = np.linalg.eigh(centred / np.outer(sd, sd))
    proj = evecs.T @ ((sxy - count * np.outer(mu, ymu)) / sd[:, None])
    return {a: (mu, sd, evecs @ (proj / (evals + a)[:, None]), ymu) for a in alphas}


def _mirrored_predictions(models: dict, renders: _Renders, rows: np.ndarray) -> dict:
    """{key: (len(rows), K)} each model's prediction (:func:`_ridge_from_statistics`), averaged with
    its mirrored prediction of the mirrored render (the features computed once for all the models)."""
    mm = renders.mirror_matrix
    out = {key: [] for key in models}
    for part in _blocks(rows):
        x, xm = renders.features(part)
        for key, params in models.items():
            out[key].append(0.5 * (standardised_map(x, *params) + standardised_map(xm, *params) @ mm.T))
    return {key: np.vstack(v) for key, v in out.items()}


def _held_out_residuals(renders: _Renders, y: np.ndarray, fold: np.ndarray, stats: list, total: list,
                        alphas) -> dict:
    """{alpha: (m, K)} each render's target y less the prediction of the ridge trained on the
    other folds (fold : (m,); stats : each fold's :func:`_sufficient_statistics`, total : their sum)."""
    residual = {a: np.zeros_like(y) for a in alphas}
    for f in range(len(stats)):
        models = _ridge_from_statistics([t - s for t, s in zip(total, stats[f])], alphas)
        rows = np.flatnonzero(fold == f)
        for a, pred in _mirrored_predictions(models, renders, rows).items():
            residual[a][rows] = y[rows] - pred
    return residual


def default_image_regressor(model):
    """The stored image regressor when it belongs to ``model``'s face set and size, else None."""
    return stored_for(model, ImageRidge, DATA_FILE)


UPDATE_ALPHAS = (100.0, 300.0, 1000.0, 3000.0, 10000.0)   # candidate weights of |w - s w_prior|^2
UPDATE_PRIOR_SCALES = (0.0, 0.25, 0.5, 1.0)   # candidate scales s of the prior's weights (0: a new ridge)
LIGHT_UPDATE_RIDGE = 100.0  # weight of |light map - the prior's|^2 in :func:`update_image_ridge`


def update_image_ridge(prior: ImageRidge, crops: np.ndarray, base: np.ndarray, rotations: np.ndarray,
                       targets: np.ndarray, groups: np.ndarray, basis: np.ndarray, mean: np.ndarray, *,
                       lights: np.ndarray, alphas=UPDATE_ALPHAS, prior_scales=UPDATE_PRIOR_SCALES,
                       folds: int = CV_FOLDS, seed: int = 0, progress: bool = False) -> ImageRidge:
    """``prior`` brought to new renders: ridge regression towards the prior's weights.

    The renders the prior was trained on are not needed: its weights are the prior mean of a
    ridge on the new renders' :func:`pixel_features` (standardised with the prior's means and
    spreads), ``min |Z w + b - y|^2 + alpha |w - s w_prior|^2`` with an unshrunk intercept ``b``,
    solved in its dual form (the new renders are fewer than the features), ``alpha`` and the
    prior's scale ``s`` (0: a ridge on the new renders alone; 1: towards the prior as it is)
    chosen by grouped cross-validation over the new renders' identities on the vertex RMS with what a
    similarity removes projected out (as :func:`train_image_ridge`'s).  The light map is
    updated the same way (weight ``LIGHT_UPDATE_RIDGE`` towards the prior's), and its range is
    the union of the prior's and the new lights'.  Every render also enters mirrored.  Arguments
    as :func:`train_image_ridge`'s (the mirror map is the prior's).
    """
    crops, base, targets = np.asarray(crops), np.asarray(base, float), np.asarray(targets, float)
    m, k = base.shape
    g = np.asarray(groups)
    lights = np.asarray(lights, float)
    if not (len(crops) == len(rotations) == len(targets) == len(g) == len(lights) == m) \
            or crops.shape[1:] != (CROP_PX, CROP_PX) or len(np.unique(g)) < folds or k != prior.n_components:
        raise BadInput(f"need matching crops ({CROP_PX} px) / base / rotations / targets / groups / lights over at "
                       f"least {folds} identities with the prior's {prior.n_components} components")
    alphas, prior_scales = _update_candidates(alphas, prior_scales)
    light_weights, light_range = _updated_light_map(prior, crops, lights)
    renders = _Renders(crops=crops, base=base, pose=np.stack([pose_features(r) for r in rotations]),
                       mirror_matrix=prior.mirror_matrix, mirror_offset=prior.mirror_offset,
                       light_weights=light_weights, light_range=light_range)
    y = targets - base
    chol = _similarity_free_factor(basis, mean, k)
    problem = _TowardsPrior.of(prior, renders.features(range(m)), y)
    keys = [(c, a) for c in prior_scales for a in alphas]
    residual, unchanged = _update_residuals(problem, y, group_folds(g, folds, seed), folds, keys, progress)
    errors = {key: _vertex_rms_mm(residual[key], chol) for key in keys}
    best = min(errors, key=errors.get)
    if progress:
        print("  cross-validated vertex RMS: prior unchanged " f"{_vertex_rms_mm(unchanged, chol):.3f} mm, "
              f"landmarks' estimate {_vertex_rms_mm(y, chol):.3f} mm; "
              + ", ".join(f"scale {c:g} alpha {a:g}: {e:.3f}" for (c, a), e in errors.items())
              + f"; chosen scale {best[0]:g}, alpha {best[1]:g}", flush=True)
    dw, db = problem.solve(np.arange(m), [best])[best]
    limit = _correction_limit(problem.predict(best, (dw, db), np.arange(m)))
    return ImageRidge(feature_mean=prior.feature_mean, feature_scale=prior.feature_scale,
                      weights=best[0] * prior.weights + dw, target_mean=prior.target_mean + db,
                      mirror_matrix=prior.mirror_matrix, mirror_offset=prior.mirror_offset,
                      light_weights=light_weights, light_range=light_range, alpha=best[1], cv_rms_mm=errors[best],
                      base_cv_rms_mm=_vertex_rms_mm(y, chol), mean_cv_rms_mm=_vertex_rms_mm(targets, chol),
                      correction_limit=max(prior.correction_limit, limit), topology_key=prior.topology_key,
                      n_train=prior.n_train + m, n_identities=prior.n_identities + len(np.unique(g)))


def _update_candidates(alphas, prior_scales) -> tuple:
    """(alphas, prior_scales) as tuples of floats, refused unless positive / in [0, 1]."""
    alphas = tuple(float(a) for a in alphas)
    if not alphas or not all(np.isfinite(a) and a > 0 for a in alphas):
        raise BadInput(f"alphas must be positive numbers, got {alphas}")
    prior_scales = tuple(float(c) for c in prior_scales)
    if not prior_scales or not all(np.isfinite(c) and 0 <= c <= 1 for c in prior_scales):
        raise BadInput(f"prior_scales must be numbers in [0, 1], got {prior_scales}")
    return alphas, prior_scales


def _updated_light_map(prior: ImageRidge, crops: np.ndarray, lights: np.ndarray) -> tuple:
    """(light_weights (LIGHT_PIXELS^2 + 1, 2), light_range (2, 2)): the prior's light map brought to
    the crops (m, CROP_PX, CROP_PX) and their lights (m, 2), mirror images included, by a ridge of
    weight ``LIGHT_UPDATE_RIDGE`` towards the prior's; the range is the union of the prior's and theirs."""
    lx = _mirrored_light_features(crops)
    ly = _with_mirrored_lights(lights)
    light_weights = prior.light_weights + np.linalg.solve(
        lx.T @ lx + LIGHT_UPDATE_RIDGE * np.eye(lx.shape[1]), lx.T @ (ly - lx @ prior.light_weights))
    light_range = np.stack([np.minimum(prior.light_range[0], ly.min(axis=0)),
                            np.maximum(prior.light_range[1], ly.max(axis=0))])
    return light_weights, light_range


@dataclass(frozen=True, eq=False)
class _TowardsPrior:
    """The ridge towards a prior's weights of :func:`update_image_ridge`, on the new renders.

    z, zm : (m, p) the renders' direct and mirrored features standardised by the prior's; yc, ycm :
    (m, K) their targets (direct and mirrored) less the prior's target mean; pz, pzm : (m, K) the
    prior's predictions from z and zm; weights (p, K), target_mean (K,), mirror_matrix (K, K) : the
    prior's
    """

    z: np.ndarray
    zm: np.ndarray
    yc: np.ndarray
    ycm: np.ndarray
    pz: np.ndarray
    pzm: np.ndarray
    weights: np.ndarray
    target_mean: np.ndarray
    mirror_matrix: np.ndarray

    @classmethod
    def of(cls, prior: ImageRidge, features: tuple, y: np.ndarray) -> "_TowardsPrior":
        """From the renders' direct and mirrored features ((m, p), (m, p)) and targets y (m, K)."""
        z, zm = ((x - prior.feature_mean) / prior.feature_scale for x in features)
        mm = prior.mirror_matrix
        return cls(z=z, zm=zm, yc=y - prior.target_mean, ycm=y @ mm.T - prior.target_mean, pz=z @ prior.weights,
                   pzm=zm @ prior.weights, weights=prior.weights, target_mean=prior.target_mean, mirror_matrix=mm)

    def solve(self, rows: np.ndarray, keys) -> dict:
        """{(scale, alpha): (delta_w (p, K), delta_b (K,))} from the renders ``rows`` (and their mirror images)."""
        zz = np.vstack([self.z[rows], self.zm[rows]])
        zmu = zz.mean(axis=0)
        zz = zz - zmu
        evals, evecs = np.linalg.eigh(zz @ zz.T)
        evals = np.clip(evals, 0.0, None)
        out = {}
        for c in sorted({key[0] for key in keys}):
            rr = np.vstack([self.yc[rows] - c * self.pz[rows], self.ycm[rows] - c * self.pzm[rows]])
            rmu = rr.mean(axis=0)
            proj = evecs.T @ (rr - rmu)
            for cc, a in keys:
                if cc == c:
                    dw = zz.T @ (evecs @ (proj / (evals + a)[:, None]))
                    out[(c, a)] = (dw, rmu - zmu @ dw)
        return out

    def predict(self, key: tuple, delta: tuple, rows: np.ndarray) -> np.ndarray:
        """(len(rows), K) the prediction of the model ``key`` (scale, alpha) with ``delta``
        (:meth:`solve`), averaged with its mirrored prediction of the mirrored renders."""
        c, _ = key
        dw, db = delta
        direct = c * self.pz[rows] + self.z[rows] @ dw + self.target_mean + db
        mirrored = c * self.pzm[rows] + self.zm[rows] @ dw + self.target_mean + db
        return 0.5 * (direct + mirrored @ self.mirror_matrix.T)


def _update_residuals(problem: _TowardsPrior, y: np.ndarray, fold: np.ndarray, folds: int, keys,
                      progress: bool) -> tuple:
    """({key: (m, K)}, (m, K)) each render's target y less the held-out prediction of each model
    ``key`` (scale, alpha) fitted on the other folds (fold : (m,)), and less the prior's unchanged."""
    residual = {key: np.zeros_like(y) for key in keys}
    unchanged = np.zeros_like(y)
    k = y.shape[1]
    for f in range(folds):
        test, trn = np.flatnonzero(fold == f), np.flatnonzero(fold != f)
        for key, delta in problem.solve(trn, keys).items():
            residual[key][test] = y[test] - problem.predict(key, delta, test)
        unchanged[test] = y[test] - problem.predict((1.0, 0.0), (np.zeros_like(problem.weights), np.zeros(k)), test)
        if progress:
            print(f"  fold {f + 1}/{folds}", flush=True)
    return residual, unchanged
