"""Register any face scan to the face set's topology (pure functions on arrays).

The paper brought every scan into one topology by "automatic facial
landmarking and geometry fitting" (section 3.1).  Here a scan in any
topology and any unit (metres, millimetres, ...) is fitted with the face
set's template, so that the registered face is a member of the face set:

1. **Landmarks.**  A frontal view of the scan is rendered (the caller passes
   the renderer, :data:`RenderFrontal`: generators do not import the
   renderer), MediaPipe places its 468 landmarks on it
   (:func:`generators.photo.landmarks.detect_landmarks`) and each landmark's
   pixel ray is cast onto the scan.  The template's landmarks are the stored
   MediaPipe correspondence of the face set
   (:mod:`generators.photo.correspondence`).  A scan that shows no face in
   any of :data:`ORIENTATIONS` is refused.
2. **Similarity.**  A weighted, outlier-trimmed similarity transform maps the
   template's landmarks onto the scan's; its scale gives the scan's unit
   (snapped to a known unit when it lies within :data:`UNIT_TOLERANCE`).  The
   scan is brought into the template's frame in metres.
3. **PCA fit.**  Scores of the face set's principal components are fitted
   to the landmarks (their weight fading out over the iterations) and to
   closest-point pairs in both directions (point-to-plane plus a little
   point-to-point), with a Gaussian prior (ridge on ``a_k / sigma_k``); the
   scan is rigidly re-aligned onto the fit after each solve.
4. **Non-rigid ICP.**  A smooth displacement field (membrane energy on the
   mesh graph, decreasing stiffness) pulls the PCA fit onto the scan.
   Pairs that are far, whose normals disagree, that land on the scan's open
   border or off to its side are dropped, and scan vertices whose nearest
   template vertex is on the mask's border pull nothing, so hair, ears, a
   neck or holes do not pull the mask: where the scan has no data the
   displacement relaxes to the PCA fit.
5. **Where the scan is silent.**  Vertices the scan does not observe (above
   a cut, in a hole, behind hair: :func:`observed_vertices`) are the face
   set's PCA prior's posterior mean given the observed vertices
   (:func:`posterior_mean`, the observed part's pose left free), joined to
   the fit by an offset that fades from the border (:func:`blend_unobserved`),
   both for the PCA fit the non-rigid step starts from and for its result:
   the fit's own extrapolation there made cut foreheads rise into cones
   (26-31 cm tall for 12 cm scans).

The result is in the face set's frame and in metres; scan colours are
transferred by nearest surface point.  Every step is deterministic.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from caristudy_common.errors import BadInput
from generators.alignment import kabsch, umeyama
from generators.operators import vertex_normals

# ---- tolerances and parameters (all in one place) ------------------------
MIN_SCAN_VERTICES = 300          # fewer vertices cannot resolve a face's features
MIN_SCAN_TRIANGLES = 300
MIN_LANDMARK_HITS = 150          # landmark rays that must hit the scan (of 468)
LANDMARK_TRIM = 2.5              # landmarks beyond this x median residual are dropped (MAD-like)
LANDMARK_ROUNDS = 3              # rounds of the trimmed similarity
MAX_LANDMARK_RESIDUAL = 0.03     # median landmark residual / template size above this: not a face
MAX_FIT_DISTANCE = 0.02          # median scan -> registered distance / extent above this: refused
UNITS = {"metres": 1.0, "decimetres": 10.0, "centimetres": 100.0, "millimetres": 1000.0,
         "inches": 1.0 / 0.0254}  # scan units per metre
UNIT_TOLERANCE = 0.3             # |log(scale / unit)| below this snaps the scale to the unit
PCA_COMPONENTS = 120             # of the face set's ~200
PCA_PRIOR = 1e-6                 # m^2: a residual's noise variance, the ridge weight on (a_k / sigma_k)^2
# A landmark counts as this many surface pairs, per PCA iteration: MediaPipe's
# landmarks bring the template into the scan's basin, but they sit a few mm
# apart on different faces, so the surface takes over (full weight throughout
# slid the mask by ~2 mm and bent the extrapolated forehead by ~2 cm).
PCA_LANDMARK_WEIGHTS = (4.0, 4.0, 1.0, 0.3, 0.1, 0.1)
ICP_LANDMARK_WEIGHT = 0.1
PAIR_MAX_DISTANCE = 0.01         # m: farther closest-point pairs are not used
PAIR_MAX_TANGENTIAL = 1.5       # x the scan's mean edge length: farther sideways, a pair is off the scan's edge
REVERSE_WEIGHT = 1.0             # scan -> model pairs against model -> scan pairs (keeps the fit from sliding)
PAIR_MIN_NORMAL_DOT = 0.5        # pairs whose normals disagree more are not used
POINT_TO_POINT = 0.1             # weight of the tangential (point-to-point) part against point-to-plane
STIFFNESS = (30.0, 10.0, 3.0, 1.0, 0.3)   # membrane weights, relative to the mean pair weight
ICP_STEPS_PER_STIFFNESS = 2
CG_TOLERANCE = 1e-6              # relative residual of each displacement solve
CG_MAX_ITERATIONS = 500
DISPLACEMENT_DAMPING = 1e-4      # keeps the displacement system definite where nothing pulls
# Where the scan is silent (above a cut, holes, behind hair): the PCA prior's posterior mean
# given the observed vertices, joined to the fit by a displacement that decays from the border
OBSERVED_MAX_DISTANCE = 0.001    # m: a registered vertex this close to a kept pair's scan point is observed
OBSERVED_PCA_DISTANCE = 0.003    # m: the same for the PCA fit (it lies farther from the scan)
OBSERVED_ERODE_DISTANCE = 0.004  # m: observed vertices this close to an unobserved one are not (the least certain)
POSTERIOR_NOISE = 0.01           # m: per-coordinate noise of an observed vertex (correlated correspondence sliding)
POSTERIOR_ROTATION_SD = np.inf   # rad: prior SD of the observed part's rotation left by the fit
POSTERIOR_ROUNDS = 3             # alternations of the posterior's scores and its rigid pose
BLEND_SCREENING = 0.05           # screened membrane (L + s I) d = 0: the border offset decays over ~1/sqrt(s) rings


@dataclass(frozen=True)
class RegistrationOptions:
    """The knobs of :func:`register_scan`; each default is the module constant of
    the same name in capitals (e.g. ``pair_max_distance`` = PAIR_MAX_DISTANCE),
    which documents why it has that value.  Pass any of them to
    :func:`register_scan` as a keyword (``register_scan(..., pair_max_distance=0.02)``)
    or as ``options=RegistrationOptions(...)``.

    Landmarks and similarity (steps 1-2)
        min_landmark_hits : landmark rays (of 468) that must hit the scan
        landmark_trim : landmarks beyond this x the median residual are dropped
        landmark_rounds : rounds of the trimmed similarity
        max_landmark_residual : median landmark residual / template size above which
            the scan is not a face
        unit_tolerance : ``|log(scale / unit)|`` below which the scale snaps to a known unit
    Closest-point pairs (steps 3-4)
        pair_max_distance : m, farther pairs are not used
        pair_max_tangential : x the scan's mean edge length: a pair farther sideways
            is off the scan's edge
        pair_min_normal_dot : pairs whose normals disagree more are not used
        reverse_weight : scan -> model pairs against model -> scan pairs
        point_to_point : weight of the point-to-point part against point-to-plane
    PCA fit (step 3)
        pca_prior : m^2, a residual's noise variance: the ridge weight on ``(a_k / sigma_k)^2``
        pca_landmark_weights : landmark weight of each solve (one solve per entry)
    Non-rigid ICP (step 4)
        icp_landmark_weight : landmark weight
        stiffness : membrane weights, relative to the mean pair weight, one stage each
        icp_steps_per_stiffness : ICP steps per stage
        cg_tolerance, cg_max_iterations : of each displacement solve
        displacement_damping : keeps the displacement system definite where nothing pulls
    Where the scan is silent (step 5)
        observed_max_distance : m, a registered vertex this close to its kept pair's
            scan point is observed
        observed_pca_distance : m, the same for the PCA fit (it lies farther from the scan)
        observed_erode_distance : m, observed vertices this close to an unobserved one are not
        posterior_noise : m, per-coordinate noise of an observed vertex
        posterior_rotation_sd : rad, prior SD of the observed part's rotation (inf: free)
        posterior_rounds : alternations of the posterior's scores and its rigid pose
        blend_screening : screened membrane ``(L + s I) d = 0`` joining fit and prior
    Acceptance
        max_fit_distance : median scan -> registered distance / the scan's extent above
            which the scan is refused
    """

    min_landmark_hits: int = MIN_LANDMARK_HITS
    landmark_trim: float = LANDMARK_TRIM
    landmark_rounds: int = LANDMARK_ROUNDS
    max_landmark_residual: float = MAX_LANDMARK_RESIDUAL
    unit_tolerance: float = UNIT_TOLERANCE
    pair_max_distance: float = PAIR_MAX_DISTANCE
    pair_max_tangential: float = PAIR_MAX_TANGENTIAL
    pair_min_normal_dot: float = PAIR_MIN_NORMAL_DOT
    reverse_weight: float = REVERSE_WEIGHT
    point_to_point: float = POINT_TO_POINT
    pca_prior: float = PCA_PRIOR
    pca_landmark_weights: tuple = PCA_LANDMARK_WEIGHTS
    icp_landmark_weight: float = ICP_LANDMARK_WEIGHT
    stiffness: tuple = STIFFNESS
    icp_steps_per_stiffness: int = ICP_STEPS_PER_STIFFNESS
    cg_tolerance: float = CG_TOLERANCE
    cg_max_iterations: int = CG_MAX_ITERATIONS
    displacement_damping: float = DISPLACEMENT_DAMPING
    observed_max_distance: float = OBSERVED_MAX_DISTANCE
    observed_pca_distance: float = OBSERVED_PCA_DISTANCE
    observed_erode_distance: float = OBSERVED_ERODE_DISTANCE
    posterior_noise: float = POSTERIOR_NOISE
    posterior_rotation_sd: float = POSTERIOR_ROTATION_SD
    posterior_rounds: int = POSTERIOR_ROUNDS
    blend_screening: float = BLEND_SCREENING
    max_fit_distance: float = MAX_FIT_DISTANCE


DEFAULT_OPTIONS = RegistrationOptions()


@dataclass(frozen=True)
class PinholeCamera:
    """A square perspective camera at ``centre + (0, 0, distance)`` looking down -z.

    centre : (3,) float, the point at the image centre, in the rendered mesh's coordinates
    distance : float, camera distance from ``centre``
    fov_deg : float, vertical (= horizontal) field of view
    size : int, image width = height in px
    """

    centre: tuple
    distance: float
    fov_deg: float
    size: int

    def rays(self, pixels: np.ndarray) -> tuple:
        """Rays (origins (k, 3), unit directions (k, 3)) through continuous pixel
        coordinates (k, 2) (x right, y down, pixel centres at integer + 0.5)."""
        px = np.asarray(pixels, float)
        tan_half = np.tan(np.radians(self.fov_deg) / 2.0)
        x_ndc = 2.0 * px[:, 0] / self.size - 1.0
        y_ndc = 1.0 - 2.0 * px[:, 1] / self.size
        d = np.column_stack([x_ndc * tan_half, y_ndc * tan_half, -np.ones(len(px))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        origin = np.asarray(self.centre, float) + [0.0, 0.0, self.distance]
        return np.tile(origin, (len(px), 1)), d


#: ``render(vertices (n, 3), faces (f, 3), vertex_colors (n, 3) uint8 or None)
#: -> (image (s, s, 3) uint8, PinholeCamera)``: a frontal view (looking down -z,
#: +y up) of the whole mesh.
RenderFrontal = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"], tuple]

# Rotations tried, in order, until the render shows a face: the convention
# (facing +z, +y up) first, then the other ways a scanner may export a head.
ORIENTATIONS = {
    "facing +z": np.eye(3),
    "facing -z": np.diag([-1.0, 1.0, -1.0]),
    "facing +x": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
    "facing -x": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    "facing -y (z up)": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
    "facing +y (z up)": np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]),
}


@dataclass(frozen=True)
class Template:
    """What a scan is fitted with: the face set's mean and statistics.

    mean : (n, 3) float64, metres, +x the character's left, +y up, facing +z
    faces : (f, 3) int64
    components : (c, 3n) float64, orthonormal principal directions
    sigmas : (c,) float64, standard deviations along them
    landmark_matrix : (468, n) sparse, template landmarks = matrix @ vertices
    landmark_weights : (468,) float64 in [0, 1]
    border : (b,) int64, the face set's fixed vertices
    """

    mean: np.ndarray
    faces: np.ndarray
    components: np.ndarray
    sigmas: np.ndarray
    landmark_matrix: object
    landmark_weights: np.ndarray
    border: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    @property
    def size(self) -> float:
        """Diagonal of the mean's bounding box (m)."""
        return float(np.linalg.norm(self.mean.max(axis=0) - self.mean.min(axis=0)))

    def membrane(self) -> sp.csr_matrix:
        """(n, n) graph Laplacian of the template's edges (membrane energy of a displacement)."""
        if "membrane" not in self._cache:
            f = self.faces
            e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
            n = self.n_vertices
            adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
            adj = (adj + adj.T).tocsr()
            self._cache["membrane"] = (sp.diags(np.asarray(adj.sum(axis=1)).ravel()) - adj).tocsr()
        return self._cache["membrane"]


