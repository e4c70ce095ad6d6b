"""The caricature methods as the stimulus build sees them.

A build's method is one of:

- a generator row of :mod:`generators.registry`: a built-in (``edfm``,
  ``sela``, ``geo1``, ``geo2``, ``deep``, ``geo``), an installed entry point
  (group ``caristudy.methods``), a study file's ``[method.<id>] callable =
  "package.module:function"`` or a variant ``[method.<id>] base = "<method>"``;
- an external source: ``[method.<id>] meshes = "DIR"`` (one mesh per identity,
  rendered like every generated mesh) or ``images = "DIR"`` (pre-rendered
  images, converted to the set's size), see :mod:`stimuli.external`.

A method may still fail for one build (``deep`` without its trained model):
the build then says which methods it could not produce and why, never skips
them quietly (``stimuli.build`` reports the generator's BadInput per cell).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import generators
from caristudy_common.contract import ALL_METHODS, METHOD_LABELS, ORIGINAL
from caristudy_common.contract import METHODS as CONTRACT_METHODS
from caristudy_common.errors import BadInput

EXTERNAL_SOURCES = ("meshes", "images")
METHODS_FILE = "methods.json"
METHODS_FORMAT = 1

__all__ = ["ALL_METHODS", "CONTRACT_METHODS", "ORIGINAL", "External", "declared_params",
           "resolve_params", "takes_seed", "generator_row", "EXTERNAL_SOURCES", "METHODS_FILE"]


@dataclass(frozen=True)
class External:
    """A method whose shapes or images come from a folder (``[method.<id>]``).

    id : method id; kind : ``meshes`` or ``images``; path : the folder (absolute)
    register : meshes of any topology, registered to the built-in one first
    label : display name (default: the id)
    """

    id: str
    kind: str
    path: Path
    register: bool = False
    label: str = ""

    def describe(self) -> dict:
        out = {"id": self.id, "label": self.label or self.id, "source": self.kind,
               "path": str(self.path), "params": {}}
        if self.kind == "meshes":
            out["register"] = self.register
        return out


def generator_row(method, table: dict | None = None):
    """The generators' row of ``method`` (see :func:`generators.lookup`); BadInput when unknown."""
    return generators.lookup(method, table)


def declared_params(method, table: dict | None = None):
    """``{name: default}`` of a method's parameters, or None when the method is unknown
    (or cannot say, e.g. ``deep`` without its model)."""
    try:
        spec = generators.method_params(generator_row(method, table))
    except BadInput:
        return None
    return {p.name: p.default for p in spec}


def resolve_params(method, given: dict, table: dict | None = None) -> dict:
    """Defaults merged with ``given`` (a ``preset`` entry applies that preset first).

    Unknown names and bad values raise BadInput.  A method that cannot declare
    its parameters (unknown, or ``deep`` without its model) gets the values as
    given; the build then reports the generator's own error for it.
    """
    if declared_params(method, table) is None:
        return dict(given)
    row = generator_row(method, table)
    values = dict(given)
    preset = values.pop("preset", None)
    resolved = generators.resolve_params(row, values, preset)
    return resolved if preset is None else {"preset": preset, **resolved}


def takes_seed(method, table: dict | None = None) -> bool:
    declared = declared_params(method, table)
    return bool(declared) and "seed" in declared


def label_of(method: str) -> str:
    """The paper's label of a built-in method, else the id."""
    return METHOD_LABELS.get(method, "Geo" if method == "geo" else method)
