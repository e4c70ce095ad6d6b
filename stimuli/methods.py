"""The caricature generators as the stimulus build sees them.

``generators`` (another package) exposes ``caricaturize``, ``METHODS``,
``method_params`` and ``quality_flags``.  A generator may be missing (not
written yet, or ``deep`` without its trained model): the build must then say
which methods it could not produce and why, never skip them quietly, so every
lookup here returns the reason instead of raising ImportError.
"""
from __future__ import annotations

import importlib

from caristudy_common.contract import ALL_METHODS, ORIGINAL
from caristudy_common.contract import METHODS as CONTRACT_METHODS
from caristudy_common.errors import BadInput

# A build takes only the contract ids (the study app accepts no other, e.g. not
# the generators' free ``geo``).
__all__ = ["ALL_METHODS", "CONTRACT_METHODS", "ORIGINAL"]


def generators_api():
    """``(module, None)`` or ``(None, reason)`` when the generators' public API is missing."""
    try:
        module = importlib.import_module("generators")
    except Exception as exc:  # an import can fail in many ways; the reason is reported
        return None, f"the generators package cannot be imported ({type(exc).__name__}: {exc})"
    missing = [name for name in ("caricaturize", "quality_flags") if not hasattr(module, name)]
    if missing:
        return None, f"generators does not provide {', '.join(missing)} yet"
    return module, None


def _spec(method: str):
    module, _ = generators_api()
    lookup = getattr(module, "method_params", None) if module is not None else None
    if lookup is None:
        return None
    try:
        return lookup(method)
    except BadInput:
        return None


def declared_params(method: str):
    """``{name: default}`` of a method's parameters, or None when unknown."""
    spec = _spec(method)
    if spec is None:
        return None
    if isinstance(spec, dict):
        return {str(k): getattr(v, "default", v) for k, v in spec.items()}
    return {p.name: p.default for p in spec}


def resolve_params(method: str, given: dict) -> dict:
    """Defaults merged with ``given`` (a ``preset`` entry applies that preset first).

    Checked against the method's declared parameters when it declares them:
    unknown names and bad values raise BadInput.  Without the generators'
    declarations the values pass through as given.
    """
    module, _ = generators_api()
    spec = _spec(method)
    if spec is None:
        return dict(given)
    values = dict(given)
    preset = values.pop("preset", None)
    if hasattr(module, "resolve_params"):
        resolved = module.resolve_params(method, values, preset)
    elif not isinstance(spec, dict) and all(hasattr(p, "coerce") for p in spec):
        from generators.params import resolve

        resolved = resolve(method, spec, values)
    else:
        declared = declared_params(method)
        unknown = sorted(set(values) - set(declared))
        if unknown:
            raise BadInput(f"{method}: unknown parameter {unknown[0]!r}; "
                           f"known: {', '.join(sorted(declared)) or '(none)'}")
        resolved = {**declared, **values}
    return resolved if preset is None else {"preset": preset, **resolved}


def takes_seed(method: str) -> bool:
    declared = declared_params(method)
    return bool(declared) and "seed" in declared
