"""Fit a face set's PCA identity and a camera to MediaPipe landmarks.

Model: a landmark's 3D position is a fixed barycentric combination of mesh
vertices (:mod:`generators.photo.correspondence`) and the mesh is the
population mean plus principal components, ``x = mean + sum_k sqrt(lambda_k)
a_k u_k`` (``a`` in standard deviations).  Camera: a pinhole with its
principal point at the image centre, rotation ``R``, translation ``T`` and
focal length ``f``; image point = ``centre + f (P_x, -P_y) / D`` with
``P = R (x - c) + T`` and depth ``D = -P_z`` (the camera looks down -z).
Perspective matters: a face filling a photo is only a few face-depths from
the lens; with an orthographic camera the fitted yaw of renders of known faces
at +-30 degrees was off by 5 degrees, with the pinhole by 1.5.  MediaPipe's
relative depth starts the pose; weighting it in the fit made poses and shapes
worse on those renders, so by default it is not.

The focal length is rarely known and weakly determined by a face's landmarks
(on renders of known faces, estimating it changed neither the shapes nor the
poses), so it is fixed at a normal lens's unless given or asked for.

Regularised least squares: landmark residuals in units of the face's size,
weighted by each landmark's reliability, a robust (soft L1) loss against
landmarks the neutral mask cannot follow (a smile, an occluding hand), and a
Gaussian prior ``SHAPE_PRIOR * |a|^2`` on the shape (plus ``FOCAL_PRIOR *
log(f / f0)^2`` when the focal length is estimated).  The pose starts from a similarity
(Umeyama) alignment of the mean face's landmarks with the detected 3D
landmarks, which handles +-30 degrees of yaw without a search; a damped
Gauss-Newton (Levenberg-Marquardt) iteration with analytic derivatives
refines everything at once.

The landmarks carry less shape than the fit could use (MediaPipe's network
has its own shape prior), so by default a regressor calibrated on renders of
other identities (:mod:`generators.photo.calibrate`) estimates the shape from
the detection and this fit, and a second solve refits shape and translation
with the prior centred on that estimate (``REGRESSOR_PRIOR``), keeping the
rotation.  Given the photo too, a second regressor
(:mod:`generators.photo.image_regressor`) first corrects that estimate from the
face crop's pixels (the shading the landmarks do not carry), and the refit
centres on the corrected estimate (``IMAGE_PRIOR``).  Held-out renders
(``benchmarks/photo_shape.py``, error relative to the mean face's): geometric
fit alone 0.95x, with the landmark regressor 0.77x, with the pixels too
0.47x.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from caristudy_common.cache import LRUCache
from caristudy_common.errors import BadInput
from generators.alignment import umeyama
from generators.camera import Camera
from generators.operators import vertex_normals
from generators.photo.calibrate import ShapeRegressor, default_regressor, predict_shape
from generators.photo.correspondence import Correspondence, RenderViews, load_correspondence
from generators.photo.image_regressor import ImageRidge, default_image_regressor
from generators.photo.landmarks import N_LANDMARKS, Landmarks
from generators.photo.ridge import model_key, same_model

N_COMPONENTS = 60          # principal components fitted (of the face set's ~200)
SHAPE_PRIOR = 1e-2         # weight of |a|^2 against squared residuals in face-size units
# MediaPipe's relative depth against the 2D positions: it starts the pose, but
# weighting it in the fit made shapes and yaw worse on renders of known faces
DEPTH_WEIGHT = 0.0
FOCAL_GUESS = 1.5          # f0 / longest image side (~ a 50 mm lens on full frame)
FOCAL_PRIOR = 1e-3         # weight of log(f / f0)^2 when the focal length is estimated
FOCAL_RANGE = (0.3, 20.0)  # f / longest side allowed
ROBUST_SCALE = 0.02        # soft-L1 knee, in face-size units (~2 % of the face)
MAX_ITERATIONS = 50
FAR_SIDE_FACING = (0.0, 0.4)   # landmark weight fades in over this cosine between its normal and the camera
MAX_STEP_HALVINGS = 10
REGRESSOR_PRIOR = 1.0      # weight of |a - a_regressed|^2 in the refit (chosen by benchmarks/photo_shape.py --tune)
IMAGE_PRIOR = 1.0          # the same weight when the image regressor corrected the estimate (--tune)


@dataclass(frozen=True)
class Fit:
    """Result of :func:`fit_landmarks`.

    vertices : (n, 3) fitted face in the face set's frame (metres)
    coefficients : (K,) standardised PCA coefficients a (units of standard deviations)
    camera : Camera
    errors_px : (468,) distance of each projected model landmark from the detected one
    reprojection_error_px : float, mean of errors_px weighted by the landmarks' reliability
    iterations : int
    """

    vertices: np.ndarray
    coefficients: np.ndarray
    camera: Camera
    errors_px: np.ndarray
    reprojection_error_px: float
    iterations: int


@dataclass(frozen=True, eq=False)
class LandmarkModel:
    """The face set's PCA restricted to the landmarks (precomputed once per face set).

    mean : (n, 3); basis : (3n, K) columns sqrt(lambda_k) u_k; faces : (f, 3)
    landmark_mean : (468, 3); landmark_basis : (468, 3, K)
    weights : (468,) landmark reliability; centre : (3,) weighted landmark centroid
    landmark_normals : (468, 3) the mean face's unit normals at the landmarks
    """

    mean: np.ndarray
    basis: np.ndarray
    faces: np.ndarray
    landmark_mean: np.ndarray
    landmark_basis: np.ndarray
    weights: np.ndarray
    centre: np.ndarray
    correspondence: Correspondence
    landmark_normals: np.ndarray   # (468, 3) surface normals of the mean face at the landmarks

    @classmethod
    def of(cls, face_set, n_components: int = N_COMPONENTS, *,
           render_views: RenderViews | None = None) -> "LandmarkModel":
        """``render_views``: see :func:`generators.photo.correspondence.load_correspondence`."""
        stats = face_set.stats
        corr = load_correspondence(face_set, render_views=render_views)
        k = min(int(n_components), len(stats.eigenvalues))
        basis = np.ascontiguousarray((stats.components[:k] * np.sqrt(stats.eigenvalues[:k])[:, None]).T)
        w = corr.vertex_weights(face_set.faces)
        n = face_set.n_vertices
        lm_mean = w @ stats.mean
        lm_basis = np.stack([w @ basis[:, j].reshape(n, 3) for j in range(k)], axis=-1)
        weights = corr.weights
        centre = (weights[:, None] * lm_mean).sum(axis=0) / weights.sum()
        normals = w @ vertex_normals(stats.mean, face_set.faces)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return cls(mean=stats.mean, basis=basis, faces=face_set.faces, landmark_mean=lm_mean,
                   landmark_basis=lm_basis, weights=weights, centre=centre, correspondence=corr,
                   landmark_normals=normals)

    @property
    def n_components(self) -> int:
        return self.basis.shape[1]

    def vertices(self, coefficients) -> np.ndarray:
        a = np.asarray(coefficients, float)
        return self.mean + (self.basis[:, :len(a)] @ a).reshape(-1, 3)

    def landmarks(self, coefficients) -> np.ndarray:
        a = np.asarray(coefficients, float)
        return self.landmark_mean + self.landmark_basis[..., :len(a)] @ a


_MODELS = LRUCache(4)   # (face set, n_components) -> LandmarkModel


def landmark_model(face_set=None, n_components: int = N_COMPONENTS, *,
                   render_views: RenderViews | None = None) -> LandmarkModel:
    """The (cached) landmark model of a face set, default the built-in one.

    ``render_views`` renders the mean face when the face set's topology has no
    landmark correspondence yet (see :func:`generators.photo.correspondence.load_correspondence`).
    """
    if face_set is None:
        from generators.faces import default_face_set

        face_set = default_face_set()
    n = int(n_components)
    return _MODELS.get_or_build((face_set, n), lambda: LandmarkModel.of(face_set, n, render_views=render_views))


def fit_landmarks(landmarks: Landmarks, model: LandmarkModel | None = None, *,
                  shape_prior: float = SHAPE_PRIOR, depth_weight: float = DEPTH_WEIGHT,
                  focal_px: float | None = None, estimate_focal: bool = False,
                  n_components: int | None = None, shape_regressor="default",
                  regressor_prior: float | None = None, image: np.ndarray | None = None,
                  image_regressor="default") -> Fit:
    """Fit identity coefficients and a camera to one face's landmarks.

    Parameters
    ----------
    landmarks : Landmarks from :func:`generators.photo.detect_landmarks`
    model : LandmarkModel, default the built-in face set's
    shape_prior : weight of the prior on the standardised coefficients (larger = closer to the mean)
    depth_weight : weight of MediaPipe's relative depth (0 = 2D landmarks only)
    focal_px : the photo's focal length in pixels when known (e.g. from EXIF); default
        ``FOCAL_GUESS`` times the longest side
    estimate_focal : refine the focal length too (weakly determined by a face's landmarks:
        on renders of known faces it changed neither the shapes nor the poses)
    n_components : fit only the first components (default: all of the model's)
    shape_regressor : "default" (the stored :mod:`generators.photo.calibrate` regressor when it
        belongs to ``model``), None (the geometric fit's shape), or a ``ShapeRegressor``: the
        shape and translation are then refitted with the prior centred on the regressor's
        estimate from the detection and the fit (weight ``regressor_prior``); the rotation stays
        the geometric fit's
    regressor_prior : weight of ``|a - a_regressed|^2`` in that refit (default ``REGRESSOR_PRIOR``,
        or ``IMAGE_PRIOR`` when the image regressor corrected the estimate)
    image : (h, w, 3) uint8, the photo the landmarks come from: with it the
        image regressor (:mod:`generators.photo.image_regressor`) corrects the regressor's estimate
        from the face crop's pixels before the refit
    image_regressor : "default" (the stored image regressor when it belongs to ``model``), None (landmarks
        only), or an ``ImageRidge``
    """
    model = model or landmark_model()
    h, w_img = _check_fit_options(landmarks, shape_prior, depth_weight, focal_px)
    longest = float(max(h, w_img))
    k = model.n_components if n_components is None else max(1, min(int(n_components), model.n_components))
    principal = np.array([w_img / 2.0, h / 2.0])
    obs = _centred_observations(landmarks, principal)
    w = model.weights
    unit = _face_unit(obs, w, longest)
    x0 = model.landmark_mean - model.centre
    problem = _Problem(x0=x0, lb=model.landmark_basis[..., :k], obs=obs / unit, weights=w,
                       depth_weight=depth_weight, shape_prior=shape_prior,
                       log_f0=np.log((focal_px or FOCAL_GUESS * longest) / unit),
                       focal_prior=FOCAL_PRIOR, fixed_focal=not estimate_focal)
    # the systems are small: BLAS threads only add synchronisation (and spin
    # badly when the cores are shared), so the fit runs on one
    with threadpool_limits(1, user_api="blas"):
        start = problem.initial_state()
        if FAR_SIDE_FACING is not None:
            # landmarks on surfaces turned away from the camera are the detector's guesses
            problem.weights = w * _facing_fade(model.landmark_normals, x0, start)
        state, iterations = problem.solve(start)
        regressor = _regressor(shape_regressor, model)
        if regressor is not None and n_components is None:
            a, corrected = _regressed_shape(regressor, landmarks, state, model, image, image_regressor)
            if regressor_prior is None:
                regressor_prior = IMAGE_PRIOR if corrected else REGRESSOR_PRIOR
            # the regressor's shape becomes the prior's centre and shape and translation are
            # refitted: the landmarks keep the face on the photo, the prior keeps the calibrated
            # shape.  The rotation stays the geometric fit's: refitting it too biased the yaw
            # of renders at +-30 degrees (beyond the calibration's +-25) by 6 degrees
            problem.prior_mean = a
            problem.shape_prior = regressor_prior
            state, more = problem.solve(_State(rot=state.rot, t=state.t, log_f=state.log_f, z0=state.z0, a=a),
                                        keep_rotation=True)
            iterations += more
        vertices = model.vertices(state.a)
    return _fit_result(model, landmarks, state, vertices, unit, principal, iterations)


def _check_fit_options(landmarks: Landmarks, shape_prior: float, depth_weight: float,
                       focal_px: float | None) -> tuple:
    """The landmarks' image size (h, w), after refusing bad landmarks or options of :func:`fit_landmarks`."""
    if np.shape(landmarks.points) != (N_LANDMARKS, 2) or not np.isfinite(landmarks.points).all():
        raise BadInput(f"expected {N_LANDMARKS} finite 2D landmarks, got shape {np.shape(landmarks.points)}")
    if not (np.isfinite(shape_prior) and shape_prior > 0):
        raise BadInput(f"shape_prior must be a positive number, got {shape_prior}")
    if not (np.isfinite(depth_weight) and depth_weight >= 0):
        raise BadInput(f"depth_weight must be a non-negative number, got {depth_weight}")
    h, w_img = landmarks.image_size
    longest = float(max(h, w_img))
    if focal_px is not None and not (np.isfinite(focal_px) and
                                     FOCAL_RANGE[0] <= focal_px / longest <= FOCAL_RANGE[1]):
        raise BadInput(f"focal_px={focal_px} is outside [{FOCAL_RANGE[0]}, {FOCAL_RANGE[1]}] "
                       "times the image's longest side")
    return h, w_img


def _centred_observations(landmarks: Landmarks, principal: np.ndarray) -> np.ndarray:
    """(468, 3) the landmarks relative to the principal point (2,), y up, depth towards the viewer."""
    return np.column_stack([landmarks.points[:, 0] - principal[0], principal[1] - landmarks.points[:, 1],
                            -np.asarray(landmarks.depth, float)])


def _face_unit(obs: np.ndarray, w: np.ndarray, longest: float) -> float:
    """The face's size (px): the weighted (w, (468,)) RMS radius of the observations' (468, 3) image
    positions; refused when it is below a millionth of the image's ``longest`` side."""
    mid = (w[:, None] * obs[:, :2]).sum(axis=0) / w.sum()
    unit = float(np.sqrt((w * ((obs[:, :2] - mid) ** 2).sum(axis=1)).sum() / w.sum()))
    if not unit > 1e-6 * longest:
        raise BadInput("the landmarks are degenerate (all at one point)")
    return unit


def _facing_fade(normals: np.ndarray, x0: np.ndarray, start: _State) -> np.ndarray:
    """(468,) in [0, 1]: a smoothstep over ``FAR_SIDE_FACING`` of the cosine between each landmark's
    normal (468, 3) and the direction to the camera at the pose ``start`` (x0 : (468, 3) the
    landmarks about the model's centre)."""
    towards = -(x0 @ start.rot.T + start.t)
    towards /= np.linalg.norm(towards, axis=1, keepdims=True)
    facing = ((normals @ start.rot.T) * towards).sum(axis=1)
    t = np.clip((facing - FAR_SIDE_FACING[0]) / (FAR_SIDE_FACING[1] - FAR_SIDE_FACING[0]), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _regressed_shape(regressor: ShapeRegressor, landmarks: Landmarks, state: _State, model: LandmarkModel,
                     image, image_regressor) -> tuple:
    """((K,) the shape regressor's estimate from the detection and the geometric fit ``state``,
    corrected from the photo's pixels when ``image`` is given and an image regressor chosen; whether
    it was so corrected)."""
    h, w_img = landmarks.image_size
    a = predict_shape(regressor, landmarks.points, landmarks.depth, state.a, float(w_img), model)
    net = _image_regressor(image_regressor, model) if image is not None else None
    if net is not None:
        img = np.asarray(image)
        if img.shape[:2] != (h, w_img) or img.ndim != 3 or img.dtype != np.uint8:
            raise BadInput(f"image must be the landmarks' ({h}, {w_img}, 3) uint8 photo, "
                           f"got {img.shape} {img.dtype}")
        a = net.predict(img, landmarks.points, a, state.rot)
    return a, net is not None


def _fit_result(model: LandmarkModel, landmarks: Landmarks, state: _State, vertices: np.ndarray, unit: float,
                principal: np.ndarray, iterations: int) -> Fit:
    """The :class:`Fit` of the solved ``state`` (face-size units of ``unit`` px)."""
    h, w_img = landmarks.image_size
    f = float(np.exp(state.log_f) * unit)
    camera = Camera(rotation=state.rot, translation=state.t.copy(), focal_px=f, principal=principal,
                    centre=model.centre.copy(), image_size=(int(h), int(w_img)))
    errors = np.linalg.norm(camera.project(model.landmarks(state.a)) - landmarks.points, axis=1)
    w = model.weights
    return Fit(vertices=vertices, coefficients=state.a, camera=camera, errors_px=errors,
               reprojection_error_px=float((w * errors).sum() / w.sum()), iterations=iterations)

def _regressor(choice, model):
    return _chosen(choice, model, "shape_regressor", "a ShapeRegressor", ShapeRegressor,
                   default_regressor, "the shape regressor was calibrated")


def _image_regressor(choice, model):
    return _chosen(choice, model, "image_regressor", "an ImageRidge", ImageRidge,
                   default_image_regressor, "the image regressor was trained")


def _chosen(choice, model, option: str, kind: str, cls, default, made: str):
    """A regressor option's value: None, "default" (the stored one for ``model``) or a ``cls``
    made for ``model``'s face set; anything else is refused naming ``option``."""
    if choice is None:
        return None
    if isinstance(choice, str):
        if choice != "default":
            raise BadInput(f"{option} must be 'default', None or {kind}, got {choice!r}")
        return default(model)
    if not isinstance(choice, cls):
        raise BadInput(f"{option} must be 'default', None or {kind}, got {type(choice).__name__}")
    if not same_model(choice.topology_key, model_key(model)):
        raise BadInput(f"{made} for another face set or number of components")
    return choice


@dataclass
class _State:
    rot: np.ndarray     # (3, 3)
    t: np.ndarray       # (3,) metres
    log_f: float        # log focal in face-size units
    z0: float           # MediaPipe depth offset (face-size units)
    a: np.ndarray       # (K,)


@dataclass
class _Problem:
    """The fit's objective in face-size units (pixels / ``unit``)."""

    x0: np.ndarray
    lb: np.ndarray
    obs: np.ndarray
    weights: np.ndarray
    depth_weight: float
    shape_prior: float
    log_f0: float
    focal_prior: float
    fixed_focal: bool
    prior_mean: np.ndarray | float = 0.0   # the shape prior's centre (the regressor's shape)

    def initial_state(self) -> _State:
        # similarity on MediaPipe's 3D landmarks: obs ~ s R x + t (s: face units per metre)
        s, rot, t = umeyama(self.x0, self.obs, self.weights)
        f = np.exp(self.log_f0)
        distance = f / s
        translation = np.array([t[0] / s, t[1] / s, -distance])
        return _State(rot=rot, t=translation, log_f=self.log_f0, z0=float(t[2]), a=np.zeros(self.lb.shape[-1]))

    def predict(self, st: _State):
        x = self.x0 + self.lb @ st.a
        p = x @ st.rot.T + st.t
        depth = -p[:, 2]
        f = np.exp(st.log_f)
        dc = -st.t[2]
        pred = np.column_stack([f * p[:, 0] / depth, f * p[:, 1] / depth,
                                f * (p[:, 2] - st.t[2]) / dc + st.z0])
        return x, p, depth, pred

    def cost(self, st: _State, pred) -> tuple:
        r = pred - self.obs
        per = np.sqrt((r[:, :2] ** 2).sum(axis=1) + self.depth_weight * r[:, 2] ** 2)
        z = np.sqrt(1.0 + (per / ROBUST_SCALE) ** 2)
        data = (self.weights * 2.0 * ROBUST_SCALE**2 * (z - 1.0)).sum()
        da = st.a - self.prior_mean
        prior = self.shape_prior * (da @ da) + self.focal_prior * (st.log_f - self.log_f0) ** 2
        return data + prior, r, 1.0 / z

    def jacobian(self, st: _State, x, p, depth, pred):
        """(L, 3, P) derivatives of the predictions: rotation (3), T (3), log f, z0, a."""
        f = np.exp(st.log_f)
        dc = -st.t[2]
        n = len(x)
        k = self.lb.shape[-1]
        # d pred / d P
        dpred = np.zeros((n, 3, 3))
        dpred[:, 0, 0] = f / depth
        dpred[:, 0, 2] = f * p[:, 0] / depth**2
        dpred[:, 1, 1] = f / depth
        dpred[:, 1, 2] = f * p[:, 1] / depth**2
        dpred[:, 2, 2] = f / dc
        e = np.eye(3)
        # R exp([w]_x) x ~ R (x + w cross x): d P / d w_j = R (e_j cross x)
        dp_rot = np.stack([np.cross(e[j], x) @ st.rot.T for j in range(3)], axis=-1)     # (L, 3, 3)
        dp_shape = np.matmul(st.rot, self.lb)                                             # (L, 3, K)
        jac = np.zeros((n, 3, 8 + k))
        jac[..., 0:3] = np.matmul(dpred, dp_rot)
        jac[..., 3:6] = dpred  # d P / d T = I
        # the depth prediction also depends on T_z through dc and the offset P_z - T_z
        rel = p[:, 2] - st.t[2]
        jac[:, 2, 5] = f * rel / dc**2
        jac[:, :, 6] = pred - np.array([0.0, 0.0, st.z0])  # all predictions scale with f
        jac[:, 2, 7] = 1.0
        jac[..., 8:] = np.matmul(dpred, dp_shape)
        return jac

    def frozen(self, keep_rotation: bool = False) -> list:
        """Parameters kept at their start: a known focal length, the unused depth offset
        (and, when asked, the rotation)."""
        return (([6] if self.fixed_focal else []) + ([7] if self.depth_weight == 0 else [])
                + ([0, 1, 2] if keep_rotation else []))

    def step(self, st: _State, delta) -> _State:
        from scipy.spatial.transform import Rotation

        t = st.t + delta[3:6]
        t[2] = min(t[2], -1e-3)  # stay in front of the camera
        return _State(rot=st.rot @ Rotation.from_rotvec(delta[:3]).as_matrix(), t=t,
                      log_f=st.log_f + delta[6], z0=st.z0 + delta[7], a=st.a + delta[8:])

    def solve(self, st: _State, keep_rotation: bool = False) -> tuple:
        """Levenberg-Marquardt with iteratively reweighted (soft L1) landmark weights."""
        k = self.lb.shape[-1]
        coord_w = np.array([1.0, 1.0, self.depth_weight])
        x, p, depth, pred = self.predict(st)
        cost, r, robust = self.cost(st, pred)
        damping = 1e-3
        iterations = 0
        for iterations in range(1, MAX_ITERATIONS + 1):
            jac = self.jacobian(st, x, p, depth, pred)
            flat = jac.reshape(-1, jac.shape[-1])
            jw = flat * ((self.weights * robust)[:, None] * coord_w[None, :]).reshape(-1, 1)
            h = jw.T @ flat
            g = jw.T @ r.ravel()
            g[6] += self.focal_prior * (st.log_f - self.log_f0)
            h[6, 6] += self.focal_prior
            g[8:] += self.shape_prior * (st.a - self.prior_mean)
            h[8:, 8:] += self.shape_prior * np.eye(k)
            for frozen in self.frozen(keep_rotation):
                h[frozen, :] = h[:, frozen] = 0.0
                h[frozen, frozen], g[frozen] = 1.0, 0.0
            accepted = False
            for _ in range(MAX_STEP_HALVINGS):
                delta = np.linalg.solve(h + damping * np.diag(np.diag(h) + 1e-12), -g)
                cand = self.step(st, delta)
                xc, pc, dc_, predc = self.predict(cand)
                if (dc_ > 0).all():
                    cost_c, rc, robc = self.cost(cand, predc)
                    if cost_c < cost:
                        done = cost - cost_c < 1e-9 * cost
                        st, x, p, depth, pred, cost, r, robust = cand, xc, pc, dc_, predc, cost_c, rc, robc
                        damping = max(damping / 3.0, 1e-10)
                        accepted = True
                        break
                damping *= 4.0
            if not accepted or done:
                break
        return st, iterations
