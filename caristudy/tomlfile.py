"""Reading the project's TOML files (study files, build configs) with errors that name them."""
from __future__ import annotations

import tomllib
from pathlib import Path

from caristudy.errors import BadInput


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
