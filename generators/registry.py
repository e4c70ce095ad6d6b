"""One table of caricature methods, one entry point for all of them.

Every method is a row (:class:`Method`): its id, a one-line summary, its
declared parameters (:class:`~generators.params.Param`), its presets and the
function that runs it, ``caricaturize(vertices, *, face_set, **params)``.
The built-in rows are ``edfm``, ``sela``, ``geo1``, ``geo2``, ``deep`` (ids
that are a contract, DESIGN.md) and ``geo``, the 10-knob method without a
preset (all knobs 0 = the input); ``geo1`` / ``geo2`` are ``geo`` with the
presets of the paper's Table 1 as defaults.  Each built-in module
(:mod:`generators.edfm`, :mod:`generators.sela`, :mod:`generators.geo`,
:mod:`generators.deep.method`) declares ``PARAMS``, ``SUMMARY`` and
``caricaturize``.

Anyone can add a row:

- an installed package declares a Python entry point in the group
  ``caristudy.methods`` (the entry point's name is the method id, its value
  ``package.module:function``); such a method is always known;
- a study file's ``[method.<id>]`` table with ``callable =
  "package.module:function"`` (see :func:`study_methods`);
- a *variant*, ``[method.<id>] base = "<method>"``: another row with the base
  method's function and parameters, so that one method can appear twice with
  two parameter sets.

The function of such a method has the built-ins' signature; its module may
declare ``PARAMS`` (a tuple of Param) and ``SUMMARY`` (one line).  Without
``PARAMS``, the function's keyword parameters with a default of type bool,
int, float or str are its parameters.  Method ids match
``[a-z][a-z0-9_]{0,31}``; the paper's five and ``original`` are reserved.

``caricaturize(method, vertices, face_set=..., **params)`` validates the
method, the parameters and the mesh, then runs the row's function.
``method`` is an id (built-in or entry point) or a :class:`Method` row (a
study file's, from :func:`study_methods`).
"""
from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import inspect
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from caristudy_common.contract import (ID_PATTERN, METHOD_ENTRY_POINT_GROUP, METHOD_LABELS,
                                       RESERVED_METHOD_IDS, check_id)
from caristudy_common.contract import METHODS as STUDY_METHODS
from caristudy_common.errors import BadInput
from caristudy_common.threads import one_blas_thread
from generators import geo as geo_module
from generators import operators as op
from generators import sela as sela_module
from caristudy_common.params import Param, resolve

METHODS = (*STUDY_METHODS, "geo")
DEEP_MODULE = "generators.deep.method"
SOURCES = ("builtin", "entry_point", "plugin", "variant")
_BUILTIN_SIGNATURE_ARGS = {"vertices", "face_set"}
_PARAM_KINDS = (bool, int, float, str)


