"""The ``>>>`` examples of the public entry points run as doctests (issue 32), so
that an example in a docstring cannot go stale: the method registry's and
EDFM's ``caricaturize``, the statistics of :mod:`analysis.stats`,
``register_scan`` and its options.

A module is listed here when it gains examples; the test fails when a listed
module has none (an example removed by mistake) or when any example fails.
"""
from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = (
    "generators.registry",
    "generators.edfm",
    "generators.registration",
    "analysis.stats",
    "caristudy_common.threads",
    "generators.photo.ridge",
)


@pytest.mark.parametrize("name", MODULES)
def test_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             report=True, verbose=False)
    assert result.attempted > 0, f"{name} has no >>> examples"
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (see above)"
