"""Which face the studio shows: a built-in study identity, a mesh of the
``--faces`` folder or an uploaded mesh, and the checks of the page's fields."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from caristudy_common.errors import BadInput

DEFAULT_COUNT = 12           # the study's identities (stimuli.config.DEFAULT_IDENTITIES)
MAX_COUNT = 1000             # stimuli.config.MAX_IDENTITIES
BUILTIN = "builtin"
FOLDER = "folder"
UPLOAD = "upload"


@dataclass(frozen=True)
class IdentityRef:
    """Which face: a built-in identity (``seed``, ``count``, ``index``), a
    mesh of the ``--faces`` folder (``index``) or an uploaded mesh (``name``)."""

    kind: str
    index: int = 0
    seed: int = 0
    count: int = DEFAULT_COUNT
    name: str = ""

    @property
    def key(self) -> str:
        if self.kind == BUILTIN:
            return f"builtin:s{self.seed}:n{self.count}:i{self.index}"
        if self.kind == FOLDER:
            return f"folder:i{self.index}"
        return f"upload:{self.name}"

    def as_dict(self) -> dict:
        if self.kind == BUILTIN:
            return {"kind": BUILTIN, "seed": self.seed, "count": self.count, "index": self.index}
        if self.kind == FOLDER:
            return {"kind": FOLDER, "index": self.index}
        return {"kind": UPLOAD, "name": self.name}


def parse_int(data: dict, key: str, default, low: int, high: int | None = None) -> int:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise BadInput(f"identity {key} must be an integer, got {value!r}")
    try:
        number = int(value)
    except ValueError:
        raise BadInput(f"identity {key} must be an integer, got {value!r}") from None
    if number != float(value) or number < low or (high is not None and number > high):
        bound = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise BadInput(f"identity {key} must be an integer in {bound}, got {value!r}")
    return number


def folder_option(path, option: str):
    if path is None:
        return None
    p = Path(path).expanduser().resolve()
    if not p.is_dir():
        raise BadInput(f"{option} {str(path)!r}: no such folder")
    return p