@dataclass(frozen=True)
class Method:
    """One row of the method table.

    id : method id; label : display name (figures, the study's admin)
    source : ``builtin``, ``entry_point`` (an installed package), ``plugin``
        (a study file's ``callable``) or ``variant`` (``base`` = another row)
    target : ``package.module:function`` of the function that runs it
    base : the row a variant copies (its id), None otherwise
    params_override : Param tuple replacing the module's ``PARAMS`` (geo1 / geo2:
        geo's knobs with Table 1 as defaults)
    presets : {name: {param: value}} the method accepts through ``preset``
    summary_override : one line replacing the module's ``SUMMARY``
    any_topology : the method works on any mesh (sela without beta)
    keeps_fixed : "fixed" (always keeps the face set's fixed vertices),
        "geo" (when no proportion knob is set) or "" (no promise)
    error : why the row cannot be used (e.g. a bad entry point name), raised on use
    """

    id: str
    target: str
    source: str = "builtin"
    label: str = ""
    base: str | None = None
    params_override: tuple | None = None
    presets: dict = field(default_factory=dict)
    summary_override: str = ""
    any_topology: bool = False
    keeps_fixed: str = ""
    error: str = ""

    # -- the function and what its module declares (imported on first use) --------

    def _check(self):
        if self.error:
            raise BadInput(self.error)

    def function(self):
        """The row's ``caricaturize(vertices, *, face_set, **params)``."""
        self._check()
        return _load(self)[0]

    @property
    def params(self) -> tuple:
        """Declared parameters (tuple of Param)."""
        if self.params_override is not None:
            return self.params_override
        self._check()
        return _load(self)[1]

    @property
    def summary(self) -> str:
        if self.summary_override:
            return self.summary_override
        self._check()
        return _load(self)[2]

    @property
    def code(self) -> str:
        """SHA-256 of the code behind a row that is not built in (the module's
        package, or the module file): part of the stimulus cache's key, so that
        a changed plugin is run again (read from the files at each call, so
        an edit shows even in a process that imported the old code).  Empty for
        built-ins, whose code the build hashes with the whole ``generators`` package."""
        if self.source == "builtin" or (self.source == "variant" and self.target.startswith("generators.")):
            return ""
        self._check()
        module = _load(self)[3]
        return "" if module.__name__.startswith("generators.") else _code_digest(module, self)

    @property
    def display_label(self) -> str:
        return self.label or METHOD_LABELS.get(self.id) or ("Geo" if self.id == "geo" else self.id)

    def describe(self) -> dict:
        """JSON-ready description (``generate --list``, ``methods.json``)."""
        out = {"id": self.id, "label": self.display_label, "source": self.source,
               "base": self.base if self.source == "variant" else self.id}
        if self.source in ("plugin", "entry_point") or (self.source == "variant"
                                                        and not self.target.startswith("generators.")):
            out["callable"] = self.target
        return out


def _builtin_rows() -> dict:
    geo_target = "generators.geo:caricaturize"
    geo_presets = {name: geo_module.preset_values(name) for name in geo_module.PRESETS}
    rows = [
        Method("edfm", "generators.edfm:caricaturize"),
        Method("sela", "generators.sela:caricaturize", any_topology=True, keeps_fixed="fixed"),
        *(Method(name, geo_target, params_override=geo_module.geo_params(geo_module.preset_values(name)),
                 presets=geo_presets, keeps_fixed="geo",
                 summary_override=f"geo with Table 1's {which} parameter set ({what})")
          for name, which, what in (("geo1", "first", "proportions"), ("geo2", "second", "curvatures"))),
        Method("deep", f"{DEEP_MODULE}:caricaturize",
               summary_override="StarGAN-v2-style mesh translation face -> caricature (paper sec. 4)"),
        Method("geo", geo_target, presets=geo_presets, keeps_fixed="geo"),
    ]
    return {m.id: m for m in rows}


def builtin_methods() -> dict:
    """{id: Method} of the built-in methods, in the order of :data:`METHODS`."""
    return _builtin_rows()


# -- importing a row's function -------------------------------------------------

_LOADED: dict = {}


def _split_target(target: str, what: str) -> tuple:
    module, sep, attr = str(target).partition(":")
    if not sep or not module or not attr or not all(part.isidentifier() for part in module.split(".")) \
            or not all(part.isidentifier() for part in attr.split(".")):
        raise BadInput(f"{what} = {target!r} must be \"package.module:function\"")
    return module, attr