def template_from_face_set(face_set, correspondence, n_components: int = PCA_COMPONENTS) -> Template:
    """The :class:`Template` of a face set and its MediaPipe correspondence
    (:func:`generators.photo.correspondence.load_correspondence`)."""
    stats = face_set.stats
    k = min(int(n_components), len(stats.eigenvalues))
    return Template(mean=np.asarray(stats.mean, float), faces=np.asarray(face_set.faces, np.int64),
                    components=np.asarray(stats.components[:k], float),
                    sigmas=np.sqrt(np.asarray(stats.eigenvalues[:k], float)),
                    landmark_matrix=correspondence.vertex_weights(np.asarray(face_set.faces)),
                    landmark_weights=np.asarray(correspondence.weights, float),
                    border=np.asarray(face_set.border, np.int64))


@dataclass(frozen=True)
class Registration:
    """One registered scan.

    vertices : (n, 3) float64, the template's topology, metres, the face set's frame
    colors : (n, 3) uint8 or None, the scan's colours at the nearest surface points
    units : str, the scan's detected unit ("millimetres", ... or "unknown")
    scale : float, scan units per metre (the unit's, or the measured one when unknown)
    orientation : str, which of ORIENTATIONS showed the face
    to_template : (4, 4) float64, scan coordinates -> registered frame (similarity)
    scan_landmarks : (468, 3) float64, back-projected landmarks in scan coordinates (NaN: missed)
    landmark_error : float, weighted median |registered landmark - scan landmark|, scan units
    median_distance, p95_distance : float, scan -> registered surface distance, scan units
    extent : float, the scan's bounding-box diagonal, scan units
    coverage : float, fraction of scan vertices whose nearest registered point is inside the mask
    distances : (m,) float64, per scan vertex (NaN outside the mask), scan units
    observed : (n,) bool, registered vertices the scan observes (the rest is the PCA prior's
        posterior mean given them, :func:`posterior_mean`)
    unobserved_to_mean : float, median distance of the unobserved vertices to the mean face
        (rigidly aligned), scan units; NaN when the scan observes the whole mask
    """

    vertices: np.ndarray
    colors: np.ndarray | None
    units: str
    scale: float
    orientation: str
    to_template: np.ndarray
    scan_landmarks: np.ndarray
    landmark_error: float
    median_distance: float
    p95_distance: float
    extent: float
    coverage: float
    distances: np.ndarray
    observed: np.ndarray
    unobserved_to_mean: float

    def summary(self) -> dict:
        """JSON-ready figures (distances also as fractions of the scan's extent)."""
        return {"units": self.units, "scale_per_metre": round(self.scale, 6),
                "orientation": self.orientation,
                "median_distance": self.median_distance, "p95_distance": self.p95_distance,
                "median_distance_fraction": self.median_distance / self.extent,
                "p95_distance_fraction": self.p95_distance / self.extent,
                "landmark_error": self.landmark_error, "extent": self.extent,
                "coverage": self.coverage,
                "observed_fraction": float(np.mean(self.observed)),
                "unobserved_to_mean": None if np.isnan(self.unobserved_to_mean) else self.unobserved_to_mean,
                "unobserved_to_mean_fraction": (None if np.isnan(self.unobserved_to_mean)
                                                else self.unobserved_to_mean / self.extent),
                "scan_to_registered": np.round(self.to_template, 12).tolist()}


