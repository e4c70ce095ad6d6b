"""Strength sweeps of an expression: the meshes of an animation (paper Fig. 11).

A continuous sweep of the strength t animates an expression: t from 0
(neutral) through 1 (the expression) to ``t_max`` (its exaggeration).  The
frames are rendered and written by ``stimuli.animation``.
"""
from __future__ import annotations

import numpy as np

from caristudy_common.errors import BadInput
from generators.expressions.fdt import MAX_STRENGTH, canonical_expression, check_strength, express

DEFAULT_FRAMES = 16
DEFAULT_T_MAX = 1.5
MAX_FRAMES = 240


def strengths(t_max: float = DEFAULT_T_MAX, n_frames: int = DEFAULT_FRAMES) -> np.ndarray:
    """Evenly spaced strengths from 0 to ``t_max`` inclusive."""
    t_max = check_strength(t_max)
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or not 2 <= n_frames <= MAX_FRAMES:
        raise BadInput(f"number of frames must be an integer in [2, {MAX_FRAMES}], got {n_frames!r}")
    if t_max <= 0:
        raise BadInput(f"the animation's largest strength must be above 0 (up to {MAX_STRENGTH}), got {t_max}")
    return np.linspace(0.0, t_max, int(n_frames))


def expression_frames(vertices, expression: str, *, t_max: float = DEFAULT_T_MAX,
                      n_frames: int = DEFAULT_FRAMES, face_set=None) -> tuple:
    """Meshes of a strength sweep; returns (strengths (k,), list of (n, 3) arrays)."""
    expression = canonical_expression(expression)
    ts = strengths(t_max, n_frames)
    return ts, [express(vertices, expression, t, face_set=face_set) for t in ts]
