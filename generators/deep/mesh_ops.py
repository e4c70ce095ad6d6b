"""Mesh operators of the deep method: SpiralNet++ spiral sequences and COMA-style
down/up-sampling matrices from quadric edge-collapse decimation.

A :class:`Hierarchy` holds, for each level of a mesh hierarchy, the spiral
index sequences, and between consecutive levels the down-sampling (selection of
the vertices the decimation kept, as in COMA) and up-sampling (barycentric
coordinates of every finer vertex in its closest coarser triangle).  Both are
stored as fixed-width index/weight arrays rather than sparse matrices so that
the networks can apply them with a gather, which differentiates twice (the R1
penalty needs it) and is deterministic on CPU.

A hierarchy depends only on the topology (and the reference shape it was
decimated on); it is computed once and cached in the cache directory, and a
trained model carries its own copy.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from caristudy_common.cache import atomic_savez, build_lock
from caristudy_common.paths import cache_dir

HIERARCHY_VERSION = "1"      # bump when the construction below changes
SPIRAL_LENGTH = 9            # SpiralNet++'s length for COMA-sized meshes: vertex + ~1.3 rings
DECIMATION_FACTOR = 4        # triangles divided by this at each level (COMA uses 4)
DECIMATION_LEVELS = 3        # 1,951 -> 491 -> 126 -> 34 vertices on the built-in coarse mask


@dataclass(frozen=True)
class Hierarchy:
    """A mesh hierarchy, finest level first.

    Attributes
    ----------
    sizes : tuple of int, vertex count of each level
    faces : list of (f_l, 3) int64, triangles of each level
    spirals : list of (n_l, L) int64, spiral sequence of each vertex (starts at the vertex)
    down : list of (n_{l+1},) int64, finer vertex kept as each coarser vertex
    up_index, up_weight : lists of (n_l, 3) int64 / float64, barycentric up-sampling
        from level l+1 to level l: fine[i] = sum_k w[i, k] * coarse[idx[i, k]]
    """

    sizes: tuple
    faces: list
    spirals: list
    down: list
    up_index: list
    up_weight: list

    @property
    def levels(self) -> int:
        return len(self.sizes)

    def down_matrix(self, level: int):
        """Sparse (n_{l+1}, n_l) down-sampling matrix D_l (one 1 per row)."""
        import scipy.sparse as sp

        idx = self.down[level]
        return sp.csr_matrix((np.ones(len(idx)), (np.arange(len(idx)), idx)),
                             shape=(self.sizes[level + 1], self.sizes[level]))

    def up_matrix(self, level: int):
        """Sparse (n_l, n_{l+1}) up-sampling matrix U_l (rows sum to 1)."""
        import scipy.sparse as sp

        idx, w = self.up_index[level], self.up_weight[level]
        rows = np.repeat(np.arange(len(idx)), idx.shape[1])
        return sp.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(self.sizes[level], self.sizes[level + 1]))

    def to_arrays(self) -> dict:
        """Flat dict of numpy arrays (for ``np.savez`` or a torch checkpoint)."""
        out = {"sizes": np.asarray(self.sizes, np.int64)}
        for l in range(self.levels):
            out[f"faces{l}"] = self.faces[l]
            out[f"spirals{l}"] = self.spirals[l]
        for l in range(self.levels - 1):
            out[f"down{l}"] = self.down[l]
            out[f"up_index{l}"] = self.up_index[l]
            out[f"up_weight{l}"] = self.up_weight[l]
        return out

    @classmethod
    def from_arrays(cls, d) -> "Hierarchy":
        sizes = tuple(int(s) for s in np.asarray(d["sizes"]))
        n = len(sizes)
        get = lambda k, dt: np.asarray(d[k], dtype=dt)  # noqa: E731
        return cls(sizes=sizes,
                   faces=[get(f"faces{l}", np.int64) for l in range(n)],
                   spirals=[get(f"spirals{l}", np.int64) for l in range(n)],
                   down=[get(f"down{l}", np.int64) for l in range(n - 1)],
                   up_index=[get(f"up_index{l}", np.int64) for l in range(n - 1)],
                   up_weight=[get(f"up_weight{l}", np.float64) for l in range(n - 1)])


def ordered_rings(faces: np.ndarray, n_vertices: int) -> list:
    """One-ring of every vertex in cyclic order around it (consistent winding).

    At a boundary vertex the ring starts at the neighbour where the fan opens,
    so that consecutive entries always share a triangle with the vertex.
    """
    succ = [dict() for _ in range(n_vertices)]
    for a, b, c in np.asarray(faces, dtype=np.int64).tolist():
        succ[a][b] = c
        succ[b][c] = a
        succ[c][a] = b
    rings = []
    for v in range(n_vertices):
        s = succ[v]
        targets = set(s.values())
        starts = sorted(p for p in s if p not in targets) + sorted(s)
        order, seen = [], set()
        for p in starts:
            while p not in seen:
                seen.add(p)
                order.append(p)
                if p not in s:
                    break
                p = s[p]
        rings.append(order)
    return rings


def spiral_sequences(faces: np.ndarray, vertices: np.ndarray, length: int = SPIRAL_LENGTH) -> np.ndarray:
    """SpiralNet++ spirals: each vertex, its one-ring in order, then the next rings.

    Follows Gong et al. (2019)'s reference construction: ring k+1 is walked
    vertex by vertex along ring k, each vertex's neighbours taken in cyclic
    order starting after the last ring.  A vertex whose rings run out before
    ``length`` (tiny or torn meshes) gets its nearest vertices instead.

    Returns
    -------
    (n, length) int64, row i starts with i.
    """
    n = len(vertices)
    rings = ordered_rings(faces, n)
    out = np.empty((n, length), dtype=np.int64)
    tree = None
    for v in range(n):
        spiral = [v]
        in_spiral = {v}
        last = [p for p in rings[v] if p not in in_spiral]
        while last and len(spiral) < length:
            spiral.extend(last)
            in_spiral.update(last)
            last = _next_ring(rings, last, in_spiral)
        if len(spiral) < length:
            if tree is None:
                from scipy.spatial import cKDTree

                tree = cKDTree(vertices)
            _, near = tree.query(vertices[v], k=min(length, n))
            near = [int(i) for i in np.atleast_1d(near) if i != v]
            spiral = ([v] + near + [v] * length)[:length]
        out[v] = spiral[:length]
    return out


def _next_ring(rings: list, last: list, taken: set) -> list:
    last_set = set(last)
    res, res_set = [], set()
    for u in last:
        nbrs = rings[u]
        # start after the first neighbour that lies on the previous ring, wrap around
        anchor = next((i for i, p in enumerate(nbrs) if p in last_set), -1)
        for p in nbrs[anchor + 1:] + nbrs[:anchor + 1]:
            if p not in taken and p not in last_set and p not in res_set:
                res.append(p)
                res_set.add(p)
    return res


def decimate(vertices: np.ndarray, faces: np.ndarray, factor: int = DECIMATION_FACTOR):
    """Quadric edge-collapse decimation keeping a subset of the vertices (COMA).

    Returns
    -------
    kept : (k,) int64, indices of the vertices the decimation kept
    coarse_faces : (f', 3) int64, triangles over ``kept`` (indices into it)
    """
    import fast_simplification

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    target = max(len(f) // factor, 4)
    points, _, collapses = fast_simplification.simplify(v, f, target_count=target, return_collapses=True)
    _, coarse_faces, mapping = fast_simplification.replay_simplification(v, f, collapses)
    n_coarse = int(mapping.max()) + 1
    removed = np.zeros(len(v), dtype=bool)
    removed[collapses[:, 1]] = True
    # each coarse vertex is represented by one original vertex merged into it:
    # the survivor of its collapses, else (isolated points merged by the
    # replay) the one closest to the decimated position
    penalty = np.linalg.norm(v - points[mapping], axis=1) + removed * 1e3
    order = np.lexsort((penalty, mapping))
    first = np.ones(len(order), dtype=bool)
    first[1:] = mapping[order][1:] != mapping[order][:-1]
    kept = order[first]
    if len(kept) != n_coarse or not np.array_equal(mapping[kept], np.arange(n_coarse)):
        raise RuntimeError("quadric decimation left coarse vertices without an original vertex")
    good = (coarse_faces[:, 0] != coarse_faces[:, 1]) & (coarse_faces[:, 1] != coarse_faces[:, 2]) \
        & (coarse_faces[:, 0] != coarse_faces[:, 2])
    return kept.astype(np.int64), np.asarray(coarse_faces[good], np.int64)


def barycentric_upsampling(fine: np.ndarray, coarse: np.ndarray, coarse_faces: np.ndarray):
    """Barycentric coordinates of each fine vertex in its closest coarse triangle."""
    import trimesh

    mesh = trimesh.Trimesh(coarse, coarse_faces, process=False)
    _, _, tri = trimesh.proximity.closest_point(mesh, fine)
    corners = coarse_faces[tri]
    closest = trimesh.triangles.closest_point(coarse[corners], fine)
    bary = trimesh.triangles.points_to_barycentric(coarse[corners], closest)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3), 0.0, None)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    return corners.astype(np.int64), bary


def build_hierarchy(vertices: np.ndarray, faces: np.ndarray, levels: int = DECIMATION_LEVELS,
                    factor: int = DECIMATION_FACTOR, length: int = SPIRAL_LENGTH) -> Hierarchy:
    """Decimate ``levels`` times and compute spirals and sampling at every level."""
    verts = [np.asarray(vertices, np.float64)]
    fcs = [np.asarray(faces, np.int64)]
    down, up_i, up_w = [], [], []
    for _ in range(levels):
        kept, cf = decimate(verts[-1], fcs[-1], factor)
        coarse = verts[-1][kept]
        idx, w = barycentric_upsampling(verts[-1], coarse, cf)
        # the kept vertices interpolate exactly (their own value)
        idx[kept] = np.arange(len(kept))[:, None]
        w[kept] = np.array([1.0, 0.0, 0.0])
        down.append(kept)
        up_i.append(idx)
        up_w.append(w)
        verts.append(coarse)
        fcs.append(cf)
    spirals = [spiral_sequences(f, v, length) for v, f in zip(verts, fcs)]
    return Hierarchy(tuple(len(v) for v in verts), fcs, spirals, down, up_i, up_w)


def cached_hierarchy(vertices: np.ndarray, faces: np.ndarray, topology_key: str,
                     levels: int = DECIMATION_LEVELS) -> Hierarchy:
    """:func:`build_hierarchy` computed once per topology, cached on disk."""
    key = hashlib.sha1(f"{topology_key}-{HIERARCHY_VERSION}-{levels}-{DECIMATION_FACTOR}-"
                       f"{SPIRAL_LENGTH}".encode()).hexdigest()[:16]
    path = Path(cache_dir("deep")) / f"hierarchy_{key}.npz"
    if path.exists():
        return Hierarchy.from_arrays(np.load(path))
    with build_lock(path):  # a second process missing it waits for this one's file
        if path.exists():
            return Hierarchy.from_arrays(np.load(path))
        h = build_hierarchy(vertices, faces, levels)
        atomic_savez(path, h.to_arrays(), compressed=True)
    return h


def uniform_laplacian(faces: np.ndarray, n_vertices: int) -> tuple:
    """Umbrella operator ``(L d)_i = d_i - mean_{j in N(i)} d_j`` as fixed-width gather arrays.

    Returns
    -------
    index : (n, max_degree) int64, neighbours of each vertex (padded with the vertex itself)
    weight : (n, max_degree) float64, 1 / degree for a neighbour, 0 for padding
    """
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(np.concatenate([e, e[:, ::-1]]), axis=1), axis=0)
    e = np.concatenate([e, e[:, ::-1]])
    order = np.lexsort((e[:, 1], e[:, 0]))
    e = e[order]
    deg = np.bincount(e[:, 0], minlength=n_vertices)
    width = max(int(deg.max()), 1)
    index = np.repeat(np.arange(n_vertices)[:, None], width, axis=1)
    weight = np.zeros((n_vertices, width))
    starts = np.concatenate([[0], np.cumsum(deg)[:-1]])
    slot = np.arange(len(e)) - starts[e[:, 0]]
    index[e[:, 0], slot] = e[:, 1]
    weight[e[:, 0], slot] = 1.0 / deg[e[:, 0]]
    return index, weight


FOLD_COS = 0.5               # fold term: a triangle whose normal turns by more than 60 degrees
                             # (cos < 0.5) from its input's pays; 1.2 % of the stand-in
                             # caricatures' triangles turn that much, most of them flipped
FOLD_EPS = 1e-3              # relative to the input triangle's doubled area: keeps the unit normal
                             # of a (nearly) collapsed output triangle finite


def fold_penalty(reference, deformed, faces, threshold: float = FOLD_COS):
    """Mean over triangles of ``relu(threshold - n_ref . n_def)`` per mesh (torch).

    Zero for a mesh whose triangles all turned by less than ``arccos(threshold)``
    (the reference itself scores 0), about ``1 + threshold`` for each fully
    flipped triangle.  Scale-free: only triangle orientations count.

    Parameters
    ----------
    reference, deformed : (b, k, 3) float tensors, the same meshes before and after
        (geometric coordinates, any uniform scale)
    faces : (f, 3) int64 tensor, triangles
    threshold : cosine below which a turned triangle is penalised

    Returns
    -------
    (b,) tensor, differentiable in ``deformed`` (and ``reference``).
    """
    import torch

    def cross(m):
        a, b, c = (m.index_select(1, faces[:, i]) for i in range(3))
        return torch.linalg.cross(b - a, c - a, dim=-1)

    c0, c1 = cross(reference), cross(deformed)
    a0 = c0.norm(dim=-1)
    n0 = c0 / a0.clamp_min(1e-30).unsqueeze(-1)
    cos = (n0 * c1).sum(-1) / (c1.pow(2).sum(-1) + (FOLD_EPS * a0).pow(2)).sqrt()
    return torch.relu(threshold - cos).mean(dim=-1)
