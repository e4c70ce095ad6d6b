"""Cut the facial mask out of anny's head (pure functions on arrays).

The mask is the skin in front of the ears and above the jaw line, without the
eye and mouth cavities (they are other UV labels, so the head part already has
holes there).  Quads on the cut are split along the diagonal that isolates
their one outside corner, which turns the quad staircase into a smooth
contour; the result is cleaned until it is one manifold component.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

# The cut, in anny's decimetres (+z forward, +y up); measured on the base mesh.
EAR_PLANE_Z = 0.85       # keep vertices in front of the ears
JAW_CHIN_Y = 6.25        # height of the jaw line under the chin tip...
JAW_CHIN_Z = 1.45        # ... at the chin tip's depth
JAW_SLOPE = 0.6          # the jaw line rises this much per unit backwards
FOREHEAD_TOP_Y = 8.3     # hairline


@dataclass(frozen=True)
class MaskCut:
    """The mask as a sub-mesh of the base mesh.

    vertex_ids : (k,) int64, base-mesh indices of the mask vertices
    faces : (f, 3) int64, triangles indexing ``vertex_ids``
    """

    vertex_ids: np.ndarray
    faces: np.ndarray


def inside_cut(points: np.ndarray) -> np.ndarray:
    """(n, 3) points -> (n,) bool: in front of the ears, above the jaw, below the hairline."""
    jaw = JAW_CHIN_Y + JAW_SLOPE * np.clip(JAW_CHIN_Z - points[:, 2], 0.0, None)
    return (points[:, 2] > EAR_PLANE_Z) & (points[:, 1] > jaw) & (points[:, 1] < FOREHEAD_TOP_Y)


def split_quads(vertices: np.ndarray, quads: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Triangulate quads, keeping the triangles whose corners are all inside.

    A quad with exactly one outside corner is split along the diagonal that
    cuts that corner off; full quads are split along their shorter diagonal.
    """
    q_in = inside[quads]
    n_in = q_in.sum(axis=1)
    d02 = np.linalg.norm(vertices[quads[:, 0]] - vertices[quads[:, 2]], axis=1)
    d13 = np.linalg.norm(vertices[quads[:, 1]] - vertices[quads[:, 3]], axis=1)
    tris = []
    full = quads[n_in == 4]
    use02 = (d02 <= d13)[n_in == 4]
    tris.append(np.where(use02[:, None], full[:, [0, 1, 2]], full[:, [0, 1, 3]]))
    tris.append(np.where(use02[:, None], full[:, [0, 2, 3]], full[:, [1, 2, 3]]))
    three = quads[n_in == 3]
    out_corner = np.argmin(q_in[n_in == 3], axis=1)
    # the kept triangle is the quad minus its outside corner, in winding order
    order = (out_corner[:, None] + np.arange(1, 4)[None, :]) % 4
    tris.append(np.take_along_axis(three, order, axis=1))
    return np.concatenate(tris).astype(np.int64)


def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    return uniq[counts == 1]


def clean_manifold(faces: np.ndarray, n_vertices: int, max_iter: int = 50) -> np.ndarray:
    """Drop spikes and bow-ties until every boundary vertex has two boundary
    edges, no triangle has three boundary vertices on a boundary edge pair,
    and only the largest face-connected component is left."""
    faces = np.asarray(faces)
    for _ in range(max_iter):
        edges = np.sort(np.stack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], 1), axis=2)
        flat = edges.reshape(-1, 2)
        uniq, inverse, counts = np.unique(flat, axis=0, return_inverse=True, return_counts=True)
        is_boundary = (counts == 1)[inverse.ravel()].reshape(-1, 3)
        b_edges = uniq[counts == 1]
        b_count = np.bincount(b_edges.ravel(), minlength=n_vertices)
        spikes = is_boundary.sum(axis=1) >= 2
        bowtie_vertex = b_count > 2
        bowtie = bowtie_vertex[faces].any(axis=1) & is_boundary.any(axis=1)
        drop = spikes | bowtie
        if not drop.any():
            break
        faces = faces[~drop]
    return _largest_component(faces, n_vertices)


def _largest_component(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    from scipy.sparse.csgraph import connected_components

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices,) * 2)
    _, labels = connected_components(graph, directed=False)
    face_label = labels[faces[:, 0]]
    biggest = np.bincount(face_label).argmax()
    return faces[face_label == biggest]


def cut_facial_mask(vertices: np.ndarray, head_quads: np.ndarray) -> MaskCut:
    """Cut the mask from the head's quads.

    Parameters
    ----------
    vertices : (n, 3) float, base-mesh vertices (decimetres)
    head_quads : (q, 4) int, quads of the 'head' UV label
    """
    inside = inside_cut(vertices)
    tris = clean_manifold(split_quads(vertices, head_quads, inside), len(vertices))
    vertex_ids, local = np.unique(tris, return_inverse=True)
    return MaskCut(vertex_ids=vertex_ids.astype(np.int64), faces=local.reshape(-1, 3).astype(np.int64))
