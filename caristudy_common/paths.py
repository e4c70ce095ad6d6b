"""Where data and outputs go.

Derived data (the built-in face set, population statistics, factorizations,
trained models' caches, rendered images) lives in one cache directory:
``$CARISTUDY_CACHE`` if set, else ``$XDG_CACHE_HOME/caricature-study``, else
``~/.cache/caricature-study``.  Deleting it is always safe.
"""
from __future__ import annotations

import os
from pathlib import Path

CACHE_ENV = "CARISTUDY_CACHE"


def cache_dir(*parts: str) -> Path:
    """Return (and create) a folder inside the cache directory."""
    root = os.environ.get(CACHE_ENV)
    if root:
        base = Path(root)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg) if xdg else Path.home() / ".cache") / "caricature-study"
    path = base.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def writable_folder(path) -> Path:
    """Create ``path`` if needed and check that files can be written there.

    Raises
    ------
    BadInput naming the folder when it cannot be created or written to.
    """
    from caristudy_common.errors import BadInput

    out = Path(path).expanduser()
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise BadInput(f"output folder {str(out)!r} is not writable ({exc.strerror or exc})") from None
    return out


def repo_root() -> Path:
    """The source checkout (where examples/ and docs/ live)."""
    return Path(__file__).resolve().parent.parent
