"""The proportion exaggeration module of the paper's rule-based method (sec. 3.4):
a kNN regressor from the input face into the caricature set.

Faces and caricatures are standardized with the face population's mean and
per-coordinate standard deviation, ``(x - mean) / sd``.  For each region r
(and the full face, w = 1) the k caricatures nearest to the input in cosine
distance between the region-weighted vectors ``w_r * x_std`` are found; their
weighted average ``delta_r`` (inverse-distance "barycentric" weights summing
to 1, scikit-learn's ``weights='distance'``) is the sampled deformation, and
the caricature is ``c = s_hat + sd * sum_r f_r delta_r``.

Speed: the cosine needs one dot product per caricature and region.  The
input enters it through its projection onto the standardized population's
principal subspace (``POPULATION_ENERGY`` of its energy, ~300 directions on
the default set), so a face costs one dense product with that basis and one
small product per region instead of a pass over the whole caricature set
per region; the vector norms are exact.  For faces of the population's kind
(the built-in identities) the neighbours are those of the full computation
(the test suite checks it against scikit-learn's brute-force regressor).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from caristudy_common.errors import BadInput

DEFAULT_K = 40
POPULATION_ENERGY = 1.0 - 1e-6   # fraction of the standardized population's energy kept


@dataclass(frozen=True)
class ProportionModel:
    """Caricature set and the per-region quantities its kNN needs.

    mean, sd : (n, 3) population mean and standard deviation
    caricatures : (k, n, 3) float32 caricature vertices (aligned like the
        population), C-contiguous: a face reads the ~100 rows its regions pick
        (float32 halves that read; the deformation changes by < 1e-7 m)
    names : region names; weights : (len(names), n) vertex weights per region
    basis : (r, 3n) float32 orthonormal rows spanning the standardized population
    dots : (len(names), k, r) float32 caricature_std * w**2 projected on the
        basis (the face's projection is float32 too; float64 doubles the
        ~12 MB a face reads here)
    norms : (len(names), k) exact norms of w * caricature_std
    """

    mean: np.ndarray
    sd: np.ndarray
    caricatures: np.ndarray
    names: tuple
    weights: np.ndarray
    basis: np.ndarray
    dots: np.ndarray
    norms: np.ndarray

    def arrays(self) -> dict:
        """What is cached on disk (the caricatures themselves come from the face set)."""
        return {"p_names": np.array(self.names), "p_weights": self.weights, "p_basis": self.basis,
                "p_dots": self.dots, "p_norms": self.norms}

    @classmethod
    def from_arrays(cls, d, mean, sd, caricatures) -> "ProportionModel":
        return cls(np.asarray(mean, float), np.where(np.asarray(sd, float) > 0, sd, 1.0),
                   np.ascontiguousarray(caricatures, dtype=np.float32),
                   tuple(d["p_names"].tolist()), d["p_weights"], d["p_basis"],
                   np.ascontiguousarray(d["p_dots"], dtype=np.float32), d["p_norms"])

    def standardize(self, vertices) -> np.ndarray:
        return (np.asarray(vertices, float) - self.mean) / self.sd

    def neighbours(self, vertices, region: str, k: int):
        """Indices and weights (sum 1) of the ``k`` nearest caricatures."""
        s = self.standardize(vertices).ravel()
        return self._neighbours(s, self.names.index(region), k, self._project(s))

    def _project(self, s):
        """What the cosines need of a standardized face: its projection on the
        basis (float32, like the basis and the caricatures' projections), and
        its squared norm per vertex."""
        return (self.basis @ s.astype(np.float32),
                np.einsum("ij,ij->i", s.reshape(-1, 3), s.reshape(-1, 3)))

    def _neighbours(self, s, j, k, projected):
        return self._pick(self._distances(np.array([j]), projected)[0], k)

    def _distances(self, regions, projected) -> np.ndarray:
        """Cosine distances (len(regions), k) of the face to every caricature,
        for the region indices ``regions``."""
        projection, square = projected
        query_norm = np.sqrt(self.weights[regions] ** 2 @ square)      # |w * s| per region
        if (query_norm == 0).any():
            raise BadInput("the input face equals the population mean in the "
                           f"{self.names[int(regions[np.argmax(query_norm == 0)])]} region; "
                           "its proportions have no direction to exaggerate")
        # one product per region on a view: indexing dots[regions] would copy ~10 MB
        dots = np.stack([self.dots[j] @ projection for j in regions]).astype(np.float64)
        return np.clip(1.0 - dots / (self.norms[regions] * query_norm[:, None]), 0.0, 2.0)

    @staticmethod
    def _pick(distance, k):
        idx = np.argpartition(distance, k - 1)[:k] if k < len(distance) else np.arange(len(distance))
        idx = idx[np.argsort(distance[idx], kind="stable")]
        d = distance[idx]
        if d[0] <= 0:                     # an exact match takes all the weight (as in sklearn)
            wts = (d <= 0).astype(float)
        else:
            wts = 1.0 / d
        return idx, wts / wts.sum()

    def deformation(self, vertices, factors: dict, k: int = DEFAULT_K) -> np.ndarray | None:
        """``sd * sum_r f_r delta_r`` (n, 3) for aligned ``vertices`` (None if all f are 0)."""
        active = [(j, float(factors.get(r, 0.0))) for j, r in enumerate(self.names)]
        active = [(j, f) for j, f in active if f != 0.0]
        if not active:
            return None
        if not 1 <= k <= len(self.caricatures):
            raise BadInput(f"geo: k={k} must be between 1 and the caricature set's size "
                           f"({len(self.caricatures)})")
        regions = np.array([j for j, _ in active])
        s = self.standardize(vertices).ravel()
        distances = self._distances(regions, self._project(s))
        picks = [self._pick(d, k) for d in distances]
        # the weighted neighbour averages of every active region as one sparse
        # (regions x caricatures) product, which reads only the picked rows
        counts = np.array([len(i) for i, _ in picks])
        mix = sp.csr_matrix((np.concatenate([w for _, w in picks]).astype(np.float32),
                             np.concatenate([i for i, _ in picks]),
                             np.concatenate([[0], np.cumsum(counts)])),
                            shape=(len(picks), len(self.caricatures)))
        averages = mix @ self.caricatures.reshape(len(self.caricatures), -1)
        # sum_r f_r w_r * (average_r - mean): f * w * delta_std * sd, with
        # delta_std = w * (average - mean) / sd (the neighbour weights sum to 1)
        total = np.zeros_like(self.mean)
        gain_sum = np.zeros(len(self.mean))
        for a, (j, f) in enumerate(active):
            gain = f * self.weights[j]
            total += gain[:, None] * averages[a].reshape(-1, 3)
            gain_sum += gain
        total -= gain_sum[:, None] * self.mean
        return total


def fit_proportion_model(population, caricatures, region_weights: dict, mean, sd) -> ProportionModel:
    """Fit the kNN data for ``region_weights`` ({name: (n,) vertex weights});
    ``mean`` and ``sd`` (n, 3) are the population's statistics."""
    X = np.asarray(population, float)
    C = np.asarray(caricatures, float)
    m = len(X)
    mean = np.asarray(mean, float)
    sd = np.where(np.asarray(sd, float) > 0, sd, 1.0)
    xs = ((X - mean) / sd).reshape(m, -1)
    # principal subspace of the standardized population, from its Gram matrix
    lam, u = np.linalg.eigh(xs @ xs.T)
    lam, u = lam[::-1], u[:, ::-1]
    keep = int(np.searchsorted(np.cumsum(lam) / lam.sum(), POPULATION_ENERGY) + 1)
    keep = min(keep, int(np.count_nonzero(lam > lam[0] * 1e-12)))
    basis = (u[:, :keep].T @ xs) / np.sqrt(lam[:keep])[:, None]       # (r, 3n), orthonormal rows
    cs = ((C - mean) / sd).reshape(len(C), -1)
    names = tuple(region_weights)
    weights = np.stack([np.asarray(region_weights[r], float) for r in names])
    dots, norms = [], []
    for w in weights:
        w3 = np.repeat(w, 3)
        dots.append((cs * w3 ** 2) @ basis.T)
        norms.append(np.linalg.norm(cs * w3, axis=1))
    return ProportionModel(mean, sd, np.ascontiguousarray(C, dtype=np.float32), names, weights,
                           basis.astype(np.float32),
                           np.array(dots, dtype=np.float32), np.array(norms))
