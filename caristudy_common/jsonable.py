"""Plain JSON types for results that hold numpy (and pandas) values."""
from __future__ import annotations

import math
import sys

import numpy as np


def jsonable(obj):
    """Plain JSON types all the way down: numpy scalars and arrays converted,
    tuples to lists, NaN / infinities / pandas' NA to None, anything else str()."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [jsonable(v) for v in obj.tolist()]
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    pandas = sys.modules.get("pandas")
    if pandas is not None and obj is pandas.NA:
        return None
    return str(obj)
