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


def summary(classifier: DomainClassifier, inputs: np.ndarray, outputs: np.ndarray) -> dict:
    """Domain and identity figures of a batch of translations."""
    d_in, d_out = classifier.decision(inputs), classifier.decision(outputs)
    disp = rms_distances(outputs, inputs)
    return {"inputs_caricature_fraction": float((d_in > 0).mean()),
            "outputs_caricature_fraction": float((d_out > 0).mean()),
            "inputs_mean_decision": float(d_in.mean()), "outputs_mean_decision": float(d_out.mean()),
            "identity_kept_fraction": float(identity_kept(inputs, outputs).mean()),
            "mean_displacement_mm": float(np.diag(disp).mean() * 1000)}
