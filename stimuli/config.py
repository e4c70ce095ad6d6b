"""Build settings: the ``[build]`` table of a study TOML file.

The rest of the study file belongs to the study app and is not checked here,
except that a top-level ``methods`` list (the study's methods) is the default
for ``[build].methods``, since those are the images the study needs.

```toml
[build]
identities = 12            # built-in study identities (4 female, 8 male)
seed = 0                   # identity sampling seed; stochastic methods get seed + identity index
# faces = "my_faces"       # a folder of OBJ/PLY meshes (one topology) instead of the built-in ones
# register = true          # scans of any topology/unit: fit the built-in template to each first
# population = "pop"       # face set the generators use (default: built-in, or `faces` if its topology differs)
# caricatures = "cars"     # caricature set for geo1/geo2/deep (same topology as the population)
methods = ["edfm", "sela", "geo1", "geo2", "deep"]   # "original" is always rendered
size = 768                 # image width = height (px)
yaw = 30.0                 # degrees about the vertical axis (paper section 5.2)
supersample = 1            # extra supersampling on top of the 4x MSAA
background = [0.94, 0.94, 0.94]
style = "shaded"           # or "sketch": Obaid et al.'s moment-based strokes (stimuli/strokes.py)
albedo = "textured"        # per-identity textured masks (the paper's); "flat" = one skin colour
eyes = false               # true: eyeballs behind the openings (beyond the paper, see docs/stimuli.md)

[build.cartoon]            # paper section 3; `cartoon = false` turns it off
blur = 0.012               # albedo blur sigma / bounding-box diagonal (textured or coloured meshes)
contrast = 0.8             # strength of the tone curve on the shaded face

[build.params.sela]        # per-method parameters, passed to generators.caricaturize
gamma = 0.3
```

A study's own methods are rows of the top-level ``[method.<id>]`` tables
(ids ``[a-z][a-z0-9_]{0,31}``, not the paper's five nor ``original``), each
with exactly one of:

```toml
[method.scale2]
callable = "caristudy_scale2.method:caricaturize"   # a function with the built-ins' signature
label = "Scale x2"                                  # display name (default: the id)

[method.geo_soft]
base = "geo"               # a variant: another method's function with its own [build.params.geo_soft]

[method.blender]
meshes = "blender_out"     # one mesh per identity, named by identity (id01.obj, ...)
register = true            # meshes of any topology: registered to the built-in one first

[method.photos]
images = "renders"         # pre-rendered images, one per identity (id01.png, ...)
```

An installed entry point (group ``caristudy.methods``) needs no table; a
table with only ``label`` gives it a display name.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import generators

from caristudy_common.contract import MAX_STUDY_METHODS, MIN_STUDY_METHODS, RESERVED_METHOD_IDS, check_id
from caristudy_common.errors import BadInput
from caristudy_common.params import Param, read_table
from caristudy_common.tomlfile import check_keys, read_toml, typed_value
from stimuli.cartoon import Cartoon
from stimuli.methods import CONTRACT_METHODS, EXTERNAL_SOURCES, ORIGINAL, External
from stimuli.render import RenderSettings

DEFAULT_IDENTITIES = 12
MAX_IDENTITIES = 1000
DEFAULT_METHODS = CONTRACT_METHODS
_RENDER = RenderSettings()
#: the scalar keys of ``[build]``, read strictly (TOML types; an int is accepted for a
#: float); sizes, styles and colours are then checked by RenderSettings, folders here
BUILD_PARAMS = (
    Param("identities", None, kind=int,
          help=f"built-in study identities, or the first of `faces` (default {DEFAULT_IDENTITIES}; "
               "with `faces`, all of them)"),
    Param("seed", 0, kind=int, help="identity sampling seed; stochastic methods get seed + identity index"),
    Param("faces", None, kind=str, help="a folder of OBJ/PLY meshes (one topology) instead of the built-in ones"),
    Param("register", False, kind=bool,
          help="scans of any topology/unit: fit the built-in template to each first"),
    Param("population", None, kind=str,
          help="face set the generators use (default: built-in, or `faces` if its topology differs)"),
    Param("caricatures", None, kind=str, help="caricature set for geo1/geo2/deep (same topology as the population)"),
    Param("size", _RENDER.size, kind=int, help="image width = height (px)"),
    Param("yaw", _RENDER.yaw, kind=float, help="degrees about the vertical axis (paper section 5.2)"),
    Param("supersample", _RENDER.supersample, kind=int, help="extra supersampling on top of the 4x MSAA"),
    Param("background", list(_RENDER.background), kind=list, help="sRGB floats of the background"),
    Param("skin", list(_RENDER.skin), kind=list, help="sRGB floats of untextured meshes"),
    Param("style", _RENDER.style, kind=str, help='"shaded" or "sketch" (stimuli/strokes.py)'),
    Param("albedo", _RENDER.albedo, kind=str,
          help='"textured" (per-identity textured masks, the paper\'s) or "flat" (one skin colour)'),
    Param("eyes", _RENDER.eyes, kind=bool, help="eyeballs behind the openings (beyond the paper)"),
)
#: the keys of ``[build]`` that are lists or tables, checked by hand (they tie into other keys)
BUILD_TABLE_KEYS = ("methods", "params", "cartoon")
BUILD_KEYS = {p.name for p in BUILD_PARAMS} | set(BUILD_TABLE_KEYS)
CARTOON_KEYS = {"blur", "contrast"}
METHOD_KEYS = {"callable", "base", "meshes", "images", "label", "register"}
METHOD_KINDS = ("callable", "base", *EXTERNAL_SOURCES)


@dataclass(frozen=True)
class BuildConfig:
    """What a stimulus set is built from.

    identities : int, number of identities (built-in ones, or the first of ``faces``)
    seed : int, identity sampling seed; a stochastic method gets ``seed + identity index``
    faces, population, caricatures : Path or None, user folders (see the module docstring)
    register : bool, register ``faces`` (scans of any topology and unit) to the built-in
        topology first, so every method applies (``caristudy faces register``)
    methods : tuple of method ids (without ``original``, which is always built)
    params : {method: {name: value}} given per method
    method_rows : {id: generators.Method} of the study file's own generator
        methods (``[method.<id>]`` with ``callable`` or ``base``, or an entry
        point's label); the built-ins and entry points need none
    externals : {id: External} of the study file's ``meshes`` / ``images`` methods
    render : RenderSettings
    source : where the settings came from (for messages)
    """

    identities: int | None = DEFAULT_IDENTITIES
    seed: int = 0
    faces: Path | None = None
    population: Path | None = None
    caricatures: Path | None = None
    register: bool = False
    methods: tuple = DEFAULT_METHODS
    params: dict = field(default_factory=dict)
    method_rows: dict = field(default_factory=dict)
    externals: dict = field(default_factory=dict)
    render: RenderSettings = field(default_factory=RenderSettings)
    source: str = "defaults"

    @property
    def all_methods(self) -> tuple:
        return (ORIGINAL,) + self.methods


def load_config(path=None, *, size=None, identities=None, methods=None) -> BuildConfig:
    """Read ``[build]`` from a study TOML file (or the defaults) and apply command-line overrides.

    Raises
    ------
    BadInput naming the file and key for an unknown key, a bad value, an
    unknown method or zero identities.
    """
    data, base, where = {}, Path.cwd(), "defaults"
    if path is not None:
        path = Path(path).expanduser()
        data = read_toml(path, "config file")
        base, where = path.resolve().parent, str(path)
    build = data.get("build", {})
    if not isinstance(build, dict):
        raise BadInput(f"{where}: [build] must be a table")
    return config_from_dict(build, base=base, where=f"{where} [build]",
                            study_methods=data.get("methods"), size=size,
                            identities=identities, methods=methods,
                            method_tables=data.get("method"), study_where=where)


def method_tables(tables, *, base=".", where="study file") -> tuple:
    """The study file's ``[method.<id>]`` tables, checked.

    Returns
    -------
    (rows, externals): ``{id: generators.Method}`` of the generator methods
    (callable, base, or an entry point's label) and ``{id: External}``.

    Raises
    ------
    BadInput naming ``[method.<id>]`` and the key: an unknown key, not exactly
    one of callable / base / meshes / images, a bad or reserved id, an
    unimportable callable, an unknown base, a missing folder.
    """
    if tables is None:
        return {}, {}
    if not isinstance(tables, dict) or not all(isinstance(t, dict) for t in tables.values()):
        raise BadInput(f"{where}: method must hold one table per method, e.g. [method.scale2]")
    base = Path(base)
    specs, externals = {}, {}
    for mid, table in tables.items():
        here = f"{where} [method.{mid}]"
        try:
            check_id(mid, "method id")
        except ValueError as exc:
            raise BadInput(f"{here}: {exc}") from None
        if mid in RESERVED_METHOD_IDS or mid in generators.METHODS:
            raise BadInput(f"{here}: {mid!r} is a built-in method id (reserved: "
                           f"{', '.join(sorted(RESERVED_METHOD_IDS))}); give your method another id")
        check_keys(table, METHOD_KEYS, here)
        kinds = [k for k in METHOD_KINDS if k in table]
        if len(kinds) > 1:
            raise BadInput(f"{here}: give exactly one of callable, base, meshes or images, "
                           f"not {' and '.join(kinds)}")
        label = typed_value(table, "label", str, here, "")
        if "label" in table and not label.strip():
            raise BadInput(f"{here}: label must not be empty")
        register = typed_value(table, "register", bool, here, False)
        if "register" in table and kinds != ["meshes"]:
            raise BadInput(f"{here}: register applies to meshes = \"DIR\" only")
        if kinds and kinds[0] in EXTERNAL_SOURCES:
            kind = kinds[0]
            value = typed_value(table, kind, str, here, None)
            p = Path(value).expanduser()
            p = p if p.is_absolute() else base / p
            if not p.is_dir():
                raise BadInput(f"{here}: {kind} = {value!r}: no such folder ({p})")
            externals[mid] = External(mid, kind, p.resolve(), register, label)
            continue
        spec = {"label": label}
        for key in ("callable", "base"):
            if key in table:
                spec[key] = typed_value(table, key, str, here, None)
        if spec.get("base") in tables and tables[spec["base"]].keys() & set(EXTERNAL_SOURCES):
            raise BadInput(f"{here}: base = {spec['base']!r} is a method of external "
                           f"{'meshes' if 'meshes' in tables[spec['base']] else 'images'}, not a generator")
        specs[mid] = spec
    rows = generators.study_methods(specs, where=where) if specs else {}
    return rows, externals


def config_from_dict(build: dict, *, base=".", where="[build]", study_methods=None, size=None,
                     identities=None, methods=None, method_tables=None, study_where=None) -> BuildConfig:
    """Build a :class:`BuildConfig` from a parsed ``[build]`` table (see :func:`load_config`);
    ``method_tables`` is the study file's top-level ``method`` table.

    The scalar keys are the rows of :data:`BUILD_PARAMS` (read strictly by
    :func:`caristudy_common.params.read_table`); what is written here is what
    ties keys together: the command-line overrides, the identities' default
    (all of ``faces``), the methods against the method tables, the per-method
    parameters against the methods, and ``register`` against ``faces``.
    """
    base = Path(base)
    values = read_table(BUILD_PARAMS, build, where, also=BUILD_TABLE_KEYS)
    rows, externals = _method_tables(method_tables, base=base, where=study_where or where)
    _check_study_methods(study_methods, study_where or where)
    faces = _folder(values, "faces", base, where)
    n = identities if identities is not None else values["identities"]
    if n is None and faces is None:
        n = DEFAULT_IDENTITIES
    if n is not None and not 1 <= n <= MAX_IDENTITIES:
        raise BadInput(f"{where}: identities must be between 1 and {MAX_IDENTITIES}, got {n}")
    if methods is None:
        methods = build.get("methods", study_methods if study_methods is not None else DEFAULT_METHODS)
    methods = _checked_methods(methods, rows, externals, where)
    params = _checked_params(build.get("params", {}), methods, externals, where)
    render = RenderSettings(
        size=size if size is not None else values["size"], yaw=values["yaw"],
        supersample=values["supersample"], background=tuple(values["background"]),
        skin=tuple(values["skin"]), cartoon=_cartoon(build.get("cartoon", {}), where),
        style=values["style"], albedo=values["albedo"], eyes=values["eyes"])
    if values["register"] and faces is None:
        raise BadInput(f"{where}: register = true needs faces = \"DIR\" (the scans to register)")
    return BuildConfig(identities=n, seed=values["seed"], faces=faces,
                       population=_folder(values, "population", base, where),
                       caricatures=_folder(values, "caricatures", base, where),
                       register=values["register"], methods=methods, params=params,
                       method_rows={m: rows[m] for m in methods if m in rows},
                       externals={m: externals[m] for m in methods if m in externals},
                       render=render, source=where)


def _folder(values: dict, key: str, base: Path, where: str) -> Path | None:
    """The folder a ``[build]`` key names (relative to the study file), which must exist."""
    value = values[key]
    if value is None:
        return None
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if not p.is_dir():
        raise BadInput(f"{where}: {key} = {value!r}: no such folder ({p})")
    return p


def _check_study_methods(study_methods, where: str) -> None:
    """A study file's top-level ``methods`` holds at least 2 ids, as the study app asks
    (``[build].methods`` and ``--methods`` may build fewer, e.g. originals only; more
    than 8 is refused with the methods to build, :func:`_checked_methods`)."""
    if isinstance(study_methods, (list, tuple)):
        listed = [m for m in dict.fromkeys(study_methods) if m != ORIGINAL]
        if len(listed) < MIN_STUDY_METHODS:
            raise BadInput(f"{where}: methods lists {len(listed)} method(s); a study has "
                           f"{MIN_STUDY_METHODS} to {MAX_STUDY_METHODS} (besides original)")


def _checked_methods(methods, rows: dict, externals: dict, where: str) -> tuple:
    """The methods to build (without ``original``, each once), every one known."""
    if isinstance(methods, str) or not isinstance(methods, (list, tuple)) \
            or not all(isinstance(m, str) for m in methods):
        raise BadInput(f"{where}: methods must be a list of method ids, got {methods!r}")
    for m in methods:
        if m == ORIGINAL or m in externals:
            continue
        try:
            generators.lookup(m, rows)
        except BadInput as exc:
            raise BadInput(f"{where}: methods: {exc}") from None
    methods = tuple(dict.fromkeys(m for m in methods if m != ORIGINAL))
    if len(methods) > MAX_STUDY_METHODS:
        raise BadInput(f"{where}: methods lists {len(methods)} methods; a set has at most "
                       f"{MAX_STUDY_METHODS} (besides original)")
    return methods


def _checked_params(params, methods: tuple, externals: dict, where: str) -> dict:
    """``[build.params.<method>]``: one table per built generator method."""
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        raise BadInput(f"{where}: params must hold one table per method, e.g. [build.params.sela]")
    stray = [m for m in params if m not in methods]
    if stray:
        raise BadInput(f"{where}: [build.params.{stray[0]}] names a method that is not built "
                       f"(methods: {', '.join(methods) or 'none'})")
    fixed = [m for m in params if m in externals and params[m]]
    if fixed:
        raise BadInput(f"{where}: [build.params.{fixed[0]}]: method {fixed[0]!r} takes its "
                       f"{externals[fixed[0]].kind} from a folder and has no parameters")
    return {m: dict(v) for m, v in params.items()}


def _cartoon(table, where: str) -> Cartoon:
    """``[build.cartoon]``: a table of :data:`CARTOON_PARAMS`, or true / false."""
    if table is False:
        return Cartoon.off()
    if table is True or table == {}:
        return Cartoon()
    if isinstance(table, dict):
        check_keys(table, CARTOON_KEYS, f"{where}.cartoon")
        return Cartoon(**table)
    raise BadInput(f"{where}: cartoon must be a table or true/false, got {table!r}")


_method_tables = method_tables
