"""The caricature generators as the stimulus build sees them.

A method may still fail for one build (``deep`` without its trained model):
the build then says which methods it could not produce and why, never skips
them quietly (``stimuli.build`` reports the generator's BadInput per cell).
"""
from __future__ import annotations

import generators
from caristudy_common.contract import ALL_METHODS, ORIGINAL
from caristudy_common.contract import METHODS as CONTRACT_METHODS
from caristudy_common.errors import BadInput

# A build takes only the contract ids (the study app accepts no other, e.g. not
# the generators' free ``geo``).
__all__ = ["ALL_METHODS", "CONTRACT_METHODS", "ORIGINAL", "declared_params", "resolve_params", "takes_seed"]


def declared_params(method: str):
    """``{name: default}`` of a method's parameters, or None when the method is unknown
    (or cannot say, e.g. ``deep`` without its model)."""
    try:
        spec = generators.method_params(method)
    except BadInput:
        return None
    return {p.name: p.default for p in spec}


def resolve_params(method: str, given: dict) -> dict:
    """Defaults merged with ``given`` (a ``preset`` entry applies that preset first).

    Unknown names and bad values raise BadInput.  A method that cannot declare
    its parameters (unknown, or ``deep`` without its model) gets the values as
    given; the build then reports the generator's own error for it.
    """
    if declared_params(method) is None:
        return dict(given)
    values = dict(given)
    preset = values.pop("preset", None)
    resolved = generators.resolve_params(method, values, preset)
    return resolved if preset is None else {"preset": preset, **resolved}


def takes_seed(method: str) -> bool:
    declared = declared_params(method)
    return bool(declared) and "seed" in declared
