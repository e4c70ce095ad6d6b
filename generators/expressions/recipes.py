"""The six basic expressions as FACS action units, and each action unit as
blend targets of anny's ARKit-style face units.

Action-unit recipes follow the EMFACS prototypes (Ekman & Friesen; see also
Friesen & Ekman 1983 and the prototypes tabulated in Ekman, Friesen & Hager
2002): happiness 6 + 12, sadness 1 + 4 + 15 (+ 17), surprise 1 + 2 + 5 + 26,
fear 1 + 2 + 4 + 5 + 7 + 20 + 26, anger 4 + 5 + 7 + 17 + 23/24, disgust 9 +
10 + 15 + 16.  Intensities (0..1) scale the targets; they were chosen by
looking at the rendered target blends so that each expression is clearly
readable at t = 1 without closing the eyes or tearing the mouth wide open
(anger gets a trace of AU15: anny's lip pressor alone lifts the mouth corners
into something like a smirk).

The targets are anny's ``faceunits01/targets/faceunits/*.target`` (the 52
ARKit blend shapes on the MakeHuman base mesh, CC0): ``Left`` is the
character's left (+x), as in anny's base mesh.
"""
from __future__ import annotations

# Action unit -> (FACS name, {face-unit target: weight}).
ACTION_UNITS: dict[str, tuple[str, dict[str, float]]] = {
    "AU1": ("inner brow raiser", {"browInnerUp": 1.0}),
    "AU2": ("outer brow raiser", {"browOuterUpLeft": 1.0, "browOuterUpRight": 1.0}),
    "AU4": ("brow lowerer", {"browDownLeft": 1.0, "browDownRight": 1.0}),
    "AU5": ("upper lid raiser", {"eyeWideLeft": 1.0, "eyeWideRight": 1.0}),
    "AU6": ("cheek raiser", {"cheekSquintLeft": 1.0, "cheekSquintRight": 1.0}),
    "AU7": ("lid tightener", {"eyeSquintLeft": 1.0, "eyeSquintRight": 1.0}),
    "AU9": ("nose wrinkler", {"noseSneerLeft": 1.0, "noseSneerRight": 1.0}),
    "AU10": ("upper lip raiser", {"mouthUpperUpLeft": 1.0, "mouthUpperUpRight": 1.0}),
    "AU12": ("lip corner puller", {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}),
    "AU15": ("lip corner depressor", {"mouthFrownLeft": 1.0, "mouthFrownRight": 1.0}),
    "AU16": ("lower lip depressor", {"mouthLowerDownLeft": 1.0, "mouthLowerDownRight": 1.0}),
    "AU17": ("chin raiser", {"mouthShrugLower": 1.0}),
    "AU20": ("lip stretcher", {"mouthStretchLeft": 1.0, "mouthStretchRight": 1.0}),
    # ARKit has no separate lip tightener (AU23); mouthPress (AU24, lip
    # pressor) is its closest unit and stands in for both.
    "AU24": ("lip pressor", {"mouthPressLeft": 1.0, "mouthPressRight": 1.0}),
    "AU26": ("jaw drop", {"jawOpen": 1.0}),
}

# Expression -> {action unit: intensity}.
EXPRESSION_RECIPES: dict[str, dict[str, float]] = {
    "happy": {"AU6": 0.8, "AU12": 1.0},
    "sad": {"AU1": 1.0, "AU4": 0.5, "AU15": 1.0, "AU17": 0.5},
    "surprise": {"AU1": 1.0, "AU2": 1.0, "AU5": 0.8, "AU26": 0.45},
    "fear": {"AU1": 1.0, "AU2": 0.7, "AU4": 0.6, "AU5": 1.0, "AU7": 0.3, "AU20": 1.0, "AU26": 0.25},
    "anger": {"AU4": 1.0, "AU5": 0.4, "AU7": 0.8, "AU15": 0.3, "AU17": 0.5, "AU24": 0.7},
    "disgust": {"AU9": 1.0, "AU10": 1.0, "AU15": 0.6, "AU16": 0.4},
}

EXPRESSIONS = tuple(EXPRESSION_RECIPES)
NEUTRAL = "neutral"
# Other names people use for the same expressions.
ALIASES = {"smile": "happy", "happiness": "happy", "joy": "happy", "sadness": "sad",
           "surprised": "surprise", "afraid": "fear", "angry": "anger", "disgusted": "disgust"}


def target_weights(expression: str) -> dict[str, float]:
    """Face-unit target -> weight that makes ``expression`` (canonical name)."""
    weights: dict[str, float] = {}
    for au, intensity in EXPRESSION_RECIPES[expression].items():
        for target, w in ACTION_UNITS[au][1].items():
            weights[target] = weights.get(target, 0.0) + intensity * w
    return weights


def describe(expression: str) -> str:
    """One line: the action units and targets of an expression."""
    parts = [f"{au} {ACTION_UNITS[au][0]} x{i:g}" for au, i in EXPRESSION_RECIPES[expression].items()]
    return f"{expression}: " + ", ".join(parts)
