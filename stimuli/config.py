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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from caristudy_common.errors import BadInput
from caristudy_common.tomlfile import check_keys, read_toml, typed_value
from stimuli.cartoon import Cartoon
from stimuli.methods import CONTRACT_METHODS, ORIGINAL
from stimuli.render import RenderSettings

DEFAULT_IDENTITIES = 12
MAX_IDENTITIES = 1000
DEFAULT_METHODS = CONTRACT_METHODS
BUILD_KEYS = {"identities", "seed", "faces", "population", "caricatures", "methods", "size", "yaw",
              "supersample", "background", "skin", "cartoon", "params", "style", "albedo", "eyes",
              "register"}
CARTOON_KEYS = {"blur", "contrast"}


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
                            identities=identities, methods=methods)


def config_from_dict(build: dict, *, base=".", where="[build]", study_methods=None, size=None,
                     identities=None, methods=None) -> BuildConfig:
    """Build a :class:`BuildConfig` from a parsed ``[build]`` table (see :func:`load_config`)."""
    check_keys(build, BUILD_KEYS, where)
    base = Path(base)

    def folder(key):
        value = typed_value(build, key, str, where, None)
        if value is None:
            return None
        p = Path(value).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_dir():
            raise BadInput(f"{where}: {key} = {value!r}: no such folder ({p})")
        return p

    faces = folder("faces")
    n = identities if identities is not None else typed_value(build, "identities", int, where,
                                                         None if faces else DEFAULT_IDENTITIES)
    if n is not None and not 1 <= n <= MAX_IDENTITIES:
        raise BadInput(f"{where}: identities must be between 1 and {MAX_IDENTITIES}, got {n}")

    if methods is None:
        methods = build.get("methods", study_methods if study_methods is not None else DEFAULT_METHODS)
    if isinstance(methods, str) or not isinstance(methods, (list, tuple)) \
            or not all(isinstance(m, str) for m in methods):
        raise BadInput(f"{where}: methods must be a list of method ids, got {methods!r}")
    known = CONTRACT_METHODS
    bad = [m for m in methods if m != ORIGINAL and m not in known]
    if bad:
        raise BadInput(f"{where}: unknown method {bad[0]!r} (methods are {', '.join(known)})")
    methods = tuple(dict.fromkeys(m for m in methods if m != ORIGINAL))

    params = build.get("params", {})
    if not isinstance(params, dict) or not all(isinstance(v, dict) for v in params.values()):
        raise BadInput(f"{where}: params must hold one table per method, e.g. [build.params.sela]")
    stray = [m for m in params if m not in methods]
    if stray:
        raise BadInput(f"{where}: [build.params.{stray[0]}] names a method that is not built "
                       f"(methods: {', '.join(methods) or 'none'})")

    cartoon_table = build.get("cartoon", {})
    if cartoon_table is False:
        cartoon = Cartoon.off()
    elif cartoon_table is True or cartoon_table == {}:
        cartoon = Cartoon()
    elif isinstance(cartoon_table, dict):
        check_keys(cartoon_table, CARTOON_KEYS, f"{where}.cartoon")
        cartoon = Cartoon(**cartoon_table)
    else:
        raise BadInput(f"{where}: cartoon must be a table or true/false, got {cartoon_table!r}")

    defaults = RenderSettings()
    render = RenderSettings(
        size=size if size is not None else typed_value(build, "size", int, where, defaults.size),
        yaw=typed_value(build, "yaw", float, where, defaults.yaw),
        supersample=typed_value(build, "supersample", int, where, defaults.supersample),
        background=tuple(typed_value(build, "background", list, where, list(defaults.background))),
        skin=tuple(typed_value(build, "skin", list, where, list(defaults.skin))),
        cartoon=cartoon,
        style=typed_value(build, "style", str, where, defaults.style),
        albedo=typed_value(build, "albedo", str, where, defaults.albedo),
        eyes=typed_value(build, "eyes", bool, where, defaults.eyes))
    register = typed_value(build, "register", bool, where, False)
    if register and faces is None:
        raise BadInput(f"{where}: register = true needs faces = \"DIR\" (the scans to register)")
    return BuildConfig(identities=n, seed=typed_value(build, "seed", int, where, 0), faces=faces,
                       population=folder("population"), caricatures=folder("caricatures"),
                       register=register, methods=methods, params={m: dict(v) for m, v in params.items()},
                       render=render, source=where)
