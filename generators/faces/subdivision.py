"""Loop subdivision as one sparse matrix (fine = S @ coarse).

Loop subdivision is linear in the vertex positions, so a single matrix maps
every identity of a face set to the same finer mesh, and per-vertex data
(region weights, blend targets) goes through the same matrix.  Vertex and face
order follow ``trimesh.remesh.subdivide_loop`` (even vertices first, then one
odd vertex per unique edge in trimesh's edge order), so the result equals
trimesh's wherever both use the same rule.  On the boundary we use the
textbook rule (a boundary vertex mixes with its two neighbours *along
boundary edges*); trimesh mixes with every boundary neighbour, which differs
where an interior edge joins two boundary vertices, and its rows then do not
sum to one.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from trimesh import grouping
from trimesh.geometry import faces_to_edges


def loop_subdivision_matrix(faces: np.ndarray, n_vertices: int):
    """One level of Loop subdivision.

    Parameters
    ----------
    faces : (f, 3) int
    n_vertices : int

    Returns
    -------
    S : (n_vertices + n_edges, n_vertices) scipy.sparse.csr_matrix, rows sum to 1
    fine_faces : (4 f, 3) int64
    
    Long because it is one sparse assembly: the odd (edge) and even (vertex)
    stencils of Loop's weights, interior and boundary, share the edge index
    arrays built at its start; split, each part would take half a dozen of them.
    """
    faces = np.asarray(faces, dtype=np.int64)
    edges, edges_face = faces_to_edges(faces, return_index=True)
    edges.sort(axis=1)
    unique, inverse = grouping.unique_rows(edges)
    edge_inter = np.sort(grouping.group_rows(edges, require_count=2), axis=1)
    edge_bound = grouping.group_rows(edges, require_count=1)
    if len(edge_inter) * 2 + len(edge_bound) != len(edges):
        raise ValueError("mesh is not manifold: an edge is shared by more than two triangles")

    bound_mask = np.zeros(len(edges), dtype=bool)
    bound_mask[edge_bound] = True
    bound_mask = bound_mask[unique]
    inter_mask = ~bound_mask
    edge_pair = np.zeros(len(edges), dtype=np.int64)
    edge_pair[edge_inter[:, 0]] = edge_inter[:, 1]
    edge_pair[edge_inter[:, 1]] = edge_inter[:, 0]
    face1 = edges_face[unique]
    face2 = edges_face[edge_pair[unique]]
    uedges = edges[unique]
    n_edges = len(uedges)

    rows, cols, vals = [], [], []

    def add(r, c, v):
        rows.append(np.asarray(r).ravel())
        cols.append(np.asarray(c).ravel())
        vals.append(np.broadcast_to(v, np.shape(r)).ravel().astype(float))

    # odd vertices: edge midpoints on the boundary, 3/8-3/8-1/8-1/8 inside
    odd_rows = n_vertices + np.arange(n_edges)
    b = np.flatnonzero(bound_mask)
    add(np.repeat(odd_rows[b], 2), uedges[b].ravel(), 0.5)
    i = np.flatnonzero(inter_mask)
    e = uedges[i]
    f0, f1 = faces[face1[i]], faces[face2[i]]
    v2 = f0[~(f0[:, :, None] == e[:, None, :]).any(-1)]
    v3 = f1[~(f1[:, :, None] == e[:, None, :]).any(-1)]
    add(np.repeat(odd_rows[i], 2), e.ravel(), 0.375)
    add(odd_rows[i], v2, 0.125)
    add(odd_rows[i], v3, 0.125)

    # even vertices
    adjacency = sp.coo_matrix((np.ones(2 * n_edges), (uedges.ravel(), uedges[:, ::-1].ravel())),
                              shape=(n_vertices, n_vertices)).tocsr()
    k = np.diff(adjacency.indptr)
    on_boundary = np.zeros(n_vertices, dtype=bool)
    on_boundary[uedges[b].ravel()] = True
    interior = np.flatnonzero(~on_boundary & (k > 0))
    beta = (40.0 - (2.0 * np.cos(2 * np.pi / k[interior]) + 3) ** 2) / (64 * k[interior])
    adj_i = adjacency[interior].tocoo()
    add(interior[adj_i.row], adj_i.col, beta[adj_i.row])
    add(interior, interior, 1 - k[interior] * beta)
    bverts = np.flatnonzero(on_boundary)
    add(bverts, bverts, 0.75)
    add(uedges[b][:, 0], uedges[b][:, 1], 0.125)
    add(uedges[b][:, 1], uedges[b][:, 0], 0.125)
    isolated = np.flatnonzero(k == 0)
    add(isolated, isolated, 1.0)

    S = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n_vertices + n_edges, n_vertices))
    S.sum_duplicates()
    odd_idx = inverse.reshape((-1, 3)) + n_vertices
    fine_faces = np.column_stack([
        faces[:, 0], odd_idx[:, 0], odd_idx[:, 2],
        odd_idx[:, 0], faces[:, 1], odd_idx[:, 1],
        odd_idx[:, 2], odd_idx[:, 1], faces[:, 2],
        odd_idx[:, 0], odd_idx[:, 1], odd_idx[:, 2],
    ]).reshape((-1, 3))
    return S, fine_faces.astype(np.int64)


def subdivision_matrix(faces: np.ndarray, n_vertices: int, levels: int = 1):
    """``levels`` Loop subdivisions composed into one matrix; see
    :func:`loop_subdivision_matrix`."""
    S = sp.identity(n_vertices, format="csr")
    for _ in range(levels):
        step, faces = loop_subdivision_matrix(faces, S.shape[0])
        S = (step @ S).tocsr()
    return S, faces