# ---- validation ------------------------------------------------------------

def check_scan(vertices, faces, name: str = "scan") -> tuple:
    """Validate a scan; returns (vertices float64 (m, 3), faces int64 (t, 3)).

    Raises
    ------
    BadInput naming ``name`` for too few vertices or triangles, non-finite
    coordinates, bad indices or a flat/degenerate mesh.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise BadInput(f"{name}: expected vertices (m, 3) and triangles (t, 3), got {v.shape} and {f.shape}")
    if len(v) < MIN_SCAN_VERTICES or len(f) < MIN_SCAN_TRIANGLES:
        raise BadInput(f"{name}: far too few vertices to be a face scan ({len(v)} vertices, "
                       f"{len(f)} triangles; at least {MIN_SCAN_VERTICES} and {MIN_SCAN_TRIANGLES} needed)")
    if not np.isfinite(v).all():
        raise BadInput(f"{name}: vertex {int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])} "
                       "has a non-finite coordinate")
    if f.min() < 0 or f.max() >= len(v):
        raise BadInput(f"{name}: a triangle references a vertex that does not exist")
    extent = np.ptp(v, axis=0)
    if np.sort(extent)[0] <= 1e-6 * extent.max():
        raise BadInput(f"{name}: the mesh is flat (extent {extent.tolist()}), not a face scan")
    return v, f


# ---- geometry helpers --------------------------------------------------------

def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n,) bool: vertices on an open edge."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    mask = np.zeros(n_vertices, bool)
    mask[uniq[counts == 1].ravel()] = True
    return mask


def closest_points(mesh, points: np.ndarray) -> tuple:
    """Closest surface points (k, 3), distances (k,) and triangle ids (k,) on a trimesh."""
    import trimesh

    closest, distance, tri = trimesh.proximity.closest_point(mesh, points)
    return closest, distance, tri


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> tuple:
    """Distance of each point to a mesh surface and whether its nearest vertex is on the mesh's
    open border (the point then lies outside the surface, not on it).

    Exact point-to-triangle distances over the triangles around the ``k``
    nearest vertices (a KD-tree narrows the search; far faster than a
    bounding-box tree for the ~10k points of a scan).

    Returns
    -------
    distance : (k,) float64;  outside : (k,) bool
    """
    from scipy.spatial import cKDTree

    import trimesh

    pts = np.asarray(points, float)
    _, near = cKDTree(vertices).query(pts, k=6)
    # vertex -> incident triangles, padded
    vf = trimesh.Trimesh(vertices, faces, process=False).vertex_faces  # (n, maxdeg), -1 padded
    cand = vf[near].reshape(len(pts), -1)
    valid = cand >= 0
    cand = np.where(valid, cand, 0)
    tri = vertices[faces[cand]]                               # (k, c, 3, 3)
    q = np.broadcast_to(pts[:, None, :], tri.shape[:2] + (3,)).reshape(-1, 3)
    cp = trimesh.triangles.closest_point(tri.reshape(-1, 3, 3), q).reshape(tri.shape[:2] + (3,))
    d = np.linalg.norm(cp - pts[:, None, :], axis=2)
    d = np.where(valid, d, np.inf).min(axis=1)
    border = boundary_vertex_mask(faces, len(vertices))
    return d, border[near[:, 0]]


# ---- landmarks ----------------------------------------------------------------

def scan_landmarks(vertices, faces, render: RenderFrontal, *, vertex_colors=None,
                   name: str = "scan", min_hits: int = MIN_LANDMARK_HITS) -> tuple:
    """MediaPipe's 468 landmarks on the scan's surface.

    Returns
    -------
    points : (468, 3) float64, scan coordinates, NaN where the ray missed the scan
    orientation : str, the key of :data:`ORIENTATIONS` that showed the face

    Raises
    ------
    BadInput naming ``name`` if no orientation's render shows a face, or too
    few landmark rays hit the scan.
    """
    import trimesh

    from generators.photo.landmarks import detect_landmarks

    v, f = check_scan(vertices, faces, name)
    centre = (v.max(axis=0) + v.min(axis=0)) / 2.0
    causes = []
    for orientation, rot in ORIENTATIONS.items():
        turned = (v - centre) @ rot.T
        image, camera = render(turned, f, vertex_colors)
        try:
            lm = detect_landmarks(image, what=f"{name} ({orientation} render)")
        except BadInput as exc:
            causes.append(str(exc).split(": ", 1)[-1].replace("photo", "render"))
            continue
        origins, directions = camera.rays(lm.points)
        mesh = trimesh.Trimesh(turned, f, process=False)
        loc, ray_idx, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
        points = np.full((len(lm.points), 3), np.nan)
        points[ray_idx] = loc @ rot + centre   # back to scan coordinates
        hits = int(np.isfinite(points[:, 0]).sum())
        if hits < min_hits:
            causes.append(f"only {hits} of {len(points)} landmarks fell on the surface")
            continue
        return points, orientation
    raise BadInput(f"{name}: not a face: no face found on renders of the scan from "
                   f"{len(ORIENTATIONS)} directions ({'; '.join(sorted(set(causes)))})")


def similarity_to_template(scan_points: np.ndarray, template: Template, *, name: str = "scan",
                           options: RegistrationOptions = DEFAULT_OPTIONS) -> tuple:
    """Trimmed weighted similarity from template landmarks to scan landmarks
    (``options``: landmark_rounds, landmark_trim, max_landmark_residual, min_landmark_hits).

    Returns
    -------
    s, R, t : similarity with ``s R template + t ~ scan`` (scan units)
    used : (468,) bool, landmarks kept
    residual : float, weighted median residual / (s * template size)

    Raises
    ------
    BadInput if the landmarks do not fit a face shape (not a face).
    """
    tpl = template.landmark_matrix @ template.mean
    ok = np.isfinite(scan_points[:, 0]) & (template.landmark_weights > 0)
    w = np.where(ok, template.landmark_weights, 0.0)
    target = np.where(ok[:, None], scan_points, 0.0)
    used = ok.copy()
    for _ in range(options.landmark_rounds):
        s, rot, t = umeyama(tpl[used], target[used], w[used])
        res = np.linalg.norm(s * tpl @ rot.T + t - target, axis=1)
        med = np.median(res[used])
        used = ok & (res <= options.landmark_trim * max(med, 1e-12 * s))
    s, rot, t = umeyama(tpl[used], target[used], w[used])
    res = np.linalg.norm(s * tpl @ rot.T + t - target, axis=1)
    relative = float(np.median(res[used]) / (s * template.size))
    if relative > options.max_landmark_residual or used.sum() < options.min_landmark_hits // 2:
        raise BadInput(f"{name}: not a face: its landmarks do not fit a face's shape (median "
                       f"residual {relative:.1%} of the face's size, at most "
                       f"{options.max_landmark_residual:.0%} allowed)")
    return s, rot, t, used, relative


def detect_units(scale: float, tolerance: float = UNIT_TOLERANCE) -> tuple:
    """(name, scale): the known unit of ``scale`` scan units per metre, or ("unknown", scale).

    >>> detect_units(1012.0)
    ('millimetres', 1000.0)
    >>> detect_units(3.0)
    ('unknown', 3.0)
    """
    for unit, per_metre in UNITS.items():
        if abs(np.log(scale / per_metre)) < tolerance:
            return unit, per_metre
    return "unknown", float(scale)


# ---- fitting --------------------------------------------------------------------

@dataclass(frozen=True)
class ScanSurface:
    """A scan prepared for closest-point queries (template frame, metres).

    vertices, normals : (m, 3) float64;  border : (m,) bool, on an open edge
    tree : scipy.spatial.cKDTree of the vertices;  spacing : float, mean edge length
    """

    vertices: np.ndarray
    normals: np.ndarray
    border: np.ndarray
    tree: object
    spacing: float

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray) -> "ScanSurface":
        from scipy.spatial import cKDTree

        e = vertices[faces] - vertices[np.roll(faces, 1, axis=1)]
        return cls(vertices, vertex_normals(vertices, faces), boundary_vertex_mask(faces, len(vertices)),
                   cKDTree(vertices), float(np.linalg.norm(e, axis=2).mean()))


    def moved(self, rotation: np.ndarray, translation: np.ndarray) -> "ScanSurface":
        """The surface after ``x -> rotation x + translation``."""
        from scipy.spatial import cKDTree

        v = self.vertices @ rotation.T + translation
        return ScanSurface(v, self.normals @ rotation.T, self.border, cKDTree(v), self.spacing)


def _pairs(model_v, model_n, scan: ScanSurface, options: RegistrationOptions = DEFAULT_OPTIONS):
    """Closest scan vertex of each model vertex, kept if near, facing alike, not on
    the scan's border, and not off to the side of it: a model vertex beyond the
    scan's edge finds its nearest vertex on the edge, sideways (tangentially)
    by more than the scan's vertex spacing; pulling it there would fold the
    mask onto the scan's border."""
    dist, idx = scan.tree.query(model_v)
    sn = scan.normals[idx]
    offset = scan.vertices[idx] - model_v
    tangential = np.linalg.norm(offset - sn * (offset * sn).sum(axis=1, keepdims=True), axis=1)
    keep = (dist < options.pair_max_distance) & ((model_n * sn).sum(axis=1) > options.pair_min_normal_dot)
    keep &= ~scan.border[idx] & (tangential < options.pair_max_tangential * scan.spacing)
    return idx, keep


