"""A small in-memory least-recently-used map, safe across threads.

The generators keep costly per-topology results (factorizations, region
models) and the studio keeps caricatures and flags; the studio's server calls
them from several request threads, so every cache holds a lock around its
bookkeeping.  ``get_or_build`` builds outside the lock (a build can take
seconds and may itself use other caches): two threads missing the same key at
once may both build it, and the first stored value wins, so every caller gets
the same object.

The derived-data cache on disk (``caristudy_common.paths.cache_dir``) is shared
by every process of a user (two commands at once, the test suite's parallel
workers): :func:`build_lock` makes the first process that misses a key build
it while the others wait for its file instead of building it too, and
:func:`atomic_savez` writes under a name of the writer's own and moves the
file into place, so no reader ever sees a partial file.
"""
from __future__ import annotations

import contextlib
import os
import threading
from collections import OrderedDict

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no kernel lock, builds may be duplicated
    fcntl = None

_MISSING = object()


class LRUCache:
    """At most ``size`` entries (``None``: unbounded); the least recently used go first."""

    def __init__(self, size: int | None):
        if size is not None and (isinstance(size, bool) or not isinstance(size, int) or size < 1):
            raise ValueError(f"cache size must be a positive integer or None, got {size!r}")
        self.size = size
        self._items: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key, default=None):
        """The value under ``key`` (now the most recently used), or ``default``."""
        with self._lock:
            value = self._items.get(key, _MISSING)
            if value is _MISSING:
                return default
            self._items.move_to_end(key)
            return value

    def put(self, key, value) -> None:
        """Store ``value`` under ``key``, dropping the least recently used beyond ``size``."""
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while self.size is not None and len(self._items) > self.size:
                self._items.popitem(last=False)

    def get_or_build(self, key, build):
        """The value under ``key``, built by ``build()`` (outside the lock) on a miss."""
        value = self.get(key, _MISSING)
        if value is not _MISSING:
            return value
        built = build()
        with self._lock:
            value = self._items.setdefault(key, built)
            self._items.move_to_end(key)
            while self.size is not None and len(self._items) > self.size:
                self._items.popitem(last=False)
            return value

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._items

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


def disk_cached_arrays(path, build, *, compressed: bool = False) -> dict:
    """The arrays cached in the ``.npz`` file ``path``, built by ``build()`` on a miss.

    ``build()`` returns a dict of arrays.  On a miss they are written to a
    temporary file beside ``path`` (moved into place atomically, so a reader
    never sees a half-written file) and then *read back*: a cold cache and a
    warm one hand every caller the same values, dtypes, memory layouts and
    sparse-index orders (a value derived from a freshly built array could
    otherwise differ in the last bits from one derived from the stored copy,
    and with it every key and hash computed downstream).  ``build()`` runs on
    one BLAS thread (:mod:`caristudy_common.threads`), so the file does not
    depend on the number of cores of the machine that built it.

    Returns
    -------
    dict of name -> ndarray, fully loaded (the file is closed).
    """
    from pathlib import Path

    import numpy as np

    from caristudy_common.threads import one_blas_thread

    path = Path(path)
    if not path.exists():
        with build_lock(path):
            if not path.exists():  # not built by another process meanwhile
                with one_blas_thread():  # the same bits whatever the machine's cores
                    arrays = build()
                atomic_savez(path, arrays, compressed=compressed)
    with np.load(path) as d:
        return {k: d[k] for k in d.files}


@contextlib.contextmanager
def build_lock(path):
    """Hold the build lock of the cache file ``path`` (a kernel ``flock`` on
    ``<path>.lock``, so across processes and threads; released when the
    holder exits, also when it is killed).

    The pattern of a cache that several processes may miss at once::

        if not path.exists():
            with build_lock(path):
                if not path.exists():        # another process built it meanwhile
                    atomic_savez(path, build())

    A second process missing the same key waits for the first one's file and
    reads it: the work is done once.  Not re-entrant: a build must not ask
    for its own key.
    """
    from pathlib import Path

    lock = Path(path).with_name(Path(path).name + ".lock")
    with open(lock, "a+b") as f:
        if fcntl is not None:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            if fcntl is not None:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def atomic_savez(path, arrays: dict, *, compressed: bool = False) -> None:
    """``numpy.savez`` of ``arrays`` to ``path``, written under a temporary name
    of this process and thread beside it and then moved into place (a reader
    sees the old file, no file, or the whole new one, never a partial one)."""
    from pathlib import Path

    import numpy as np

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp.npz")
    try:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
