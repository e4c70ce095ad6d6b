"""Measures of what the deep method does: domain and identity.

- Domain: an RBF support-vector classifier, independent of the networks,
  separating the face population from the caricature set in the whitened PCA
  space of the face population (on held-out built-in meshes it classifies
  every face and every stand-in caricature correctly).  Plain nearest-neighbour
  distances are a poor domain measure here: the caricature set is so spread out
  that a held-out real caricature is usually nearer to some face than to any
  caricature.
- Identity: an output keeps its identity when it is closer (RMS vertex
  distance) to its own input than to any other input of the batch.
- Exaggeration: RMS vertex displacement of an output from its input, compared
  with that of the built-in stand-in caricatures from their source faces.
- Roughness: RMS of the umbrella Laplacian of a displacement over its RMS, on
  the work mesh (ripples a few edges long score high, smooth changes low).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DOMAIN_COMPONENTS = 80   # whitened PCA components of the face population


@dataclass
class DomainClassifier:
    """``decision(v) > 0`` means caricature-like."""

    pca: object
    svc: object

    @classmethod
    def fit(cls, faces: np.ndarray, caricatures: np.ndarray, n_components: int = DOMAIN_COMPONENTS,
            seed: int = 0) -> "DomainClassifier":
        from sklearn.decomposition import PCA
        from sklearn.svm import SVC

        f = np.asarray(faces).reshape(len(faces), -1)
        c = np.asarray(caricatures).reshape(len(caricatures), -1)
        pca = PCA(n_components=min(n_components, len(f) - 1), whiten=True, random_state=seed).fit(f)
        svc = SVC(kernel="rbf", random_state=seed).fit(pca.transform(np.concatenate([f, c])),
                                                      np.r_[np.zeros(len(f)), np.ones(len(c))])
        return cls(pca, svc)

    def decision(self, vertices: np.ndarray) -> np.ndarray:
        v = np.asarray(vertices)
        return self.svc.decision_function(self.pca.transform(v.reshape(len(v), -1)))


def rms_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) RMS vertex distances between two stacks of meshes."""
    a = np.asarray(a).reshape(len(a), -1)
    b = np.asarray(b).reshape(len(b), -1)
    sq = (a**2).sum(1)[:, None] + (b**2).sum(1)[None] - 2 * a @ b.T
    return np.sqrt(np.maximum(sq, 0) / (a.shape[1] // 3))


def identity_kept(inputs: np.ndarray, outputs: np.ndarray) -> np.ndarray:
    """(m,) bool: output i is nearer to input i than to every other input."""
    d = rms_distances(outputs, inputs)
    return np.argmin(d, axis=1) == np.arange(len(inputs))


def displacements_mm(inputs: np.ndarray, outputs: np.ndarray) -> np.ndarray:
    """(m,) RMS vertex distance (mm) of each output from its own input; (m, n, 3) metres in."""
    d = np.asarray(outputs, np.float64) - np.asarray(inputs, np.float64)
    return 1000 * np.sqrt((d**2).sum(-1).mean(-1))


def roughness(displacements: np.ndarray, transfer, work_faces: np.ndarray) -> np.ndarray:
    """(m,) ``RMS(L d) / RMS(d)`` of (m, n, 3) fine displacements, on the work mesh.

    ``transfer`` takes fine vertices down to the work mesh (``Transfer.down``),
    ``L`` is the umbrella Laplacian of ``work_faces`` (the training loss's).
    """
    from generators.deep.mesh_ops import uniform_laplacian

    work = transfer.down(np.asarray(displacements, np.float64))
    idx, w = uniform_laplacian(work_faces, work.shape[-2])
    lap = work - (work[:, idx] * w[None, :, :, None]).sum(axis=2)
    return np.sqrt((lap**2).mean(axis=(1, 2))) / np.maximum(np.sqrt((work**2).mean(axis=(1, 2))), 1e-30)


def caricature_pairs(n: int = 100):
    """(sources, caricatures): (n, v, 3) fine vertices of the built-in stand-in set's first ``n``
    caricatures and the faces they were made from.

    Re-draws the set the way ``generators.faces.sampling.sample_caricatures``
    does (the set does not keep its sources); tests check that the caricatures
    come out identical to the built-in set's.
    """
    from generators.faces import load_face_model
    from generators.faces.builtin_sets import CARICATURE_SEED, CARICATURE_SET_SIZE
    from generators.faces.sampling import caricature_of, identity_vertices, sample_identities

    model = load_face_model()
    rng = np.random.default_rng([CARICATURE_SEED, 1])
    sources = sample_identities(model, CARICATURE_SET_SIZE, seed=int(rng.integers(2**31)))[:n]
    cars = [caricature_of(f, model, rng)[0] for f in sources]
    return identity_vertices(sources, model), identity_vertices(cars, model)


def summary(classifier: DomainClassifier, inputs: np.ndarray, outputs: np.ndarray) -> dict:
    """Domain and identity figures of a batch of translations."""
    d_in, d_out = classifier.decision(inputs), classifier.decision(outputs)
    disp = rms_distances(outputs, inputs)
    return {"inputs_caricature_fraction": float((d_in > 0).mean()),
            "outputs_caricature_fraction": float((d_out > 0).mean()),
            "inputs_mean_decision": float(d_in.mean()), "outputs_mean_decision": float(d_out.mean()),
            "identity_kept_fraction": float(identity_kept(inputs, outputs).mean()),
            "mean_displacement_mm": float(np.diag(disp).mean() * 1000),
            "median_displacement_mm": float(np.median(np.diag(disp)) * 1000)}
