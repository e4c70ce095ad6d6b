"""Which point of the face set's surface each MediaPipe landmark sits on.

Found once, by running the landmark detector on renders of the population's
mean face from several views (yaw x pitch), casting each detected landmark's
pixel ray through the render's camera onto the mesh, and combining the hits
of all views.  The renders come from the caller (a :data:`RenderViews`
callable; ``stimuli.landmark_views.render_landmark_views`` is the one the
command line passes): the generators render nothing.  MediaPipe's landmarks
come in left/right mirror pairs (found here by matching the detector's
landmarks on the frontal render to their reflections), so each pair is made
exactly mirror-symmetric.  A landmark whose hits wander between views (the
face contour slides along the silhouette as the head turns) gets a small
weight.

The result for the built-in face set is stored as data
(``data/mediapipe_landmarks.npz``) so fitting needs neither the renderer nor
the detector's renders; another topology gets its own, cached in the cache
directory on first use (that needs ``render_views``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from caristudy_common.cache import LRUCache, atomic_savez, build_lock
from caristudy_common.errors import BadInput
from caristudy_common.paths import cache_dir
from generators.camera import Camera
from generators.photo.landmarks import N_LANDMARKS

# ``render_views(vertices (n, 3), faces (f, 3), views [(yaw_deg, pitch_deg)], size)`` ->
# one ``(image (size, size, 3) uint8, camera, background sRGB floats)`` per view: the
# mesh rendered without cartoonization, all views framed alike, and the pinhole
# camera that maps the *given* vertices to that image's pixels.
RenderViews = Callable[[np.ndarray, np.ndarray, Sequence[tuple], int], list]

DATA_FILE = Path(__file__).parent / "data" / "mediapipe_landmarks.npz"
FORMAT_VERSION = 1
RENDER_SIZE = 512
VIEW_YAWS_DEG = (-30.0, -15.0, 0.0, 15.0, 30.0)
VIEW_PITCHES_DEG = (-10.0, 0.0, 10.0)
MIN_HITS = 3                 # landmarks seen on fewer views get no weight
SPREAD_REF_M = 0.002         # hits wandering this much between views halve a landmark's weight
HOLE_RGB = (60, 45, 40)      # eye openings are painted dark so the renders look like faces
SILHOUETTE_MIN_IOU = 0.97    # the back-projection camera must reproduce the render
# MediaPipe's inner lip contour (upper and lower, corners shared): the mask's
# mouth is a closed slit, so on an open or smiling mouth these points are not
# on it; they get INNER_LIP_WEIGHT.
INNER_LIPS = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308,
              95, 88, 178, 87, 14, 317, 402, 318, 324)
INNER_LIP_WEIGHT = 0.1


@dataclass(frozen=True)
class Correspondence:
    """Landmark -> surface point of one topology.

    triangles : (468,) int64, triangle each landmark lies on
    barycentric : (468, 3) float64, its barycentric coordinates
    weights : (468,) float64 in [0, 1], reliability in fitting (0 = unused)
    mirror : (468,) int64, the landmark's left/right partner (itself on the midline)
    spread : (468,) float64, median distance (m) of the views' hits from their median
    n_vertices : int; topology_key : str
    """

    triangles: np.ndarray
    barycentric: np.ndarray
    weights: np.ndarray
    mirror: np.ndarray
    spread: np.ndarray
    n_vertices: int
    topology_key: str

    def points(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Landmark positions (..., 468, 3) on meshes (..., n, 3) of this topology."""
        tri = np.asarray(vertices)[..., faces[self.triangles], :]  # (..., 468, 3, 3)
        return np.einsum("...lkd,lk->...ld", tri, self.barycentric)

    def vertex_weights(self, faces: np.ndarray):
        """Sparse (468, n) matrix: landmark = matrix @ vertices."""
        import scipy.sparse as sp

        rows = np.repeat(np.arange(N_LANDMARKS), 3)
        cols = faces[self.triangles].ravel()
        return sp.csr_matrix((self.barycentric.ravel(), (rows, cols)), shape=(N_LANDMARKS, self.n_vertices))

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_savez(path, dict(version=FORMAT_VERSION, triangles=self.triangles,
                                barycentric=self.barycentric, weights=self.weights, mirror=self.mirror,
                                spread=self.spread, n_vertices=self.n_vertices,
                                topology_key=self.topology_key), compressed=True)
        return path

    @classmethod
    def load(cls, path) -> "Correspondence":
        d = np.load(path)
        if int(d["version"]) != FORMAT_VERSION:
            raise BadInput(f"{path}: landmark correspondence format {int(d['version'])}, "
                           f"expected {FORMAT_VERSION}")
        return cls(triangles=d["triangles"], barycentric=d["barycentric"], weights=d["weights"],
                   mirror=d["mirror"], spread=d["spread"], n_vertices=int(d["n_vertices"]),
                   topology_key=str(d["topology_key"]))


_LOADED = LRUCache(4)   # topology key -> Correspondence