def _load(row: Method) -> tuple:
    """(function, PARAMS, SUMMARY, module) of a row, imported once per process."""
    key = row.target
    hit = _LOADED.get(key)
    if hit is not None:
        return hit
    module_name, attr = _split_target(row.target, f"method {row.id}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        if row.id == "deep" and row.source == "builtin":
            raise BadInput(f"deep: the deep model is not available ({exc})") from None
        raise BadInput(f"method {row.id}: cannot import {module_name!r} for {row.target!r} ({exc})") from None
    fn = module
    for part in attr.split("."):
        fn = getattr(fn, part, None)
    if not callable(fn):
        raise BadInput(f"method {row.id}: {module_name!r} has no function {attr!r} ({row.target!r})")
    params = getattr(module, "PARAMS", None)
    if params is None:
        params = _signature_params(fn, row)
    elif not isinstance(params, (tuple, list)) or not all(isinstance(p, Param) for p in params):
        raise BadInput(f"method {row.id}: {module_name}.PARAMS must be a tuple of generators.params.Param")
    summary = getattr(module, "SUMMARY", None)
    if summary is None:
        doc = inspect.getdoc(fn) or ""
        summary = doc.strip().splitlines()[0] if doc.strip() else "(no summary)"
    if not isinstance(summary, str):
        raise BadInput(f"method {row.id}: {module_name}.SUMMARY must be a string")
    hit = _LOADED[key] = (fn, tuple(params), summary.strip(), module)
    return hit


def _signature_params(fn, row: Method) -> tuple:
    """Params from the keyword parameters of ``fn`` (a module without PARAMS)."""
    out = []
    for name, p in inspect.signature(fn).parameters.items():
        if name in _BUILTIN_SIGNATURE_ARGS or p.kind in (p.VAR_KEYWORD, p.VAR_POSITIONAL):
            continue
        if p.default is p.empty or type(p.default) not in _PARAM_KINDS:
            raise BadInput(f"method {row.id}: parameter {name!r} of {row.target} needs a default of type "
                           "bool, int, float or str, or the module must declare PARAMS")
        out.append(Param(name, p.default, kind=type(p.default), help=f"{name} of {row.target}"))
    return tuple(out)


def _code_digest(module, row: Method) -> str:
    """SHA-256 over the source files of ``module``'s top-level package (every
    ``.py`` below it), or of the module file itself when it is not in a package."""
    top = sys.modules.get(module.__name__.split(".")[0], module)
    paths = []
    for folder in getattr(top, "__path__", None) or ():
        paths += [p for p in Path(folder).rglob("*.py") if "__pycache__" not in p.parts]
    if not paths:
        file = getattr(module, "__file__", None)
        if not file:
            raise BadInput(f"method {row.id}: {module.__name__} has no source file to key the cache on")
        paths = [Path(file)]
    h = hashlib.sha256()
    for p in sorted(set(paths)):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


# -- rows from outside: entry points and study files --------------------------------

def entry_point_methods() -> dict:
    """{id: Method} of the installed entry points (group ``caristudy.methods``),
    sorted by id.  An entry point with a bad or reserved name, or two with one
    name, gives a row whose use raises BadInput saying so."""
    found: dict = {}
    for ep in importlib.metadata.entry_points(group=METHOD_ENTRY_POINT_GROUP):
        found.setdefault(ep.name, []).append(ep)
    rows = {}
    for name in sorted(found):
        eps = found[name]
        dist = getattr(eps[0], "dist", None)
        where = f"entry point {name!r} ({eps[0].value}" + (f", package {dist.name}" if dist else "") + ")"
        error = ""
        try:
            check_id(name, "method id")
        except ValueError as exc:
            error = f"{where}: {exc}"
        if not error and name in RESERVED_METHOD_IDS:
            error = f"{where}: {name!r} is a reserved method id (the paper's and 'original')"
        if not error and name in METHODS:
            error = f"{where}: {name!r} is a built-in method"
        if not error and len({ep.value for ep in eps}) > 1:
            error = f"{where}: more than one installed package declares it ({', '.join(ep.value for ep in eps)})"
        rows[name] = Method(name, eps[0].value, source="entry_point", error=error)
    return rows


def study_methods(specs: dict, where: str = "[method]") -> dict:
    """Rows of a study file's ``[method.<id>]`` tables.

    Parameters
    ----------
    specs : {id: {"callable": "package.module:function"} or {"base": "<method id>"}
        or {} (an entry point's table), each with an optional "label"}; tables
        of external sources (meshes, images) are not given here
    where : how errors name the tables (e.g. the study file)

    Returns
    -------
    {id: Method} in the order of ``specs``.

    Raises
    ------
    BadInput naming ``[method.<id>]`` and the key: a bad or reserved id, an
    unimportable callable, an unknown base or a cycle of bases.
    """
    entry_points = None
    rows: dict = {}

    def table(mid):
        return f"{where} [method.{mid}]"

    def build(mid, chain):
        if mid in rows:
            return rows[mid]
        spec = specs[mid]
        label = spec.get("label", "")
        try:
            check_id(mid, "method id")
        except ValueError as exc:
            raise BadInput(f"{table(mid)}: {exc}") from None
        if mid in RESERVED_METHOD_IDS or mid in METHODS:
            raise BadInput(f"{table(mid)}: {mid!r} is a built-in method id; give your method another id")
        nonlocal entry_points
        if "callable" in spec:
            target = spec["callable"]
            _split_target(target, f"{table(mid)} callable")
            row = Method(mid, target, source="plugin", label=label)
            try:
                _load(row)
            except BadInput as exc:
                raise BadInput(f"{table(mid)} callable: {exc}") from None
        elif "base" in spec:
            base = spec["base"]
            if base in chain:
                raise BadInput(f"{table(mid)} base: the bases form a cycle ({' -> '.join([*chain, base])})")
            if base in specs:
                parent = build(base, [*chain, base])
            else:
                try:
                    parent = lookup(base)
                except BadInput as exc:
                    raise BadInput(f"{table(mid)} base: {exc}") from None
            row = replace(parent, id=mid, source="variant", base=parent.id if parent.source != "variant"
                          else parent.base, label=label, params_override=parent.params_override,
                          summary_override=f"variant of {parent.id} ({parent.summary})")
        else:
            if entry_points is None:
                entry_points = entry_point_methods()
            if mid not in entry_points:
                raise BadInput(f"{table(mid)}: needs one of callable, base, meshes or images "
                               f"(no installed entry point is named {mid!r})")
            row = replace(entry_points[mid], label=label)
            row._check()
        rows[mid] = row
        return row

    for mid in specs:
        build(mid, [mid])
    return {mid: rows[mid] for mid in specs}


# -- looking rows up ------------------------------------------------------------

def lookup(method, table: dict | None = None) -> Method:
    """The row of ``method``: a Method (returned as is), or an id among the
    built-ins, ``table`` (e.g. :func:`study_methods`' rows) and the entry points.

    Raises BadInput for an unknown id (listing the known ones) or a row that
    cannot be used.
    """
    if isinstance(method, Method):
        method._check()
        return method
    builtins = _builtin_rows()
    if method in builtins:
        return builtins[method]
    if table and method in table:
        return lookup(table[method])
    entry_points = entry_point_methods()
    if method in entry_points:
        row = entry_points[method]
        row._check()
        return row
    known = [*builtins, *(table or {}), *entry_points]
    if not isinstance(method, str):
        raise BadInput(f"a method must be an id, got {method!r}")
    hint = "" if _is_id(method) else f" (ids match {ID_PATTERN})"
    raise BadInput(f"unknown method {method!r}; methods are {', '.join(known)}{hint}")


def _is_id(value) -> bool:
    try:
        check_id(value)
    except ValueError:
        return False
    return True


def available_methods(table: dict | None = None) -> dict:
    """{id: Method}: the built-ins, then ``table``'s rows, then the entry points."""
    return {**_builtin_rows(), **(table or {}), **{k: v for k, v in entry_point_methods().items()
                                                    if k not in (table or {})}}


def method_params(method) -> tuple:
    """Declared parameters of ``method`` (tuple of Param; geo1/geo2 carry their
    preset values as defaults)."""
    return lookup(method).params


def method_presets(method) -> tuple:
    """Names of the presets ``method`` accepts."""
    return tuple(lookup(method).presets)


def preset_values(method, preset: str) -> dict:
    """Parameter values of one preset of ``method``."""
    row = lookup(method)
    if preset not in row.presets:
        known = ", ".join(row.presets) or "none"
        raise BadInput(f"{row.id}: unknown preset {preset!r}; its presets are: {known}")
    return dict(row.presets[preset])


def resolve_params(method, params: dict | None = None, preset: str | None = None) -> dict:
    """Validated parameter values: the method's defaults, then the preset's
    values, then ``params``; unknown names or out-of-range values raise BadInput."""
    row = lookup(method)
    given = dict(preset_values(row, preset)) if preset else {}
    given.update(params or {})
    return resolve(row.id, row.params, given)


def keeps_fixed_vertices(method, params: dict) -> bool:
    """Whether ``method`` with these (resolved) parameters promises not to move
    the face set's fixed vertices (Sela, and geo without proportion knobs)."""
    row = lookup(method)
    if row.keeps_fixed == "fixed":
        return True
    if row.keeps_fixed == "geo":
        return all(params[geo_module.knob("proportion", r)] == 0 for r in geo_module.GEO_REGIONS)
    return False


def caricaturize(method, vertices, *, face_set=None, faces=None, preset: str | None = None,
                 **params) -> np.ndarray:
    """Caricature of one face.

    Parameters
    ----------
    method : an id (``METHODS`` or an entry point) or a :class:`Method` row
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

    Examples
    --------
    EDFM doubles a face's distance from the population's mean (in its PCA space):

    >>> import numpy as np
    >>> from generators.faces import default_face_set
    >>> face_set = default_face_set()
    >>> face = face_set.vertices[0]
    >>> out = caricaturize("edfm", face, face_set=face_set, factor=2.0)
    >>> out.shape == face.shape, out is not face
    (True, True)
    >>> mean = face_set.vertices.mean(axis=0)
    >>> round(float(np.linalg.norm(out - mean) / np.linalg.norm(face - mean)), 2)
    2.0
    >>> caricaturize("edfm", face, face_set=face_set, factor=9.0)
    Traceback (most recent call last):
    ...
    caristudy_common.errors.BadInput: edfm: parameter factor=9.0 is outside its range [0.0, 4.0]
    >>> caricaturize("cubism", face, face_set=face_set)
    Traceback (most recent call last):
    ...
    caristudy_common.errors.BadInput: unknown method 'cubism'; methods are edfm, sela, geo1, geo2, deep, geo
    """
    row = lookup(method)
    values = resolve_params(row, params, preset)
    if face_set is None:
        from generators.faces import default_face_set
        face_set = default_face_set()
    v = np.asarray(vertices, dtype=np.float64)
    if faces is not None and not _same_topology(face_set, v, faces):
        if not row.any_topology:
            raise BadInput(f"{row.id} needs the face set's topology ({face_set.n_vertices} vertices, "
                           f"{len(face_set.faces)} triangles); this mesh has {len(v)} vertices and "
                           f"{len(faces)} triangles (only sela works on any mesh)")
        with one_blas_thread():
            return _sela_any_mesh(v, faces, values)
    v = face_set.check_vertices(v)
    with one_blas_thread():  # the same bits on every machine (caristudy_common.threads)
        out = row.function()(v.copy(), face_set=face_set, **values)
    out = np.asarray(out, dtype=np.float64)
    if out.shape != v.shape:
        raise RuntimeError(f"method {row.id} ({row.target}) returned an array of shape {out.shape}, "
                           f"not {v.shape}")
    return out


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


def describe(method) -> str:
    """One line about ``method``."""
    return lookup(method).summary


__all__ = ["METHODS", "STUDY_METHODS", "Method", "caricaturize", "method_params", "method_presets",
           "preset_values", "resolve_params", "keeps_fixed_vertices", "describe", "lookup",
           "available_methods", "entry_point_methods", "study_methods", "builtin_methods"]
