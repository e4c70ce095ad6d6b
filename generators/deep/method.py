"""Method ``deep``: the registry's entry point (paper section 4).

``caricaturize(vertices, face_set=..., style_reference=..., seed=...)`` encodes
the style of a reference caricature (a mesh file in the face set's topology,
or its vertices) with the trained style encoder, or samples a style (a random
training caricature's code, as the paper does, or the mapping network applied
to a random latent), and lets the trained generator translate the face.
"""
from __future__ import annotations

import numpy as np

from caristudy_common.errors import BadInput
from caristudy_common.params import Param, resolve
from caristudy_common.threads import one_blas_thread

METHOD = "deep"
SUMMARY = "StarGAN-v2-style mesh translation face -> caricature (paper sec. 4)"
TARGETS = ("caricature", "face")
STYLE_SOURCES = ("dataset", "latent")


class MeshReference:
    """Parameter kind of ``style_reference``: a path (str) or an (n, 3) vertex array."""

    def __new__(cls, value):
        if isinstance(value, np.ndarray) or (isinstance(value, (list, tuple)) and value
                                             and isinstance(value[0], (list, tuple, np.ndarray))):
            return np.asarray(value, dtype=np.float64)
        if not isinstance(value, (str, bytes)) and not hasattr(value, "__fspath__"):
            raise TypeError(value)
        import os

        return os.fsdecode(value)


PARAMS = (
    Param("seed", 0, low=0, kind=int, help="seed of the sampled style (when no reference is given)"),
    Param("style_reference", None, kind=MeshReference,
          help="reference caricature (mesh file in the face set's topology) whose style is used"),
    Param("style_source", "dataset", kind=str, choices=STYLE_SOURCES,
          help="without a reference: a random training caricature's style, or a random latent"),
    Param("strength", 1.0, low=0.0, high=3.0,
          help="scale of the network's displacement (0 = input, 1 = network output)"),
    Param("smoothing", 0.0, low=0.0, high=20.0,
          help="implicit Laplacian smoothing of the displacement on the 1,951-vertex work mesh "
               "(0 = raw network output; 1 removes the network's small bumps)"),
    Param("target", "caricature", kind=str, choices=TARGETS, help="domain to translate into"),
    Param("model_dir", None, kind=str, help="trained model folder (default: the committed model)"),
)


def _reference_vertices(ref, face_set) -> np.ndarray:
    if isinstance(ref, np.ndarray):
        return face_set.check_vertices(ref, what="style reference")
    from generators.faces.meshio import read_mesh

    vertices, faces = read_mesh(ref)
    if len(vertices) != face_set.n_vertices or faces.shape != face_set.faces.shape \
            or not np.array_equal(faces, face_set.faces):
        raise BadInput(f"{ref}: style reference does not share the face set's topology "
                       f"({len(vertices)} vertices, {len(faces)} triangles; expected "
                       f"{face_set.n_vertices} and {len(face_set.faces)})")
    return face_set.check_vertices(vertices, what=f"style reference {ref}")


@one_blas_thread()  # the same bits on every machine (caristudy_common.threads)
def caricaturize(vertices, *, face_set, **params) -> np.ndarray:
    """Translate one face into the caricature domain.

    Parameters
    ----------
    vertices : (n, 3) array in the face set's topology
    face_set : FaceSet, whose topology the model must have been trained on
    **params : see ``PARAMS``

    Returns
    -------
    (n, 3) float64, same topology as the input.

    Raises
    ------
    BadInput for a wrong topology, a missing or unreadable model folder, or an
    unreadable reference.
    """
    from generators.deep.model import load_model

    p = resolve(METHOD, PARAMS, params)
    v = face_set.check_vertices(vertices)
    model = load_model(p["model_dir"])
    if model.topology_key != face_set.topology_key or model.n_vertices != face_set.n_vertices:
        raise BadInput(f"deep: the model in {model.path.parent} was trained on another topology "
                       f"({model.n_vertices} vertices, key {model.topology_key}); this face set has "
                       f"{face_set.n_vertices} vertices (key {face_set.topology_key}): train one with "
                       "`caristudy deep train --faces DIR --caricatures DIR --out MODEL_DIR`")
    if p["style_reference"] is not None:
        style = model.style_of(_reference_vertices(p["style_reference"], face_set), p["target"])
    else:
        style = model.sample_style(p["seed"], p["target"], p["style_source"])
    return model.translate(v, style, p["strength"], p["smoothing"])