def load_correspondence(face_set=None, *, render_views: RenderViews | None = None) -> Correspondence:
    """The stored correspondence of a face set (default: the built-in one).

    A face set of another topology gets one built from renders of its mean
    face (needs MediaPipe and ``render_views``, see :data:`RenderViews`) and
    cached in the cache directory.
    """
    if face_set is None:
        from generators.faces import default_face_set

        face_set = default_face_set()
    key = face_set.topology_key
    return _LOADED.get_or_build(key, lambda: _load_for(key, face_set, render_views))


def _load_for(key: str, face_set, render_views) -> Correspondence:
    for path in (DATA_FILE, cache_dir("photo") / f"landmarks_{key}.npz"):
        if path.exists():
            corr = Correspondence.load(path)
            if corr.topology_key == key:
                return corr
    if render_views is None:
        raise BadInput(f"the face set's topology ({key}) has no landmark correspondence yet; it is built "
                       "once from renders of its mean face: pass render_views "
                       "(stimuli.landmark_views.render_landmark_views; the command line does)")
    path = cache_dir("photo") / f"landmarks_{key}.npz"
    with build_lock(path):  # a second process missing it waits for this one's file
        if path.exists():
            return Correspondence.load(path)
        corr = build_correspondence(face_set.stats.mean, face_set.faces, render_views, topology_key=key)
        corr.save(path)
    return corr


