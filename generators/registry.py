"""One entry point for every caricature method.

``caricaturize(method, vertices, face_set=..., **params)`` validates the
method id, the parameters (declared :class:`~generators.params.Param`) and
the mesh, then runs the method.  Method ids are a contract (DESIGN.md):
``edfm``, ``sela``, ``geo1``, ``geo2``, ``deep``; ``geo`` is the 10-knob
method without a preset (all knobs 0 = the input).  ``geo1`` / ``geo2`` are
``geo`` with the presets of the paper's Table 1 as defaults.
"""
from __future__ import annotations

import importlib
import weakref

import numpy as np

from caristudy_common.contract import METHODS as STUDY_METHODS
from caristudy_common.errors import BadInput
from generators import edfm as edfm_module
from generators import geo as geo_module
from generators import operators as op
from generators import sela as sela_module
from generators.params import resolve

METHODS = (*STUDY_METHODS, "geo")
DEEP_MODULE = "generators.deep.method"

SUMMARIES = {
    "edfm": "EDFM on vertex positions in the population's PCA space (Blanz & Vetter 1999)",
    "sela": "gradients scaled by |Gaussian curvature|^gamma, Poisson rebuild (Sela et al. 2015)",
    "geo": "gradient-PCA curvature EDFM + kNN caricature proportions, 10 regional knobs (paper sec. 3)",
    "geo1": "geo with Table 1's first parameter set (proportions)",
    "geo2": "geo with Table 1's second parameter set (curvatures)",
    "deep": "StarGAN-v2-style mesh translation face -> caricature (paper sec. 4)",
}
# presets each method accepts through --preset
PRESETS = {"geo": tuple(geo_module.PRESETS), "geo1": tuple(geo_module.PRESETS),
           "geo2": tuple(geo_module.PRESETS)}


def _deep():
    try:
        return importlib.import_module(DEEP_MODULE)
    except ImportError as exc:
        raise BadInput(f"deep: the deep model is not available ({exc})") from None


def _check_method(method) -> str:
    if method not in METHODS:
        raise BadInput(f"unknown method {method!r}; methods are {', '.join(METHODS)}")
    return method


def method_params(method: str) -> tuple:
    """Declared parameters of ``method`` (tuple of Param; geo1/geo2 carry their
    preset values as defaults)."""
    _check_method(method)
    if method == "edfm":
        return edfm_module.PARAMS
    if method == "sela":
        return sela_module.PARAMS
    if method == "geo":
        return geo_module.PARAMS
    if method in geo_module.PRESETS:
        return geo_module.geo_params(geo_module.preset_values(method))
    return tuple(_deep().PARAMS)


def method_presets(method: str) -> tuple:
    """Names of the presets ``method`` accepts."""
    return PRESETS.get(_check_method(method), ())


def preset_values(method: str, preset: str) -> dict:
    """Parameter values of one preset of ``method``."""
    if preset not in method_presets(method):
        known = ", ".join(method_presets(method)) or "none"
        raise BadInput(f"{method}: unknown preset {preset!r}; its presets are: {known}")
    return geo_module.preset_values(preset)


def resolve_params(method: str, params: dict | None = None, preset: str | None = None) -> dict:
    """Validated parameter values: the method's defaults, then the preset's
    values, then ``params``; unknown names or out-of-range values raise BadInput."""
    given = dict(preset_values(method, preset)) if preset else {}
    given.update(params or {})
    return resolve(method, method_params(method), given)


def keeps_fixed_vertices(method: str, params: dict) -> bool:
    """Whether ``method`` with these (resolved) parameters promises not to move
    the face set's fixed vertices (Sela, and geo without proportion knobs)."""
    if method == "sela":
        return True
    if method in ("geo", *geo_module.PRESETS):
        return all(params[geo_module.knob("proportion", r)] == 0 for r in geo_module.GEO_REGIONS)
    return False