def _reverse_pairs(model_v, model_n, model_border, scan: ScanSurface,
                   options: RegistrationOptions = DEFAULT_OPTIONS):
    """Nearest model vertex of each scan vertex, with the same tests as :func:`_pairs`
    (the model's own open border excluded: scan parts beyond the mask, such
    as a neck, ears or hair, find their nearest model vertex there).

    Returns (scan indices (k,), model indices (k,), weight per pair): the
    weights balance the two directions by their vertex counts."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(model_v).query(scan.vertices)
    mn = model_n[idx]
    offset = scan.vertices - model_v[idx]
    tangential = np.linalg.norm(offset - mn * (offset * mn).sum(axis=1, keepdims=True), axis=1)
    keep = (dist < options.pair_max_distance) & ((mn * scan.normals).sum(axis=1) > options.pair_min_normal_dot)
    keep &= ~model_border[idx] & ~scan.border & (tangential < options.pair_max_tangential * scan.spacing)
    j = np.flatnonzero(keep)
    return j, idx[j], options.reverse_weight * len(model_v) / max(len(scan.vertices), 1)


def fit_pca(scan: ScanSurface, lm_target, lm_weight, template: Template,
            landmark_weights=None, *, options: RegistrationOptions = DEFAULT_OPTIONS) -> tuple:
    """The template's shape coefficients fitted to the scan (template frame, metres).

    Minimises, over the scores ``a`` of ``v = mean + B a``, one linear solve
    per entry of ``landmark_weights`` (pairs found anew each time):
    point-to-plane (both directions) + ``point_to_point`` point-to-point
    distances of the kept pairs, the entry x landmark distances, and
    ``pca_prior`` |a / sigma|^2 (``options``, :class:`RegistrationOptions`;
    ``landmark_weights`` defaults to its ``pca_landmark_weights``).  The population's faces are aligned without
    scale, so size is one of the shape modes; free rigid or size terms were
    tried and let the unseen forehead swing by centimetres.

    After each solve the scan is rigidly re-aligned onto the fit.

    Returns
    -------
    vertices : (n, 3) float64
    scan : ScanSurface, the scan re-aligned;  lm_target : (468, 3), likewise
    transform : (4, 4) float64, the re-alignment (applied after the input frame)
    """
    landmark_weights = options.pca_landmark_weights if landmark_weights is None else landmark_weights
    point_to_point = options.point_to_point
    mean = template.mean
    n = len(mean)
    basis = np.ascontiguousarray(template.components.T)
    prior = 1.0 / template.sigmas ** 2 * options.pca_prior
    lm = template.landmark_matrix
    lm_basis = np.stack([lm @ basis[d::3] for d in range(3)], axis=1)  # (468, 3, p)
    lm_mean = lm @ mean
    # the landmark and point-to-point normal equations are assembled once; each
    # iteration removes the rows of the vertices whose pairs were dropped
    lm_gram = np.einsum("l,ldp,ldq->pq", lm_weight, lm_basis, lm_basis)
    per_axis = [np.ascontiguousarray(basis[d::3]) for d in range(3)]   # (n, p) each
    full_gram = basis.T @ basis
    model_border = boundary_vertex_mask(template.faces, n)
    lm_model = template.landmark_matrix
    transform = np.eye(4)
    v = mean
    for lm_w in landmark_weights:
        nrm = vertex_normals(v, template.faces)
        idx, keep = _pairs(v, nrm, scan, options)
        sj, mi, wr = _reverse_pairs(v, nrm, model_border, scan, options)
        rn, rr = scan.normals[sj], scan.vertices[sj] - mean[mi]
        rev = sum(per_axis[d][mi] * rn[:, d:d + 1] for d in range(3))
        k, drop = np.flatnonzero(keep), np.flatnonzero(~keep)
        nn, r0 = scan.normals[idx[k]], scan.vertices[idx[k]] - mean[k]            # want basis x = r0
        rows = [b[k] for b in per_axis]
        plane = rows[0] * nn[:, :1] + rows[1] * nn[:, 1:2] + rows[2] * nn[:, 2:]
        dropped = np.concatenate([b[drop] for b in per_axis])
        gram = (plane.T @ plane + point_to_point * (full_gram - dropped.T @ dropped)
                + wr * rev.T @ rev + lm_w * lm_gram + np.diag(prior))
        lm_rhs = np.einsum("l,ldp,ld->p", lm_weight, lm_basis, lm_target - lm_mean)
        rhs = (plane.T @ (nn * r0).sum(axis=1) + wr * rev.T @ (rn * rr).sum(axis=1)
               + point_to_point * sum(rows[d].T @ r0[:, d] for d in range(3)) + lm_w * lm_rhs)
        x = np.linalg.solve(gram, rhs)
        v = mean + (basis @ x).reshape(n, 3)
        # the shape modes hold no rigid motion: re-align the scan onto the fit
        # (weighted Kabsch over the pairs and landmarks), else a degree of
        # pitch left by the landmarks is taken up as shape
        src = np.concatenate([scan.vertices[idx[k]], lm_target])
        dst = np.concatenate([v[k], lm_model @ v])
        w = np.concatenate([np.ones(len(k)), lm_w * lm_weight])
        rot, t = kabsch(src, dst, w)
        scan = scan.moved(rot, t)
        lm_target = lm_target @ rot.T + t
        moved = np.eye(4)
        moved[:3, :3], moved[:3, 3] = rot, t
        transform = moved @ transform
    return v, scan, lm_target, transform


def fit_nonrigid(v0, scan: ScanSurface, lm_target, lm_weight, template: Template,
                 stiffness=None, steps: int | None = None, *,
                 options: RegistrationOptions = DEFAULT_OPTIONS) -> np.ndarray:
    """Non-rigid ICP: a smooth displacement of ``v0`` (n, 3) onto the scan; returns (n, 3).

    Each step solves, for the displacement ``d`` (3n unknowns, one sparse
    system), point-to-plane + ``point_to_point`` point-to-point terms of the kept
    pairs, the landmarks, ``stiffness`` x membrane energy of ``d`` and a tiny
    damping, so that unmatched vertices follow their neighbours and relax to
    ``v0`` (the PCA fit) far from any data.  ``stiffness`` and ``steps`` (per
    stiffness) default to ``options``' (:class:`RegistrationOptions`).
    """
    from scipy.sparse.linalg import cg

    stiffness = options.stiffness if stiffness is None else stiffness
    steps = options.icp_steps_per_stiffness if steps is None else steps
    n = len(v0)
    lap = sp.kron(template.membrane(), sp.eye(3), format="csr")
    lm3 = sp.kron(template.landmark_matrix, sp.eye(3), format="csr")     # (3*468, 3n)
    wl = np.repeat(options.icp_landmark_weight * lm_weight, 3)
    lm_normal = (lm3.T @ sp.diags(wl) @ lm3).tocsr()
    lm_target_flat = lm_target.ravel()
    d = np.zeros(3 * n)
    model_border = boundary_vertex_mask(template.faces, n)
    for alpha in stiffness:
        for _ in range(steps):
            v = v0 + d.reshape(n, 3)
            nrm = vertex_normals(v, template.faces)
            idx, keep = _pairs(v, nrm, scan, options)
            nn = np.where(keep[:, None], scan.normals[idx], 0.0)
            w_pt = np.where(keep, options.point_to_point, 0.0)
            # per-vertex 3x3 blocks: n n^T + w_pt I
            blocks = nn[:, :, None] * nn[:, None, :] + w_pt[:, None, None] * np.eye(3)
            r = scan.vertices[idx] - v0                                        # target for d
            rhs_v = np.einsum("kij,kj->ki", blocks, np.where(keep[:, None], r, 0.0))
            # scan -> model pairs: point-to-plane on the scan's normal at the model vertex
            sj, mi, wr = _reverse_pairs(v, nrm, model_border, scan, options)
            rn = scan.normals[sj]
            np.add.at(blocks, mi, wr * rn[:, :, None] * rn[:, None, :])
            np.add.at(rhs_v, mi, wr * rn * ((scan.vertices[sj] - v0[mi]) * rn).sum(axis=1, keepdims=True))
            rhs_v = rhs_v.ravel()
            rows = np.repeat(np.arange(3 * n).reshape(n, 3), 3, axis=1).ravel()
            cols = np.tile(np.arange(3 * n).reshape(n, 3), (1, 3)).ravel()
            data_mat = sp.csr_matrix((blocks.ravel(), (rows, cols)), shape=(3 * n, 3 * n))
            scale = max(float(keep.mean()), 1e-3)
            system = (data_mat + lm_normal + (alpha * scale) * lap
                      + options.displacement_damping * sp.eye(3 * n)).tocsr()
            rhs = rhs_v + lm3.T @ (wl * (lm_target_flat - lm3 @ v0.ravel()))
            # SPD system: conjugate gradients warm-started from the last step
            # (a few ms; a direct sparse factorisation takes ~1 s here)
            precond = sp.diags(1.0 / system.diagonal())
            d, _ = cg(system, rhs, x0=d, rtol=options.cg_tolerance, maxiter=options.cg_max_iterations,
                      M=precond)
    return v0 + d.reshape(n, 3)


def observed_vertices(vertices: np.ndarray, scan: ScanSurface, template: Template, *,
                      max_distance: float = OBSERVED_MAX_DISTANCE,
                      erode_distance: float = OBSERVED_ERODE_DISTANCE,
                      options: RegistrationOptions = DEFAULT_OPTIONS) -> np.ndarray:
    """(n,) bool: the registered vertices the scan observes.

    A vertex is observed when it has a kept closest-point pair (:func:`_pairs`:
    near, facing alike, not on the scan's border nor off to its side) whose scan
    point lies within ``max_distance`` of it along the scan's normal; the
    observed part then loses its vertices within ``erode_distance`` of an
    unobserved one (above a cut, a hole, hair), where the fit is least
    certain.  A distance, not a number of edge rings: the mask's triangles
    are large towards its rim (three rings there were several centimetres
    of forehead a scan did show).
    """
    from scipy.spatial import cKDTree

    nrm = vertex_normals(vertices, template.faces)
    idx, keep = _pairs(vertices, nrm, scan, options)  # options: the pairs' tests
    along = np.abs(((scan.vertices[idx] - vertices) * scan.normals[idx]).sum(axis=1))
    observed = keep & (along < max_distance)
    if observed.all() or not observed.any():
        return observed
    gap, _ = cKDTree(vertices[~observed]).query(vertices[observed])
    out = observed.copy()
    out[observed] = gap > erode_distance
    return out


def posterior_mean(vertices: np.ndarray, observed: np.ndarray, template: Template, *,
                   noise: float = POSTERIOR_NOISE, rotation_sd: float = POSTERIOR_ROTATION_SD,
                   rounds: int = POSTERIOR_ROUNDS) -> np.ndarray:
    """The face set's PCA prior's posterior mean given the observed vertices; (n, 3) in their frame.

    With ``v = mean + sum_k a_k u_k``, ``a_k ~ N(0, sigma_k^2)`` and each observed
    coordinate seen with Gaussian noise of ``noise`` (m), up to a rigid motion
    (a flat prior: the observed part's pose is the scan's, not a shape), the
    scores' posterior mean solves ``(B_o^T B_o + noise^2 diag(1 / sigma^2)) a =
    B_o^T (x_o - mean_o)`` jointly with a linearised rotation and translation
    (``B_o``: the components' rows of the observed vertices).  The pose is
    free because the shape modes are rigid-free over the whole mask only: over
    a part (a face cut above the brows) a millimetre of offset, taken up as
    shape, swung the unobserved forehead by centimetres.  ``rounds`` Gauss-Newton
    steps re-align the observed vertices (Kabsch) onto the posterior; the
    result is mapped back to their frame.  Where nothing is observed the
    posterior is the mean face.

    Parameters
    ----------
    vertices : (n, 3) float, the registered face (its unobserved vertices are not read)
    observed : (n,) bool, :func:`observed_vertices`
    """
    obs = np.flatnonzero(observed)
    if len(obs) < 3:
        return template.mean.copy()
    rows = (3 * obs[:, None] + np.arange(3)).ravel()
    basis_o = np.ascontiguousarray(template.components[:, rows].T)           # (3k, c)
    c = basis_o.shape[1]
    centre = template.mean[obs].mean(axis=0)
    # the shape block of the normal equations is the same every round (computed once)
    gram = np.zeros((c + 6, c + 6))
    gram[:c, :c] = basis_o.T @ basis_o + np.diag(noise ** 2 / template.sigmas ** 2)
    rot, t = np.eye(3), np.zeros(3)
    pred = template.mean
    for _ in range(int(rounds)):
        seen = vertices[obs] @ rot.T + t                                      # in the prior's frame
        # rigid columns: translation (3) and a small rotation about the observed centroid (3)
        p = seen - centre
        rigid = np.zeros((len(obs), 3, 6))
        rigid[:, :, :3] = np.eye(3)
        rigid[:, 0, 4], rigid[:, 0, 5] = p[:, 2], -p[:, 1]
        rigid[:, 1, 3], rigid[:, 1, 5] = -p[:, 2], p[:, 0]
        rigid[:, 2, 3], rigid[:, 2, 4] = p[:, 1], -p[:, 0]
        rigid = rigid.reshape(-1, 6)
        cross = basis_o.T @ rigid
        gram[:c, c:], gram[c:, :c] = cross, cross.T
        gram[c:, c:] = rigid.T @ rigid + np.diag(np.r_[np.zeros(3), np.full(3, (noise / rotation_sd) ** 2)])
        r = (seen - template.mean[obs]).ravel()
        x = np.linalg.solve(gram, np.r_[basis_o.T @ r, rigid.T @ r])
        pred = template.mean + (template.components.T @ x[:c]).reshape(-1, 3)
        rot, t = kabsch(vertices[obs], pred[obs])
    return (pred - t) @ rot


def blend_unobserved(vertices: np.ndarray, prior: np.ndarray, observed: np.ndarray, template: Template, *,
                     screening: float = BLEND_SCREENING) -> np.ndarray:
    """The fit where observed, the prior elsewhere, joined smoothly; (n, 3).

    The offset ``d = vertices - prior`` is kept on the observed vertices and
    extended into the unobserved ones as the solution of the screened membrane
    equation ``(L + screening I) d = 0`` (L: the mesh graph's Laplacian), so it
    is continuous at the border and fades to zero over ~``1 / sqrt(screening)``
    edge rings: far from the scan's data the face is the prior's.
    """
    from scipy.sparse.linalg import splu

    u = np.flatnonzero(~observed)
    o = np.flatnonzero(observed)
    if len(u) == 0:
        return np.array(vertices, dtype=float)
    lap = template.membrane()
    d = np.asarray(vertices, float) - prior
    system = (lap[u][:, u] + screening * sp.eye(len(u))).tocsc()
    d_u = splu(system).solve(np.ascontiguousarray(-(lap[u][:, o] @ d[o])))
    out = np.array(vertices, dtype=float)
    out[u] = prior[u] + d_u
    return out


def distance_to_mean(vertices: np.ndarray, where: np.ndarray, template: Template) -> float:
    """Median distance (m) of ``vertices`` to the mean face over the vertices ``where``, the mean
    rigidly aligned onto ``vertices`` first (NaN if ``where`` is empty)."""
    if not np.any(where):
        return float("nan")
    rot, t = kabsch(template.mean, vertices)
    return float(np.median(np.linalg.norm(template.mean[where] @ rot.T + t - vertices[where], axis=1)))


def transfer_colors(points: np.ndarray, scan_v: np.ndarray, scan_f: np.ndarray,
                    colors: np.ndarray) -> np.ndarray:
    """Colours (k, 3) uint8 at the scan's surface points nearest ``points`` (barycentric blend)."""
    import trimesh

    mesh = trimesh.Trimesh(scan_v, scan_f, process=False)
    closest, _, tri = closest_points(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(scan_v[scan_f[tri]], closest)
    bary = np.clip(bary, 0.0, None)
    bary /= np.where(bary.sum(axis=1, keepdims=True) > 0, bary.sum(axis=1, keepdims=True), 1.0)
    c = np.asarray(colors, float)[:, :3][scan_f[tri]]
    return np.clip(np.rint(np.einsum("kj,kjd->kd", bary, c)), 0, 255).astype(np.uint8)


def register_scan(vertices, faces, template: Template, render: RenderFrontal, *,
                  vertex_colors=None, name: str = "scan", options: RegistrationOptions | None = None,
                  **knobs) -> Registration:
    """Register one scan to the template's topology.

    Parameters
    ----------
    vertices : (m, 3) float, faces : (t, 3) int, the scan in any unit and topology
    template : Template of the face set (:func:`template_from_face_set`)
    render : RenderFrontal, draws a frontal view for the landmark detector
    vertex_colors : (m, 3) uint8 or None, kept on the registered face
    name : str, used in error messages (the scan's file name)
    options : RegistrationOptions or None, the fit's knobs (default: the module's constants)
    **knobs : any field of :class:`RegistrationOptions` by name, replacing that of
        ``options`` (e.g. ``pair_max_distance=0.02``, ``stiffness=(10.0, 1.0)``);
        an unknown name is a TypeError, as for any keyword

    Raises
    ------
    BadInput naming ``name`` if the scan is not a face, far too small, or
    cannot be brought within ``max_fit_distance`` of its surface.

    Examples
    --------
    A scan is checked before anything is fitted (no template or renderer needed
    to refuse it):

    >>> import numpy as np
    >>> register_scan(np.zeros((3, 3)), [[0, 1, 2]], None, None, name="tiny.ply")
    Traceback (most recent call last):
    ...
    caristudy_common.errors.BadInput: tiny.ply: far too few vertices to be a face scan (3 vertices, 1 triangles; at least 300 and 300 needed)

    The knobs are keywords; their defaults are the module's constants:

    >>> RegistrationOptions().pair_max_distance == PAIR_MAX_DISTANCE
    True
    >>> register_scan(np.zeros((3, 3)), [[0, 1, 2]], None, None, pair_max_distanse=0.02)
    Traceback (most recent call last):
    ...
    TypeError: RegistrationOptions.__init__() got an unexpected keyword argument 'pair_max_distanse'
    """
    from dataclasses import replace

    opts = replace(options or DEFAULT_OPTIONS, **knobs)
    scan_v, scan_f = check_scan(vertices, faces, name)
    colors = _scan_colors(vertex_colors, len(scan_v), name)
    lm_scan, orientation = scan_landmarks(scan_v, scan_f, render, vertex_colors=colors, name=name,
                                          min_hits=opts.min_landmark_hits)
    s, rot, t, used, _ = similarity_to_template(lm_scan, template, name=name, options=opts)
    units, unit_scale = detect_units(s, opts.unit_tolerance)
    # scan -> template frame: rotation and translation of the similarity, the unit's scale
    # (the face keeps its own size; the PCA fit's size term absorbs the rest)
    lm_centre = (template.landmark_matrix @ template.mean)[used].mean(axis=0)
    scan_centre = lm_scan[used].mean(axis=0)
    to_tpl = np.eye(4)
    to_tpl[:3, :3] = rot.T / unit_scale
    to_tpl[:3, 3] = lm_centre - rot.T @ scan_centre / unit_scale
    sv = scan_v @ to_tpl[:3, :3].T + to_tpl[:3, 3]
    lm_target = np.where(used[:, None], lm_scan @ to_tpl[:3, :3].T + to_tpl[:3, 3], 0.0)
    lm_weight = np.where(used, template.landmark_weights, 0.0)
    surface = ScanSurface.of(sv, scan_f)
    v_reg, observed, surface, lm_target, realign = _fit(surface, lm_target, lm_weight, template, opts)
    to_tpl = realign @ to_tpl
    sv = surface.vertices
    dist, inside, extent, median = _accepted(sv, scan_v, v_reg, template, unit_scale, name, opts)
    lm_reg = template.landmark_matrix @ v_reg
    lm_err = np.linalg.norm(lm_reg - lm_target, axis=1)[used] * unit_scale
    order = np.argsort(lm_err)
    cw = np.cumsum(lm_weight[used][order])
    landmark_error = float(lm_err[order][np.searchsorted(cw, cw[-1] / 2.0)])
    reg_colors = None
    if colors is not None:
        reg_colors = transfer_colors(v_reg, sv, scan_f, colors)
    return Registration(vertices=v_reg, colors=reg_colors, units=units, scale=float(unit_scale),
                        orientation=orientation, to_template=to_tpl, scan_landmarks=lm_scan,
                        landmark_error=landmark_error, median_distance=median,
                        p95_distance=float(np.nanpercentile(dist, 95)), extent=extent,
                        coverage=float(inside.mean()), distances=dist, observed=observed,
                        unobserved_to_mean=distance_to_mean(v_reg, ~observed, template) * unit_scale)


def _scan_colors(vertex_colors, n: int, name: str):
    """A scan's vertex colours as (n, 3) uint8 (floats in [0, 1] scaled), or None."""
    if vertex_colors is None:
        return None
    colors = np.asarray(vertex_colors)
    if colors.shape[0] != n or colors.ndim != 2 or colors.shape[1] < 3:
        raise BadInput(f"{name}: vertex colours have shape {colors.shape}, expected ({n}, 3)")
    return colors[:, :3] if colors.dtype == np.uint8 else \
        np.clip(np.rint(colors[:, :3] * (255.0 if colors.dtype.kind == "f" else 1.0)), 0, 255).astype(np.uint8)


def _fit(surface: ScanSurface, lm_target, lm_weight, template: Template, opts: RegistrationOptions):
    """Steps 3-5: PCA fit, non-rigid ICP, the prior's posterior where the scan is silent.

    Returns (registered vertices, observed mask, the re-aligned surface and
    landmarks, the re-alignment (4, 4))."""
    # vector-sized BLAS calls: threads only add synchronisation (and spin badly
    # on shared cores: 10x slower measured), so the fit runs on one
    with threadpool_limits(1, user_api="blas"):
        v_pca, surface, lm_target, realign = fit_pca(surface, lm_target, lm_weight, template, options=opts)
        # where the scan is silent the fit extrapolates freely (a cut forehead rose into a cone):
        # there the face is the PCA prior's posterior mean given what the scan shows, both
        # before the non-rigid step (so the cone does not drag the fit) and after it
        seen = observed_vertices(v_pca, surface, template, max_distance=opts.observed_pca_distance,
                                 erode_distance=opts.observed_erode_distance, options=opts)
        v_start = _prior_where_silent(v_pca, seen, template, opts)
        v_fit = fit_nonrigid(v_start, surface, lm_target, lm_weight, template, options=opts)
        observed = observed_vertices(v_fit, surface, template, max_distance=opts.observed_max_distance,
                                     erode_distance=opts.observed_erode_distance, options=opts)
        v_reg = _prior_where_silent(v_fit, observed, template, opts)
    return v_reg, observed, surface, lm_target, realign


def _prior_where_silent(vertices, observed, template: Template, opts: RegistrationOptions):
    prior = posterior_mean(vertices, observed, template, noise=opts.posterior_noise,
                           rotation_sd=opts.posterior_rotation_sd, rounds=opts.posterior_rounds)
    return blend_unobserved(vertices, prior, observed, template, screening=opts.blend_screening)


def _accepted(sv, scan_v, v_reg, template: Template, unit_scale: float, name: str,
              opts: RegistrationOptions) -> tuple:
    """The scan's distances to the registered face (scan units; NaN outside the mask),
    refused when the fit covers too little of the scan or lies too far from it.

    Returns (distances, inside mask, the scan's extent, the median distance)."""
    dist_m, outside = surface_distances(sv, v_reg, template.faces)
    inside = ~outside
    if inside.sum() < MIN_SCAN_VERTICES // 2:
        raise BadInput(f"{name}: cannot be registered: the fitted face covers only "
                       f"{int(inside.sum())} of its {len(sv)} vertices")
    dist = np.where(inside, dist_m * unit_scale, np.nan)
    extent = float(np.linalg.norm(np.ptp(scan_v, axis=0)))
    median = float(np.nanmedian(dist))
    if median > opts.max_fit_distance * extent:
        raise BadInput(f"{name}: cannot be registered: the fitted face lies {median / extent:.1%} of "
                       f"the scan's size from it (at most {opts.max_fit_distance:.0%} allowed)")
    return dist, inside, extent, median


def synthetic_scan(vertices, faces, *, cut_fraction: float = 0.15, target_vertices: int = 10000,
                   scale: float = 1000.0) -> tuple:
    """A scan made from a face of the face set, for checking registration.

    The top ``cut_fraction`` of the face's height (the forehead) is cut off,
    the rest is remeshed (:func:`remesh`: another topology, about
    ``target_vertices``) and scaled by ``scale`` (1000: millimetres).
    :func:`cut_top` cuts by a fraction of the triangles instead.

    Parameters
    ----------
    vertices : (n, 3) float, faces : (f, 3) int, a face in metres

    Returns
    -------
    vertices : (m, 3) float64, faces : (t, 3) int64
    """
    from generators.faces.mask import clean_manifold

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    top = v[:, 1].max() - cut_fraction * np.ptp(v[:, 1])
    kept = clean_manifold(f[(v[f][:, :, 1] < top).all(axis=1)], len(v))
    used, local = np.unique(kept, return_inverse=True)
    out_v, out_f = remesh(v[used], local.reshape(-1, 3), target_vertices)
    return out_v * scale, out_f


TRUTH_ICP_ROUNDS = 5   # similarity ICP rounds of :func:`truth_errors` (from the vertex-wise Procrustes)


def truth_errors(vertices: np.ndarray, truth: np.ndarray, faces: np.ndarray, observed: np.ndarray,
                 mean: np.ndarray) -> dict:
    """How far a registered face lies from the face its scan was made from (same topology).

    Returns
    -------
    dict with
    ``whole_fraction``: median distance of the registered vertices to the true surface after a
    similarity ICP of the whole registered mesh onto it (started from the vertex-wise
    Procrustes), as a fraction of the truth's bounding-box diagonal;
    ``correspondence_fraction``: the same for the vertex-to-same-vertex distance after a
    similarity Procrustes (it also counts sliding along the surface);
    ``unobserved_mm`` / ``mean_face_unobserved_mm``: median vertex-to-same-vertex distance over
    the unobserved vertices of the registered face and of the mean face, each aligned
    (similarity) onto the truth by the observed vertices (NaN when everything is observed);
    ``height_ratio`` / ``width_ratio``: registered over true extent along y / x;
    ``observed_fraction``.
    """
    import trimesh

    v, t, m = (np.asarray(a, float) for a in (vertices, truth, mean))
    obs = np.asarray(observed, bool)
    extent = float(np.linalg.norm(np.ptp(t, axis=0)))
    s, rot, shift = umeyama(v, t)
    moved = s * v @ rot.T + shift
    out = {"correspondence_fraction": float(np.median(np.linalg.norm(moved - t, axis=1))) / extent}
    mesh = trimesh.Trimesh(t, np.asarray(faces, np.int64), process=False)
    for _ in range(TRUTH_ICP_ROUNDS):
        closest = closest_points(mesh, moved)[0]
        s, rot, shift = umeyama(moved, closest)
        moved = s * moved @ rot.T + shift
    out["whole_fraction"] = float(np.median(closest_points(mesh, moved)[1])) / extent
    for key, x in (("unobserved_mm", v), ("mean_face_unobserved_mm", m)):
        if obs.all() or not obs.any():
            out[key] = float("nan")
            continue
        s, rot, shift = umeyama(x[obs], t[obs])
        out[key] = 1000.0 * float(np.median(np.linalg.norm(s * x[~obs] @ rot.T + shift - t[~obs], axis=1)))
    out["height_ratio"] = float(np.ptp(v[:, 1]) / np.ptp(t[:, 1]))
    out["width_ratio"] = float(np.ptp(v[:, 0]) / np.ptp(t[:, 0]))
    out["observed_fraction"] = float(obs.mean())
    return out


def cut_top(vertices, faces, fraction: float) -> tuple:
    """The mesh without the top ``fraction`` of its triangles (by their centres' height, +y up):
    a scanner's field of view or a hairline cutting a scan above the brows.

    Returns (vertices, faces) of the kept part, unused vertices dropped.
    """
    from generators.faces.mask import clean_manifold

    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    height = v[f][:, :, 1].mean(axis=1)
    kept = clean_manifold(f[height < np.quantile(height, 1.0 - fraction)], len(v))
    used, local = np.unique(kept, return_inverse=True)
    return v[used], local.reshape(-1, 3).astype(np.int64)


def remesh(vertices, faces, target_vertices: int) -> tuple:
    """Another topology of the same surface: subdivided once (trimesh) and decimated
    (fast_simplification) to about ``target_vertices``; returns (vertices float64, faces int64)."""
    import fast_simplification
    import trimesh

    fine_v, fine_f = trimesh.remesh.subdivide(np.asarray(vertices, float), np.asarray(faces, np.int64))
    reduction = float(np.clip(1.0 - target_vertices / len(fine_v), 0.0, 0.99))
    out_v, out_f = fast_simplification.simplify(fine_v.astype(np.float32), fine_f.astype(np.int32), reduction)
    return out_v.astype(np.float64), out_f.astype(np.int64)


HEAD_NECK_DROP_DM = 0.6      # the head scan's neck reaches this far below anny's head skin (dm)
HEAD_NECK_HALF_WIDTH_DM = 0.6  # and no wider than this from the midline (no shoulders)


def _head_model(model):
    """anny's whole head (skin, ears, scalp and neck) with the face model's blend targets, as a
    :class:`generators.faces.face_model.FaceModel` whose template is the head's coarse vertices,
    the indices of the mask's coarse vertices in it and its triangles."""
    import dataclasses

    from generators.faces import anny_data, face_model as fm
    from generators.faces.mask import cut_facial_mask, split_quads

    cached = getattr(_head_model, "_cache", None)
    if cached is not None and cached[0] is model:
        return cached[1]
    base = anny_data.load_base_mesh()
    labels = anny_data.quad_labels(base)
    head_quads = base.quads[labels == anny_data.HEAD_LABEL]
    low = base.vertices[np.unique(head_quads), 1].min() - HEAD_NECK_DROP_DM
    body = base.quads[labels == anny_data.BODY_GROUP]
    neck = body[((base.vertices[body, 1] > low) & (np.abs(base.vertices[body, 0]) < HEAD_NECK_HALF_WIDTH_DM)
                 ).all(axis=1)]
    quads = np.concatenate([head_quads, neck])
    mask_ids = cut_facial_mask(base.vertices, head_quads).vertex_ids
    ids = np.unique(np.concatenate([quads.ravel(), mask_ids]))
    if not np.allclose(base.vertices[mask_ids], model.template):
        raise RuntimeError("the face model's mask is not anny's current head cut; rebuild the face model")
    n_base = len(base.vertices)
    mdir = anny_data.targets_dir() / "macrodetails"
    macro = []
    for name in model.macro_names:
        macro.append(anny_data.read_target(mdir / f"{name}.target.gz", n_base)[ids])
    neg, pos = [], []
    for mod in anny_data.modifier_catalog(fm.FACE_GROUPS):
        if mod.name.startswith(fm.EXCLUDED_MODIFIER_PREFIXES):
            continue
        for targets, out in ((mod.negative, neg), (mod.positive, pos)):
            total = np.zeros((len(ids), 3))
            for t in targets:
                total += anny_data.read_target(anny_data.target_path(mod.group, t), n_base)[ids]
            out.append(total)
    local = np.searchsorted(ids, quads)
    tris = split_quads(base.vertices[ids], local, np.ones(len(ids), bool))
    head = dataclasses.replace(model, template=base.vertices[ids], macro_targets=np.array(macro),
                               modifier_neg=np.array(neg), modifier_pos=np.array(pos))
    result = (head, np.searchsorted(ids, mask_ids), tris)
    _head_model._cache = (model, result)
    return result


def head_scan(identity, model, *, target_vertices: int = 20000) -> tuple:
    """A whole-head scan (skin, ears, scalp, neck) of a built-in identity, for checking registration.

    anny's head mesh with the identity's blend targets, placed the way the
    identity's facial mask is (the mask's rigid alignment), Loop-subdivided
    once as the mask is, then remeshed (:func:`remesh`) to about
    ``target_vertices``: its facial part is the identity's mask (up to the
    subdivision's border rule) in another topology and resolution.

    Returns
    -------
    vertices : (m, 3) float64 metres, faces : (t, 3) int64
    """
    from generators.alignment import fit_rigid
    from generators.faces import sampling
    from generators.faces.face_model import DM_TO_M
    from generators.faces.subdivision import subdivision_matrix

    head, mask_local, tris = _head_model(model)
    coarse = sampling.coarse_vertices(identity, head)
    placed = fit_rigid(coarse[mask_local], model.template).apply(coarse)
    subdivision, fine_faces = subdivision_matrix(tris, len(placed), 1)
    return remesh(DM_TO_M * (subdivision @ placed), fine_faces, target_vertices)