def vertex_mirror(vertices: np.ndarray) -> np.ndarray:
    """(n,) index of each vertex's mirror image (x -> -x) on a symmetric face."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, float)
    centre = np.median(v[:, 0])
    _, idx = cKDTree(v).query(np.column_stack([2 * centre - v[:, 0], v[:, 1], v[:, 2]]))
    return idx.astype(np.int64)


def build_correspondence(mean: np.ndarray, faces: np.ndarray, render_views: RenderViews, *,
                         topology_key: str | None = None, progress: bool = False) -> Correspondence:
    """Find the landmark correspondence from renders of ``mean`` (a face facing +z, +y up).

    ``render_views`` renders the views (:data:`RenderViews`), e.g.
    ``stimuli.landmark_views.render_landmark_views``.

    Raises
    ------
    RuntimeError if a view's camera does not match its render (their
    silhouettes differ), or if too few views show a face.
    """
    from tqdm import tqdm

    from generators.faces.faceset import topology_key as topo_key
    from generators.photo.landmarks import _detector

    mean = np.asarray(mean, float)
    faces = np.asarray(faces, np.int64)
    detector = _detector()
    hits = [[] for _ in range(N_LANDMARKS)]
    frontal = None
    views = [(y, p) for y in VIEW_YAWS_DEG for p in VIEW_PITCHES_DEG]
    rendered = render_views(mean, faces, views, RENDER_SIZE)
    for (yaw, pitch), (image, camera, background) in tqdm(list(zip(views, rendered)), desc="landmark views",
                                                         disable=not progress, leave=False):
        found = _view_hits(detector, image, camera, background, mean, faces)
        if found is None:
            continue
        lm3, ray_idx, points = found
        if yaw == 0 and pitch == 0:
            frontal = lm3
        for k, point in zip(ray_idx, points):
            hits[k].append(point)
    n_hits = np.array([len(h) for h in hits])
    if (n_hits >= MIN_HITS).sum() < N_LANDMARKS // 2:
        raise RuntimeError(f"the landmark detector found the rendered mean face on too few views "
                           f"({int(n_hits.max(initial=0))} of {len(views)})")
    if frontal is None:
        raise RuntimeError("the landmark detector did not find the frontal render of the mean face")
    x0 = float(np.median(mean[:, 0]))
    mirror = landmark_mirror_pairs(frontal)
    points, spread = _median_hits(hits, mirror, x0)
    usable = (n_hits >= MIN_HITS) & (n_hits[mirror] >= MIN_HITS)
    tri, bary = _surface_points(mean, faces, _symmetrised(points, mirror, x0))
    weights = np.where(usable, 1.0 / (1.0 + (spread / SPREAD_REF_M) ** 2), 0.0)
    weights[list(INNER_LIPS)] *= INNER_LIP_WEIGHT
    return Correspondence(triangles=tri.astype(np.int64), barycentric=bary, weights=weights,
                          mirror=mirror, spread=spread, n_vertices=len(mean),
                          topology_key=topology_key or topo_key(faces, len(mean)))


_REFLECT = np.array([-1.0, 1.0, 1.0])   # x -> -x about the midline


def _reflected(points: np.ndarray, x0: float) -> np.ndarray:
    """(..., 3) the points (..., 3) reflected about the plane x = x0."""
    return (points - [x0, 0, 0]) * _REFLECT + [x0, 0, 0]


def _view_hits(detector, image: np.ndarray, camera: Camera, background, mean: np.ndarray, faces: np.ndarray):
    """Where the landmarks the detector finds on one render hit the mesh ``mean`` (n, 3) / ``faces``
    (f, 3): (landmarks (468, 3) as detected, landmark index (h,) of each hit, hits (h, 3) in the
    mesh's frame), or None when it finds no face.  The render's eye and mouth openings are painted
    first (:func:`paint_holes`) and its ``camera`` is checked against it (:func:`check_camera`).

    image : (size, size, 3) uint8, changed in place; background : the render's sRGB floats
    """
    import trimesh

    from generators.photo.landmarks import quiet_native_stderr

    foreground = paint_holes(image, background)
    check_camera(camera, mean, faces, foreground)
    with detector.lock, quiet_native_stderr():
        result = detector.mesh.process(image)
    if not result.multi_face_landmarks:
        return None
    lm3 = np.array([[q.x, q.y, q.z] for q in result.multi_face_landmarks[0].landmark[:N_LANDMARKS]])
    height, width = image.shape[:2]
    origins, directions = camera.rays(lm3[:, :2] * [width, height])
    mesh = trimesh.Trimesh(camera.camera_space(mean), faces, process=False)
    loc, ray_idx, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
    return lm3, ray_idx, (loc - camera.translation) @ camera.rotation + camera.centre


def _median_hits(hits: list, mirror: np.ndarray, x0: float) -> tuple:
    """((468, 3) each landmark's median hit, (468,) the hits' median distance from it): a
    landmark's hits (a list of (3,) points per landmark) and its partner's (``mirror``, (468,))
    reflected about x = x0 describe one point; a landmark with none keeps zeros."""
    spread = np.zeros(N_LANDMARKS)
    points = np.zeros((N_LANDMARKS, 3))
    for i in range(N_LANDMARKS):
        own = np.asarray(hits[i]).reshape(-1, 3)
        partner = np.asarray(hits[mirror[i]]).reshape(-1, 3)
        pts = np.concatenate([own, _reflected(partner, x0)])
        if not len(pts):
            continue
        points[i] = np.median(pts, axis=0)
        spread[i] = np.median(np.linalg.norm(pts - points[i], axis=1))
    return points, spread


def _symmetrised(points: np.ndarray, mirror: np.ndarray, x0: float) -> np.ndarray:
    """(468, 3) the points (468, 3) made exactly symmetric: partners (``mirror``) are reflections of
    each other about x = x0, midline points lie on it."""
    sym = (points + _reflected(points[mirror], x0)) / 2.0
    sym[mirror == np.arange(N_LANDMARKS), 0] = x0
    return sym


def _surface_points(mean: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple:
    """((p,) triangle, (p, 3) barycentric coordinates) of the mesh's (``mean`` (n, 3), ``faces``
    (f, 3)) closest point to each of the points (p, 3)."""
    import trimesh

    mesh = trimesh.Trimesh(mean, faces, process=False)
    closest, _, tri = trimesh.proximity.closest_point(mesh, points)
    bary = trimesh.triangles.points_to_barycentric(mean[faces[tri]], closest)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    return tri, bary


def paint_holes(image: np.ndarray, background) -> np.ndarray:
    """Paint background seen through the eye and mouth openings of a render dark
    (in place, so that the detector sees a face); returns the face mask.

    image : (h, w, 3) uint8; background : sRGB floats of the render's background
    """
    from scipy import ndimage

    bg = np.all(np.abs(image.astype(int) - np.rint(np.asarray(background) * 255)) <= 2, axis=2)
    labels, _ = ndimage.label(bg)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, edge[edge > 0])
    image[bg & ~outside] = HOLE_RGB
    return ~outside


def check_camera(camera: Camera, vertices, faces, foreground) -> None:
    """The mesh projected with ``camera`` must cover what the renderer drew (``foreground``, (h, w) bool)."""
    from PIL import Image, ImageDraw

    height, width = foreground.shape
    px = camera.project(vertices)
    mask = Image.new("1", (width, height), 0)
    draw = ImageDraw.Draw(mask)
    for tri in px[faces]:
        draw.polygon([tuple(p) for p in tri], fill=1)
    ours = np.asarray(mask, bool)
    iou = (ours & foreground).sum() / max((ours | foreground).sum(), 1)
    if iou < SILHOUETTE_MIN_IOU:
        raise RuntimeError(f"the renderer's camera no longer matches the back-projection "
                           f"(silhouette IoU {iou:.3f} < {SILHOUETTE_MIN_IOU})")


def landmark_mirror_pairs(frontal: np.ndarray) -> np.ndarray:
    """Left/right partner of each landmark, from the detector's own output on a frontal symmetric face.

    The detector's 3D landmarks (x, y, z) of a symmetric face seen head-on are
    matched to their reflections about the face's midline (an assignment
    problem); pairs that are not mutual are treated as midline points.
    """
    from scipy.optimize import linear_sum_assignment

    p = np.asarray(frontal, float)
    x0 = np.median(p[:, 0])
    reflected = p * [-1.0, 1.0, 1.0] + [2.0 * x0, 0.0, 0.0]
    cost = np.linalg.norm(p[:, None, :] - reflected[None, :, :], axis=2)
    _, partner = linear_sum_assignment(cost)
    partner = np.where(partner[partner] == np.arange(len(p)), partner, np.arange(len(p)))
    return partner.astype(np.int64)
