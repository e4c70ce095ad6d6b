"""Declared, typed parameters validated in one place.

The caricature methods declare their knobs with :class:`Param`; the study
file and the build table can declare theirs the same way (this module sits in
the floor package so that every part may use it).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from caristudy_common.errors import BadInput
from caristudy_common.tomlfile import check_keys, typed_value


@dataclass(frozen=True)
class Param:
    """One knob of a method.

    name : str; default : value used when the caller omits it
    low, high : inclusive accepted range for numbers (None = unbounded)
    kind : float, int, str or bool; help : one line for --help and the studio
    choices : accepted values for str parameters (None = any)
    """

    name: str
    default: Any
    low: float | None = None
    high: float | None = None
    kind: type = float
    help: str = ""
    choices: tuple | None = None

    def coerce(self, value, method: str):
        """Convert a value (e.g. a string from ``--set``) and check its range."""
        if value is None and self.default is None:
            return None
        try:
            if self.kind is bool and isinstance(value, str):
                if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError(value)
                value = value.lower() in ("1", "true", "yes")
            else:
                value = self.kind(value)
        except (TypeError, ValueError):
            raise BadInput(f"{method}: parameter {self.name}={value!r} is not a valid "
                           f"{self.kind.__name__}") from None
        if self.kind in (int, float):
            if value != value:  # NaN
                raise BadInput(f"{method}: parameter {self.name} must be a number, got NaN")
            if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
                raise BadInput(f"{method}: parameter {self.name}={value} is outside its range "
                               f"[{self.low}, {self.high}]")
        if self.choices is not None and value not in self.choices:
            raise BadInput(f"{method}: parameter {self.name}={value!r} must be one of {list(self.choices)}")
        return value


def resolve(method: str, spec, given: dict) -> dict:
    """Defaults merged with the given values; unknown names and bad values raise BadInput."""
    known = {p.name: p for p in spec}
    unknown = sorted(set(given) - set(known))
    if unknown:
        raise BadInput(f"{method}: unknown parameter {unknown[0]!r}; "
                       f"known: {', '.join(sorted(known)) or '(none)'}")
    return {name: p.coerce(given.get(name, p.default), method) for name, p in known.items()}


def read_value(param: Param, table: dict, where: str):
    """``param``'s value in a parsed TOML ``table`` (a study file, a build
    table), strictly: the value must already be of ``param.kind`` (TOML
    types its values; no conversion, unlike :meth:`Param.coerce` for
    ``--set`` strings), then its range and choices are checked.  A missing
    key gives ``param.default`` unchecked (a default may be None: "not set").

    ``kind`` may also be ``list`` or ``dict`` (a TOML array or table).

    Raises
    ------
    BadInput naming ``where``, the key and the value.
    """
    if param.name not in table:
        return param.default
    value = typed_value(table, param.name, param.kind, where, param.default)
    if param.kind in (int, float):
        if value != value:
            raise BadInput(f"{where}: {param.name} must be a number, got NaN")
        low, high = param.low, param.high
        if (low is not None and value < low) or (high is not None and value > high):
            bound = (f">= {low:g}" if high is None else f"<= {high:g}" if low is None
                     else f"in {low:g}..{high:g}")
            raise BadInput(f"{where}: {param.name!r} must be {bound}, got {value}")
    if param.choices is not None and value not in param.choices:
        raise BadInput(f"{where}: {param.name} must be one of "
                       f"{', '.join(map(repr, param.choices))}, got {value!r}")
    return value


def read_table(spec, table, where: str, *, also=()) -> dict:
    """Every row of ``spec`` read from ``table`` (:func:`read_value`), after
    refusing keys that are neither a row nor in ``also`` (keys other code
    reads); ``{name: value}``."""
    if not isinstance(table, dict):
        raise BadInput(f"{where}: must be a table")
    check_keys(table, {p.name for p in spec} | set(also), where)
    return {p.name: read_value(p, table, where) for p in spec}
