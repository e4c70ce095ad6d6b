"""One BLAS thread wherever the bits of a result must not depend on the machine.

OpenBLAS splits a matrix product differently for another thread count and adds
the partial sums in another order, so the last bits of a result depend on how
many cores the machine has (or ``OPENBLAS_NUM_THREADS``).  Measured: 16 of the
built-in population's 1,000 faces differ by up to 1.8e-15 between one and two
threads, and from them every EDFM, Sela and Geo caricature, quality figure,
generation key and mesh hash.  Derived data (:func:`caristudy_common.cache.
disk_cached_arrays`), the caricatures and their quality flags are therefore
computed on one BLAS thread: two labs with different machines build the same
bytes (given the same CPU kernels and library versions).
"""
from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache

from threadpoolctl import ThreadpoolController


@contextmanager
def one_blas_thread():
    """Run the block (or, as ``@one_blas_thread()``, the function) on one BLAS thread.

    The previous limits come back on exit.  The cost is small where it is used:
    the caricature methods' products are vector-sized, and the one large one
    (the population's PCA, once per cold cache) took 16 s instead of 12.5 s of
    a 2-core machine for the whole face set.

    >>> import numpy as np
    >>> with one_blas_thread():
    ...     float(np.ones(3) @ np.ones(3))
    3.0
    """
    with _controller().limit(limits=1, user_api="blas"):
        yield


@lru_cache(maxsize=1)
def _controller() -> ThreadpoolController:
    """The loaded BLAS libraries, listed once: a limit through it costs ~12 us,
    ``threadpool_limits`` lists them anew on every call (~1 ms, on every
    caricature).  numpy's and scipy's OpenBLAS (two libraries) are loaded
    first so that both are listed."""
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401

    return ThreadpoolController()
