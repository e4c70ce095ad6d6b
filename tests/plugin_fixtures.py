"""A lab's own method as the tests install it: a plugin module on sys.path, a
dist-info declaring an entry point, examples/plugin_method as if pip-installed.
Shared by tests/generators/test_method_table.py and tests/stimuli/test_own_methods.py
(each wraps these in fixtures of the scope it needs)."""
from __future__ import annotations

import sys
import uuid
from pathlib import Path

from caristudy_common.contract import METHOD_ENTRY_POINT_GROUP

ROOT = Path(__file__).resolve().parent.parent
#: examples/plugin_method: the package caristudy_scale2, method scale2
PLUGIN_ROOT = ROOT / "examples" / "plugin_method"
SCALE2_TARGET = "caristudy_scale2.method:caricaturize"
SCALE2_MODULES = ("caristudy_scale2.method", "caristudy_scale2")

#: a lab's method module: the input moved towards the mean face
PLUGIN_SOURCE = '''
"""Halfway to the mean face."""
import numpy as np

from generators.params import Param

SUMMARY = "halfway to the mean face (test plugin)"
PARAMS = (Param("weight", 0.5, 0.0, 1.0, help="share of the way to the mean face"),)


def caricaturize(vertices, *, face_set, weight=0.5):
    v = np.asarray(vertices, float)
    mean = face_set.stats.mean
    return v + weight * ((mean - mean.mean(axis=0)) - (v - v.mean(axis=0)))
'''


def write_plugin_module(folder: Path, prefix: str = "lab_method") -> tuple:
    """Write :data:`PLUGIN_SOURCE` as a module of a fresh name (``prefix_<8 hex>``) in
    ``folder``; returns (module name, path).  Put ``folder`` on sys.path to import it
    and :func:`forget_modules` it afterwards."""
    name = f"{prefix}_{uuid.uuid4().hex[:8]}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.py"
    path.write_text(PLUGIN_SOURCE)
    return name, path


def write_entry_point(folder: Path, name: str, value: str, dist: str = "lab_plugin") -> Path:
    """A minimal installed distribution (dist-info) declaring one method entry point."""
    info = folder / f"{dist}-0.1.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{METHOD_ENTRY_POINT_GROUP}]\n{name} = {value}\n")
    return info


def forget_modules(*names: str) -> None:
    """Drop imported plugin modules, so that no later test sees them."""
    for name in names:
        sys.modules.pop(name, None)
