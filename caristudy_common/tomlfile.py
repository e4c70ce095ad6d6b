"""Reading the project's TOML files (study files, build configs) with errors that name them."""
from __future__ import annotations

import tomllib
from pathlib import Path

from caristudy_common.errors import BadInput


def read_toml(path, what: str) -> dict:
    """Parse a TOML file; ``what`` names it in errors (e.g. "study file").

    Raises
    ------
    BadInput when the file does not exist or is not valid TOML.
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise BadInput(f"{what} {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"{what} {str(path)!r} is not valid TOML: {exc}") from None


def typed_value(table: dict, key: str, kind, where: str, default):
    """``table[key]`` checked to be of ``kind`` (a type or a tuple of types), or ``default``.

    An integer is accepted where a float is asked for (TOML writes ``2`` for
    ``2.0``); a bool is never an integer.

    Raises
    ------
    BadInput naming ``where``, the key and the value when the type is wrong.
    """
    if key not in table:
        return default
    value = table[key]
    ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise BadInput(f"{where}: {key!r} must be {name}, got {value!r}")
    return value


def check_keys(table: dict, allowed, where: str) -> None:
    """Raise BadInput naming ``where`` and every key of ``table`` not in ``allowed``."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(map(repr, unknown))} "
                       f"(allowed: {', '.join(sorted(allowed))})")
