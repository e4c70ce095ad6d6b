"""The caricature generators as the stimulus build sees them.

``generators`` (another package) exposes ``caricaturize``, ``METHODS``,
``method_params`` and ``quality_flags``.  A generator may be missing (not
written yet, or ``deep`` without its trained model): the build must then say
which methods it could not produce and why, never skip them quietly, so every
lookup here returns the reason instead of raising ImportError.
"""
from __future__ import annotations

import importlib

from caristudy.errors import BadInput

ORIGINAL = "original"
#: The contract ids of ../shared/DESIGN.md, in the paper's order.
CONTRACT_METHODS = ("edfm", "sela", "geo1", "geo2", "deep")
ALL_METHODS = (ORIGINAL,) + CONTRACT_METHODS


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


def known_methods() -> tuple:
    """Method ids a build may ask for (the generators' list when it exists)."""
    module, _ = generators_api()
    listed = tuple(getattr(module, "METHODS", ()) or ()) if module is not None else ()
    return tuple(dict.fromkeys(CONTRACT_METHODS + tuple(m for m in listed if m != ORIGINAL)))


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
    """Defaults merged with ``given``, checked against the method's declared
    parameters when it declares them (unknown names and bad values raise BadInput)."""
    spec = _spec(method)
    if spec is None:
        return dict(given)
    if not isinstance(spec, dict) and all(hasattr(p, "coerce") for p in spec):
        from generators.params import resolve

        return resolve(method, spec, given)
    declared = declared_params(method)
    unknown = sorted(set(given) - set(declared))
    if unknown:
        raise BadInput(f"{method}: unknown parameter {unknown[0]!r}; "
                       f"known: {', '.join(sorted(declared)) or '(none)'}")
    return {**declared, **given}


def takes_seed(method: str) -> bool:
    declared = declared_params(method)
    return bool(declared) and "seed" in declared
