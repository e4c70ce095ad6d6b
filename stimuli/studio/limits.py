"""The thresholds behind ``generators.quality_flags``'s ``ok``, for the page.

The studio colours each flag with the very limits the quality flags judge
with, read from :mod:`generators.quality` by name (a threshold that is
renamed or removed there fails here, loudly, instead of leaving the page on a
guess).
"""
from __future__ import annotations

from generators import quality

# page key -> the flags' threshold
LIMITS = {
    "flipped_area_fraction": "MAX_FLIPPED_AREA_FRACTION",
    "new_self_intersections_per_triangle": "MAX_NEW_SELF_INTERSECTIONS",
    "scale_drift": "MAX_SCALE_DRIFT",
    "log_area_ratio_spread": "MAX_LOG_AREA_SPREAD",
    "fixed_tolerance": "FIXED_TOLERANCE",
}


def quality_limits() -> dict:
    """``{page key: threshold}`` of every limit in ``quality_flags``'s ``ok``."""
    return {key: float(getattr(quality, name)) for key, name in LIMITS.items()}
