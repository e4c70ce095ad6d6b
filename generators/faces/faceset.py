"""The ``FaceSet`` type: meshes of one topology with regions, fixed vertices
and population statistics.

A face set is what every generator works against: the triangles shared by all
its members, soft region weights (eyes, nose, mouth, rest; rows sum to 1 so
regional edits blend without seams), the indices of the fixed border vertices,
its members' vertices (the population the statistics come from) and,
optionally, a caricature set in the same topology.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from caristudy_common.cache import disk_cached_arrays
from caristudy_common.errors import BadInput
from caristudy_common.paths import cache_dir
from generators.faces.face_model import REGION_NAMES, boundary_vertices
from generators.faces.meshio import mesh_files, read_mesh

SIDECAR_NAME = "faceset.json"
DEGENERATE_AREA_RATIO = 1e-10   # triangle area / mean area below this is degenerate
PCA_VARIANCE_KEPT = 0.99999     # fraction of variance the stored components keep
REGION_RADIUS_FRACTION = 0.18   # region falloff radius, as a fraction of the face's diagonal


@dataclass(frozen=True)
class PopulationStats:
    """Statistics of a face population (vectors flatten (n, 3) to 3n, xyz per vertex).

    mean : (n, 3) float64
    std : (n, 3) float64, per-coordinate standard deviation (ddof = 1)
    components : (c, 3n) float64, orthonormal principal directions
    eigenvalues : (c,) float64, variances along them, decreasing
    n_samples : int
    """

    mean: np.ndarray
    std: np.ndarray
    components: np.ndarray
    eigenvalues: np.ndarray
    n_samples: int

    @classmethod
    def compute(cls, vertices: np.ndarray) -> "PopulationStats":
        x = np.asarray(vertices, dtype=np.float64).reshape(len(vertices), -1)
        if len(x) < 2:
            raise BadInput(f"population statistics need at least 2 faces, got {len(x)}")
        mean = x.mean(axis=0)
        centred = x - mean
        # SVD of the small side: (m, m) Gram matrix is cheaper than (3n, 3n)
        _, s, vt = np.linalg.svd(centred, full_matrices=False)
        eig = s**2 / (len(x) - 1)
        keep = int(np.searchsorted(np.cumsum(eig) / max(eig.sum(), 1e-300), PCA_VARIANCE_KEPT) + 1)
        keep = min(keep, int((eig > eig[0] * 1e-12).sum()) if eig[0] > 0 else 1)
        return cls(mean=mean.reshape(-1, 3), std=centred.std(axis=0, ddof=1).reshape(-1, 3),
                   components=vt[:keep], eigenvalues=eig[:keep], n_samples=len(x))

    def scores(self, vertices: np.ndarray) -> np.ndarray:
        """PCA scores (..., c) of vertices (..., n, 3)."""
        v = np.asarray(vertices, float)
        flat = v.reshape(*v.shape[:-2], -1) - self.mean.ravel()
        return flat @ self.components.T

    def mahalanobis(self, vertices: np.ndarray) -> np.ndarray:
        """Mahalanobis norm in PCA space (the face's distinctiveness)."""
        return np.sqrt(((self.scores(vertices) ** 2) / self.eigenvalues).sum(axis=-1))


@dataclass(frozen=True, eq=False)
class FaceSet:
    """Meshes of one topology.

    Attributes
    ----------
    vertices : (m, n, 3) float64, the members (the population)
    faces : (f, 3) int64, shared triangles
    regions : (n, 4) float64, weights of ``REGION_NAMES``, rows sum to 1
    border : (b,) int64, fixed vertex indices
    names : tuple of m str
    caricatures : FaceSet or None, a caricature set in the same topology
    description : str, where the set comes from
    uv : (n, 2) float64 or None, texture coordinates shared by every member (the
        built-in sets: MakeHuman's UV layout, see ``generators.faces.albedo``)
    """

    vertices: np.ndarray
    faces: np.ndarray
    regions: np.ndarray
    border: np.ndarray
    names: tuple = ()
    caricatures: "FaceSet | None" = None
    description: str = ""
    uv: np.ndarray | None = None
    _stats: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        m, n, _ = np.shape(self.vertices)
        if np.shape(self.regions) != (n, len(REGION_NAMES)):
            raise BadInput(f"region weights must have shape ({n}, {len(REGION_NAMES)}), "
                           f"got {np.shape(self.regions)}")
        if not np.allclose(np.sum(self.regions, axis=1), 1.0, atol=1e-6):
            raise BadInput("region weights must sum to 1 at every vertex")
        border = np.asarray(self.border)
        if border.size and (border.min() < 0 or border.max() >= n):
            raise BadInput(f"border indices must lie in [0, {n}), got {border.min()}..{border.max()}")
        if self.uv is not None and np.shape(self.uv) != (n, 2):
            raise BadInput(f"texture coordinates must have shape ({n}, 2), got {np.shape(self.uv)}")
        if not self.names:
            object.__setattr__(self, "names", tuple(f"face{i:04d}" for i in range(m)))
        if self.caricatures is not None:
            if not np.array_equal(self.caricatures.faces, self.faces):
                raise BadInput("the caricature set does not share the face set's triangles")

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[1]

    def __len__(self) -> int:
        return len(self.vertices)

    @cached_property
    def topology_key(self) -> str:
        """Hash of the triangles and vertex count (caches are keyed by topology)."""
        return topology_key(self.faces, self.n_vertices)

    @property
    def stats(self) -> PopulationStats:
        """PCA statistics of the members, computed once and cached on disk."""
        if "stats" not in self._stats:
            self._stats["stats"] = _cached_stats(self.vertices, self.faces)
        return self._stats["stats"]

    def region_mask(self, region: str, threshold: float = 0.5) -> np.ndarray:
        """(n,) bool: vertices where ``region``'s weight exceeds ``threshold``."""
        if region not in REGION_NAMES:
            raise BadInput(f"unknown region {region!r}; regions are {', '.join(REGION_NAMES)}")
        return self.regions[:, REGION_NAMES.index(region)] > threshold

    def check_vertices(self, vertices, what: str = "input mesh") -> np.ndarray:
        """Validate one mesh's vertices against this topology; returns them as float64."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != (self.n_vertices, 3):
            raise BadInput(f"{what} has {v.shape[0] if v.ndim == 2 else v.shape} vertices; "
                           f"this face set's topology has {self.n_vertices}")
        if not np.isfinite(v).all():
            raise BadInput(f"{what} has non-finite coordinates")
        return v

    def with_caricatures(self, caricatures: "FaceSet") -> "FaceSet":
        return FaceSet(self.vertices, self.faces, self.regions, self.border, self.names,
                       caricatures, self.description, self.uv)

    @classmethod
    def from_folder(cls, path, *, caricatures=None, description: str | None = None) -> "FaceSet":
        """Load every OBJ/PLY mesh of a folder (sorted by name) as one face set.

        Region weights and fixed vertices come from a ``faceset.json`` sidecar
        (``{"regions": [[eyes, nose, mouth, rest], ...], "border": [...]}``)
        when present; otherwise the border is the boundary loops and regions
        are derived from the eye and mouth openings (see
        :func:`regions_from_openings`).

        Raises
        ------
        BadInput naming the first offending file and its problem.
        """
        folder = Path(path)
        files = mesh_files(folder)
        first_v, faces = read_mesh(files[0])
        validate_mesh(first_v, faces, files[0])
        verts = [first_v]
        for f in files[1:]:
            v, fc = read_mesh(f)
            if len(v) != len(first_v):
                raise BadInput(f"{f}: has {len(v)} vertices, {files[0].name} has {len(first_v)} "
                               "(all meshes must share one topology)")
            if fc.shape != faces.shape or not np.array_equal(fc, faces):
                raise BadInput(f"{f}: its triangles differ from {files[0].name}'s "
                               "(all meshes must share one topology)")
            validate_mesh(v, fc, f)
            verts.append(v)
        vertices = np.stack(verts)
        sidecar = folder / SIDECAR_NAME
        if sidecar.exists():
            regions, border = read_sidecar(sidecar, len(first_v))
        else:
            border = boundary_vertices(faces)
            regions = regions_from_openings(vertices.mean(axis=0), faces, source=folder)
        car = cls.from_folder(caricatures) if isinstance(caricatures, (str, Path)) else caricatures
        if car is not None and (car.n_vertices != vertices.shape[1] or not np.array_equal(car.faces, faces)):
            raise BadInput(f"caricature folder {caricatures}: its meshes do not share the face "
                           f"set's topology ({car.n_vertices} vs {vertices.shape[1]} vertices)")
        return cls(vertices=vertices, faces=faces, regions=regions, border=border,
                   names=tuple(f.stem for f in files), caricatures=car,
                   description=description or f"user face set {folder}")


def topology_key(faces: np.ndarray, n_vertices: int) -> str:
    h = hashlib.sha1(np.ascontiguousarray(np.asarray(faces, np.int64)).tobytes())
    h.update(str(int(n_vertices)).encode())
    return h.hexdigest()[:16]


def validate_mesh(vertices: np.ndarray, faces: np.ndarray, name) -> None:
    """Raise BadInput naming ``name`` for NaN, bad indices, degenerate or non-manifold triangles."""
    if not np.isfinite(vertices).all():
        bad = int(np.flatnonzero(~np.isfinite(vertices).all(axis=1))[0])
        raise BadInput(f"{name}: vertex {bad} has a non-finite coordinate")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise BadInput(f"{name}: a triangle references a vertex that does not exist")
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    degenerate = repeated | (area <= DEGENERATE_AREA_RATIO * max(area.mean(), 1e-300))
    if degenerate.any():
        raise BadInput(f"{name}: triangle {int(np.flatnonzero(degenerate)[0])} is degenerate (zero area)")
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    if (counts > 2).any():
        a, b = uniq[counts > 2][0]
        raise BadInput(f"{name}: non-manifold edge ({a}, {b}) is shared by more than two triangles")


def read_sidecar(path: Path, n_vertices: int):
    try:
        data = json.loads(path.read_text())
        regions = np.asarray(data["regions"], dtype=float)
        border = np.asarray(data.get("border", []), dtype=np.int64)
    except (ValueError, KeyError, TypeError) as exc:
        raise BadInput(f"{path}: not a valid face-set sidecar ({exc})") from None
    if regions.shape != (n_vertices, len(REGION_NAMES)):
        raise BadInput(f"{path}: 'regions' must be {n_vertices} rows of "
                       f"[{', '.join(REGION_NAMES)}] weights, got shape {regions.shape}")
    if (regions < 0).any() or not np.all(regions.sum(axis=1) > 0):
        raise BadInput(f"{path}: region weights must be non-negative and not all zero")
    return regions / regions.sum(axis=1, keepdims=True), border


def boundary_loops(faces: np.ndarray) -> list:
    """Vertex index arrays of each boundary loop (unordered within a loop)."""
    import trimesh

    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return [np.asarray(c) for c in trimesh.graph.connected_components(uniq[counts == 1])]


def regions_from_openings(vertices: np.ndarray, faces: np.ndarray, source="mesh") -> np.ndarray:
    """Soft regions of a facial mask from its openings (+y up, facing +z).

    The largest boundary loop is the outer contour; of the inner loops the two
    highest are the eyes and the lowest the mouth.  The nose centre is the most
    forward vertex between the eyes and the mouth.  Each region's weight falls
    off smoothly (Gaussian) with the distance to its opening, rest = 1 - max.
    """
    loops = sorted(boundary_loops(faces), key=len, reverse=True)
    inner = loops[1:]
    if len(inner) < 3:
        raise BadInput(f"{source}: cannot find the eye and mouth openings (found {len(inner)} "
                       f"inner boundary loops, need 3); provide region weights in {SIDECAR_NAME}")
    inner = sorted(inner[:3], key=lambda l: vertices[l, 1].mean())
    mouth, eyes = inner[0], inner[1:]
    scale = np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)) * REGION_RADIUS_FRACTION
    eye_c = [vertices[e].mean(axis=0) for e in eyes]
    mouth_c = vertices[mouth].mean(axis=0)
    between = (vertices[:, 1] < min(c[1] for c in eye_c)) & (vertices[:, 1] > mouth_c[1])
    nose_c = vertices[np.argmax(np.where(between, vertices[:, 2], -np.inf))]

    def falloff(points):
        d = np.min([np.linalg.norm(vertices - p, axis=1) for p in points], axis=0)
        return np.exp(-(d / scale) ** 2)

    w = np.column_stack([falloff(eye_c), falloff([nose_c]), falloff([mouth_c])])
    w = np.column_stack([w, 1.0 - w.max(axis=1)])
    return w / w.sum(axis=1, keepdims=True)


def _cached_stats(vertices: np.ndarray, faces: np.ndarray) -> PopulationStats:
    h = hashlib.sha1(np.ascontiguousarray(vertices).tobytes())
    h.update(np.ascontiguousarray(faces).tobytes())
    path = cache_dir("stats") / f"{h.hexdigest()[:20]}.npz"

    def build():
        stats = PopulationStats.compute(vertices)
        return dict(mean=stats.mean, std=stats.std, components=stats.components,
                    eigenvalues=stats.eigenvalues, n_samples=stats.n_samples)

    d = disk_cached_arrays(path, build)
    return PopulationStats(d["mean"], d["std"], d["components"], d["eigenvalues"], int(d["n_samples"]))
