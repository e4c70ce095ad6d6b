"""Presets: what was tuned in the studio, as the ``[build]`` table of a study TOML.

A preset file is a study TOML holding only ``[build]`` (``stimuli/config.py``):
``caristudy stimuli build --config PRESET --out DIR`` builds exactly the
meshes the studio showed, because it samples the same identities (``seed``,
``identities``, ``faces``) and passes the same parameters
(``[build.params.<method>]``) to ``generators.caricaturize``.  When the studio
was started from a study file (``--config``), the rest of its ``[build]``
table (size, yaw, cartoon, ...) is carried over.
"""
from __future__ import annotations

import datetime as _dt
import os
import re
import tomllib
from pathlib import Path

import tomli_w

from caristudy_common.errors import BadInput

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
SUFFIX = ".toml"
# keys the studio decides; everything else of a --config [build] table is kept
TUNED_KEYS = ("identities", "seed", "faces", "population", "caricatures", "methods", "params")


def check_name(name) -> str:
    """A preset name usable as a file name (letters, digits, ``_ . -``)."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name) or name.endswith(SUFFIX):
        raise BadInput(f"preset name {name!r}: use 1-64 letters, digits, '_', '.' or '-' "
                       "(starting with a letter or digit, without .toml)")
    return name


def build_table(*, methods, params: dict, seed: int, identities: int | None, faces=None,
                population=None, caricatures=None, base: dict | None = None) -> dict:
    """The ``[build]`` table of a preset.

    Parameters
    ----------
    methods : method ids to build (``original`` is always built)
    params : {method: {name: value}} given to caricaturize (only for ``methods``)
    seed, identities : which identities (built-in sample, or the first of ``faces``)
    faces, population, caricatures : folders (written as absolute paths)
    base : a ``[build]`` table whose other keys (size, yaw, cartoon...) are kept
    """
    methods = list(dict.fromkeys(m for m in methods if m != "original"))
    if not methods:
        raise BadInput("a preset needs at least one method")
    table = {k: v for k, v in (base or {}).items() if k not in TUNED_KEYS}
    table["seed"] = int(seed)
    if identities is not None:
        table["identities"] = int(identities)
    for key, folder in (("faces", faces), ("population", population), ("caricatures", caricatures)):
        if folder is not None:
            table[key] = str(Path(folder).resolve())
    table["methods"] = methods
    table["params"] = {m: {k: _toml_value(m, k, v) for k, v in sorted((params.get(m) or {}).items())}
                       for m in methods if params.get(m)}
    return table


def _toml_value(method, name, value):
    if isinstance(value, (bool, int, float, str)):
        return value
    raise BadInput(f"{method}: parameter {name}={value!r} cannot be written to a preset "
                   "(numbers, strings and booleans only)")


def write_preset(folder, name: str, table: dict, *, overwrite: bool = False, note: str = "") -> Path:
    """Write ``folder/name.toml`` and check that ``caristudy stimuli build`` accepts it.

    The file is written to a temporary name, read back with
    :func:`stimuli.config.load_config` (and each method's parameters checked
    against the generators), and only then renamed: a rejected preset never
    replaces a good one.

    Raises
    ------
    BadInput for a bad name, an existing file without ``overwrite``, or a
    table the build would refuse (its message names the key).
    """
    from stimuli.config import load_config
    from stimuli.methods import resolve_params

    check_name(name)
    folder = Path(folder).expanduser()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}{SUFFIX}"
    if path.exists() and not overwrite:
        raise BadInput(f"preset {name!r} exists ({path}); tick 'overwrite' to replace it")
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    header = (f"# Caricature studio preset {name!r}, saved {stamp}.{(' ' + note) if note else ''}\n"
              f"# Build exactly what was tuned with:\n"
              f"#   caristudy stimuli build --config {path.resolve()} --out DIR\n")
    text = header + tomli_w.dumps({"build": table})
    tmp = folder / f".{name}.{os.getpid()}.tmp"
    tmp.write_text(text, encoding="utf-8")
    try:
        config = load_config(tmp)
        for method in config.methods:
            resolve_params(method, config.params.get(method, {}))
    except BadInput as exc:
        tmp.unlink()
        raise BadInput(f"the preset would not build: {exc}") from None
    os.replace(tmp, path)
    return path


def list_presets(folder) -> list:
    """Names of the presets in ``folder`` (sorted)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob(f"*{SUFFIX}") if NAME_PATTERN.match(p.stem))


def read_preset(folder, name: str) -> dict:
    """The ``[build]`` table of a saved preset (for the page to restore its knobs)."""
    path = Path(folder) / f"{check_name(name)}{SUFFIX}"
    return read_build_table(path)


def read_build_table(path) -> dict:
    """The raw ``[build]`` table of a study TOML file (after the build has validated it)."""
    from stimuli.config import load_config

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no preset or study file {str(path)!r}")
    load_config(path)  # the build's own validation, with its messages
    with path.open("rb") as fh:
        return dict(tomllib.load(fh).get("build", {}))
