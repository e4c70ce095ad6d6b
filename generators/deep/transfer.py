"""Between the face set's mesh and the mesh the networks work on.

On the built-in topology the networks run on the 1,951-vertex coarse mask and
the fine (7,664-vertex) mesh is its Loop subdivision, ``fine = S @ coarse``:
a fine mesh goes down by least squares (exact for every built-in face, which
lies in the range of S) and the network's displacement comes back up through
S, which is smooth (Loop limit-surface weights), so a user mesh in this
topology keeps its own fine detail.  Any other topology has no subdivision
structure and the networks run on its own vertices (identity transfer).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu


@dataclass
class Transfer:
    """Linear maps fine <-> work mesh.

    subdivision : (n, k) sparse matrix or None (identity)
    work_faces : (f, 3) int64, triangles of the work mesh
    """

    subdivision: sp.csr_matrix | None
    work_faces: np.ndarray

    def __post_init__(self):
        self._lu = None
        if self.subdivision is not None:
            S = sp.csc_matrix(self.subdivision)
            self._lu = splu(sp.csc_matrix(S.T @ S))

    @property
    def n_work(self) -> int:
        return int(self.subdivision.shape[1]) if self.subdivision is not None else int(self.work_faces.max() + 1)

    def down(self, fine: np.ndarray) -> np.ndarray:
        """(..., n, 3) fine vertices -> (..., k, 3) work vertices (least squares)."""
        if self.subdivision is None:
            return np.asarray(fine, np.float64)
        fine = np.asarray(fine, np.float64)
        lead = fine.shape[:-2]
        n = fine.shape[-2]
        flat = np.moveaxis(fine.reshape(-1, n, 3), 0, 1).reshape(n, -1)
        work = self._lu.solve(np.asarray(self.subdivision.T @ flat))
        return np.moveaxis(work.reshape(work.shape[0], -1, 3), 1, 0).reshape(*lead, work.shape[0], 3)

    def up(self, work: np.ndarray) -> np.ndarray:
        """(..., k, 3) work vertices (or displacements) -> (..., n, 3) fine."""
        if self.subdivision is None:
            return np.asarray(work, np.float64)
        work = np.asarray(work, np.float64)
        lead = work.shape[:-2]
        k = work.shape[-2]
        flat = np.moveaxis(work.reshape(-1, k, 3), 0, 1).reshape(k, -1)
        fine = np.asarray(self.subdivision @ flat)
        return np.moveaxis(fine.reshape(fine.shape[0], -1, 3), 1, 0).reshape(*lead, fine.shape[0], 3)

    def to_arrays(self) -> dict:
        out = {"work_faces": np.asarray(self.work_faces, np.int64)}
        if self.subdivision is not None:
            S = sp.coo_matrix(self.subdivision)
            out.update(S_row=S.row.astype(np.int64), S_col=S.col.astype(np.int64), S_val=S.data,
                       S_shape=np.asarray(S.shape, np.int64))
        return out

    @classmethod
    def from_arrays(cls, d) -> "Transfer":
        S = None
        if "S_row" in d:
            S = sp.csr_matrix((np.asarray(d["S_val"]), (np.asarray(d["S_row"]), np.asarray(d["S_col"]))),
                              shape=tuple(int(s) for s in np.asarray(d["S_shape"])))
        return cls(S, np.asarray(d["work_faces"], np.int64))


def transfer_for(faces: np.ndarray, n_vertices: int, topology_key: str) -> Transfer:
    """The subdivision transfer on the built-in topology, else the identity."""
    from generators.faces import load_face_model
    from generators.faces.faceset import topology_key as key_of

    model = load_face_model()
    if topology_key == key_of(model.faces, model.n_vertices):
        return Transfer(model.subdivision, np.asarray(model.coarse_faces, np.int64))
    return Transfer(None, np.asarray(faces, np.int64))
