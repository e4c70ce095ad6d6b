"""Declared, typed parameters validated in one place.

The caricature methods declare their knobs with :class:`Param`; the study
file and the build table can declare theirs the same way (this module sits in
the floor package so that every part may use it).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from caristudy_common.errors import BadInput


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