def caricaturize(method: str, vertices, *, face_set=None, faces=None, preset: str | None = None,
                 **params) -> np.ndarray:
    """Caricature of one face.

    Parameters
    ----------
    method : one of ``METHODS``
    vertices : (n, 3) the input face
    face_set : FaceSet giving the topology, population and caricature set
        (default: the built-in one)
    faces : (f, 3) the input's triangles, when they may differ from the face
        set's; only ``sela`` (without ``beta``) works on another topology
    preset : name of a preset (see :func:`method_presets`), overridden by params
    **params : the method's parameters (see :func:`method_params`)

    Returns
    -------
    (n, 3) float64, a new array; the input is not modified.

    Raises
    ------
    BadInput for an unknown method, preset or parameter, a value out of range,
    or a mesh in the wrong topology.
    """
    _check_method(method)
    values = resolve_params(method, params, preset)
    if face_set is None:
        from generators.faces import default_face_set
        face_set = default_face_set()
    v = np.asarray(vertices, dtype=np.float64)
    if faces is not None and not _same_topology(face_set, v, faces):
        if method != "sela":
            raise BadInput(f"{method} needs the face set's topology ({face_set.n_vertices} vertices, "
                           f"{len(face_set.faces)} triangles); this mesh has {len(v)} vertices and "
                           f"{len(faces)} triangles (only sela works on any mesh)")
        return _sela_any_mesh(v, faces, values)
    v = face_set.check_vertices(v)
    if method == "edfm":
        return edfm_module.edfm(v, face_set.faces, model=_edfm_model(face_set), **values)
    if method == "sela":
        if values["metric"] == "input":     # the paper's form: the input's own operators
            operators = sela_module.input_operators(v, face_set.faces, face_set.border)
        else:
            operators = _sela_operators(face_set)
        return sela_module.sela(v, face_set.faces, reference=face_set.stats.mean,
                                operators=operators, **sela_module.options(values))
    if method == "deep":
        return np.asarray(_deep().caricaturize(v, face_set=face_set, **values), dtype=np.float64)
    return geo_module.geo_model(face_set).caricaturize(v, values)


def _same_topology(face_set, vertices, faces) -> bool:
    f = np.asarray(faces)
    return len(vertices) == face_set.n_vertices and f.shape == face_set.faces.shape \
        and np.array_equal(f, face_set.faces)


def _sela_any_mesh(vertices, faces, values) -> np.ndarray:
    from generators.faces.faceset import validate_mesh

    if values["beta"] != 0:
        raise BadInput("sela: beta compares the input with the face set's mean face and needs "
                       "the face set's topology")
    faces = np.asarray(faces, np.int64)
    validate_mesh(vertices, faces, "input mesh")
    fixed = sela_module.default_fixed(faces)
    # another topology has no mean face: the input's own operators (both metrics)
    operators = op.cached(("sela", op.array_key(faces), op.array_key(vertices), op.array_key(fixed)),
                          lambda: sela_module.SelaOperators(vertices, faces, fixed))
    return sela_module.sela(vertices, faces, operators=operators, **sela_module.options(values))


_EDFM: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _edfm_model(face_set):
    model = _EDFM.get(face_set)
    if model is None:
        model = _EDFM[face_set] = edfm_module.EdfmModel(face_set.stats)
    return model


_SELA: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _sela_operators(face_set):
    """Operators on the face set's mean face, shared by every face of its
    topology (keyed by topology, mean face and fixed vertices, not identity)."""
    ops = _SELA.get(face_set)
    if ops is None:
        mean = face_set.stats.mean
        border = np.asarray(face_set.border, np.int64)
        key = ("sela", face_set.topology_key, op.array_key(mean), op.array_key(border))
        ops = _SELA[face_set] = op.cached(
            key, lambda: sela_module.SelaOperators(mean, face_set.faces, border))
    return ops


def describe(method: str) -> str:
    """One line about ``method``."""
    return SUMMARIES[_check_method(method)]


__all__ = ["METHODS", "STUDY_METHODS", "caricaturize", "method_params", "method_presets",
           "preset_values", "resolve_params", "keeps_fixed_vertices", "describe"]
