"""Sixteen muscle-based regions of the facial mask, as smooth weights.

Obaid et al. (2009, 2010, Fig. 4) divide the face into 16 regions that follow
the facial muscles, so that each region moves as one rubber sheet.  Here each
region is a set of seed points placed in the normalised face frame (relative
to the eyes and the mouth, :mod:`generators.expressions.frame`); a vertex
belongs to the region of its geodesically nearest seed (distances along the
mesh, so the upper and the lower lip, which touch across the mouth slit, stay
apart), and the hard cells are softened into weights

    w_r(v) = exp(-(d_r(v) / sigma)^2) / sum_q exp(-(d_q(v) / sigma)^2),

with d_r(v) the geodesic distance from v to region r's cell (0 inside it).
Weights are 1 deep inside a region, fall smoothly to 1/2 on its border and
sum to 1 everywhere, so the blended transformation has no seams.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from generators.expressions.frame import Openings, face_frame

# Region names, paired left (+x, the character's left) / right where sided.
REGION_NAMES = (
    "forehead_left", "forehead_right", "brow_left", "brow_right", "eye_left", "eye_right",
    "cheek_left", "cheek_right", "nose", "mouth_corner_left", "mouth_corner_right",
    "upper_lip", "lower_lip", "chin", "jaw_left", "jaw_right",
)
BLEND_SIGMA = 0.15   # softening width in face-frame units (1 unit ~ 4 cm, so ~6 mm)

# Seeds of each region's left instance in face-frame (x, y) units (x >= 0);
# right instances mirror them.  Measured on the built-in mask: eye centres
# at (+-0.79, 0.54), mouth corners near (+-0.61, -1.07), nose tip (0, -0.37),
# chin bottom y ~ -1.9, hairline y ~ 3.
_SEEDS_LEFT = {
    "forehead": [(0.2, 2.3), (0.6, 2.25), (1.0, 2.0), (1.35, 1.7)],
    "brow": [(0.2, 1.0), (0.55, 1.1), (0.95, 1.1), (1.3, 0.9)],
    "eye": [(0.79, 0.72), (0.79, 0.36), (0.5, 0.54), (1.08, 0.54)],
    "cheek": [(1.0, -0.15), (1.4, 0.1), (0.95, -0.5), (1.5, -0.35), (1.25, 0.25)],
    "mouth_corner": [(0.62, -1.07), (0.72, -1.08)],
    "jaw": [(1.05, -1.45), (1.35, -1.15), (1.6, -0.8), (0.8, -1.8)],
}
_SEEDS_CENTRE = {
    "nose": [(0.0, 0.55), (0.0, 0.2), (0.0, -0.3), (0.32, -0.5), (-0.32, -0.5), (0.0, -0.62)],
    "upper_lip": [(0.0, -0.9), (0.3, -0.92), (-0.3, -0.92)],
    "lower_lip": [(0.0, -1.3), (0.3, -1.26), (-0.3, -1.26)],
    "chin": [(0.0, -1.75), (0.35, -1.7), (-0.35, -1.7)],
}


def region_seeds() -> dict:
    """Region name -> (m, 2) seed points in face-frame (x, y) units."""
    seeds = {}
    for name in REGION_NAMES:
        for base, pts in _SEEDS_LEFT.items():
            if name == f"{base}_left":
                seeds[name] = np.array(pts, float)
            elif name == f"{base}_right":
                seeds[name] = np.array(pts, float) * [-1.0, 1.0]
        if name in _SEEDS_CENTRE:
            seeds[name] = np.array(_SEEDS_CENTRE[name], float)
    return seeds


def edge_graph(u: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric sparse graph of the mesh edges weighted by their length."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges = np.unique(edges, axis=0)
    length = np.linalg.norm(u[edges[:, 0]] - u[edges[:, 1]], axis=1)
    n = len(u)
    g = sp.coo_matrix((np.r_[length, length], (np.r_[edges[:, 0], edges[:, 1]],
                                               np.r_[edges[:, 1], edges[:, 0]])), shape=(n, n))
    return g.tocsr()


def snap_seeds(u: np.ndarray, seeds_xy: np.ndarray, front: np.ndarray) -> np.ndarray:
    """Vertex nearest to each (x, y) seed among the front-facing vertices."""
    cand = np.flatnonzero(front)
    d = np.linalg.norm(u[cand, None, :2] - seeds_xy[None], axis=2)
    return cand[np.argmin(d, axis=0)]


def region_labels(reference: np.ndarray, faces: np.ndarray, openings: Openings):
    """Hard region labels (geodesic Voronoi of the seeds) and the graph used.

    Returns
    -------
    labels : (n,) int, index into REGION_NAMES
    graph : sparse edge-length graph in face-frame units
    """
    u = face_frame(reference, openings).to_frame(reference)
    faces = np.asarray(faces)
    tri = u[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(u)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    front = vn[:, 2] > 0.2 * np.linalg.norm(vn, axis=1)
    graph = edge_graph(u, faces)
    seeds = region_seeds()
    dist = np.empty((len(REGION_NAMES), len(u)))
    for r, name in enumerate(REGION_NAMES):
        idx = snap_seeds(u, seeds[name], front)
        if name.startswith("eye_"):
            # the whole eye opening seeds the eyelids
            loop = openings.eye_left if name == "eye_left" else openings.eye_right
            idx = np.r_[idx, loop]
        dist[r] = dijkstra(graph, directed=False, indices=np.unique(idx), min_only=True)
    return np.argmin(dist, axis=0), graph


def soft_weights(labels: np.ndarray, graph: sp.csr_matrix, sigma: float = BLEND_SIGMA) -> np.ndarray:
    """(n, R) smooth weights from hard labels (see the module docstring)."""
    n_regions = len(REGION_NAMES)
    d = np.empty((len(labels), n_regions))
    for r in range(n_regions):
        cell = np.flatnonzero(labels == r)
        d[:, r] = dijkstra(graph, directed=False, indices=cell, min_only=True) if len(cell) else np.inf
    w = np.exp(-(d / sigma) ** 2)
    return w / w.sum(axis=1, keepdims=True)


def region_weights(reference: np.ndarray, faces: np.ndarray, openings: Openings,
                   sigma: float = BLEND_SIGMA) -> tuple:
    """Hard labels (n,) and soft weights (n, 16) of a mask topology, from a reference shape."""
    labels, graph = region_labels(reference, faces, openings)
    return labels, soft_weights(labels, graph, sigma)
