"""Seeded sampling of identities and of the stand-in caricature set.

An identity is a parameter vector of the built-in :class:`FaceModel`: macro
values (gender, age, muscle, weight, ethnic mix) and one value per face
modifier.  Its mesh is the template plus the weighted targets, rigidly aligned
(Procrustes) onto the template so that population statistics describe shape,
not head pose, then subdivided.

The caricature set is a documented stand-in (no 3D caricature data set can be
downloaded here), built with rules artists use (Redman 1984): exaggerate the
individual's most distinctive features, give the head one of five head types,
and sometimes enlarge one feature outright.  Blend targets are linear, so
modifier values beyond the normal [-1, 1] range extrapolate smoothly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caristudy_common.errors import BadInput
from generators.faces.face_model import AGES, GENDERS, MUSCLES, RACES, WEIGHTS, FaceModel

MODIFIER_SD = 0.3            # spread of a modifier value in the face population
MODIFIER_LIMIT = 1.0         # normal range of a modifier
ONE_SIDED_PROBABILITY = 0.3  # chance that a one-sided shape (head-oval...) is used
ONE_SIDED_MAX = 0.3
AGE_RANGE = (0.5, 0.8)       # MakeHuman age value: 0.5 = 25 years, 1.0 = 90 years
FEMALE_GENDER = (0.0, 0.15)
MALE_GENDER = (0.85, 1.0)
STUDY_FEMALES, STUDY_MALES = 4, 8   # the paper's 12 identities

# Caricature rules
EXAGGERATED_FEATURES = (3, 7)       # how many of the most distinctive modifiers
EXAGGERATION_FACTOR = (1.5, 3.0)
# Redman's five head types, as anny's head-shape targets (long = rectangular)
HEAD_TYPES = {"oval": "head-oval", "triangular": "head-triangular", "square": "head-square",
              "round": "head-round", "long": "head-rectangular"}
HEAD_TYPE_WEIGHT = (0.6, 1.4)
FEATURE_ENLARGEMENT_PROBABILITY = 0.5
ENLARGEABLE_FEATURES = {
    "nose": ("nose-volume-decr-incr", "nose-scale-vert-decr-incr", "nose-scale-horiz-decr-incr"),
    "lips": ("mouth-upperlip-volume-decr-incr", "mouth-lowerlip-volume-decr-incr"),
    "chin": ("chin-prominent-decr-incr", "chin-height-decr-incr"),
    "mouth": ("mouth-scale-horiz-decr-incr",),
}
ENLARGEMENT_VALUE = (1.2, 2.2)


@dataclass(frozen=True)
class Identity:
    """Parameters of one face: macro values and modifier values."""

    gender: float
    age: float
    muscle: float
    weight: float
    race: tuple          # proportions of RACES, sum 1
    modifiers: np.ndarray  # (P,) values, one per model modifier

    def as_dict(self, model: FaceModel) -> dict:
        return {"gender": self.gender, "age": self.age, "muscle": self.muscle, "weight": self.weight,
                "race": dict(zip(RACES, map(float, self.race))),
                "modifiers": {n: float(v) for n, v in zip(model.modifier_names, self.modifiers) if v}}


def _triangle_weights(value: float, names) -> dict:
    """MakeHuman's blend of three levels (min, average, max) for a value in [0, 1]."""
    if value < 0.5:
        low = (0.5 - value) * 2
        return {names[0]: low, names[1]: 1 - low}
    high = (value - 0.5) * 2
    return {names[1]: 1 - high, names[2]: high}


def macro_weights(identity: Identity, model: FaceModel) -> np.ndarray:
    """(M,) weights of the model's macro targets for an identity."""
    gender = {GENDERS[0]: 1 - identity.gender, GENDERS[1]: identity.gender}
    old = np.clip((identity.age - 0.5) / 0.5, 0.0, 1.0)
    age = {AGES[0]: 1 - old, AGES[1]: old}
    muscle = _triangle_weights(identity.muscle, MUSCLES)
    weight = _triangle_weights(identity.weight, WEIGHTS)
    race = dict(zip(RACES, identity.race))
    out = np.zeros(len(model.macro_names))
    index = {n: i for i, n in enumerate(model.macro_names)}
    for g, wg in gender.items():
        for a, wa in age.items():
            for mu, wm in muscle.items():
                for w, ww in weight.items():
                    out[index[f"universal-{g}-{a}-{mu}-{w}"]] += wg * wa * wm * ww
            for r, wr in race.items():
                out[index[f"{r}-{g}-{a}"]] += wr * wg * wa
    return out


def coarse_vertices(identity: Identity, model: FaceModel) -> np.ndarray:
    """(k, 3) coarse mask of an identity, decimetres, not yet aligned."""
    values = np.asarray(identity.modifiers, dtype=float)
    neg = np.clip(-values, 0, None)
    pos = np.clip(values, 0, None)
    v = model.template + np.tensordot(macro_weights(identity, model), model.macro_targets, axes=1)
    v = v + np.tensordot(neg, model.modifier_neg, axes=1) + np.tensordot(pos, model.modifier_pos, axes=1)
    return v


def procrustes_align(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Rigidly (rotation + translation, no scale) align points onto reference (Kabsch)."""
    from generators.alignment import fit_rigid

    return fit_rigid(points, reference).apply(points)


def identity_vertices(identities, model: FaceModel) -> np.ndarray:
    """Fine, aligned mask vertices (m, n, 3) in metres for a list of identities."""
    coarse = np.stack([procrustes_align(coarse_vertices(i, model), model.template) for i in identities])
    return model.fine(coarse)


def sample_identities(model: FaceModel, n: int, seed: int, *, females: int | None = None) -> list:
    """``n`` seeded identities; ``females`` of them female (default: half, rounded down)."""
    if n < 1:
        raise BadInput(f"number of identities must be at least 1, got {n}")
    females = n // 2 if females is None else females
    if not 0 <= females <= n:
        raise BadInput(f"females must be between 0 and {n}, got {females}")
    rng = np.random.default_rng(seed)
    is_female = np.zeros(n, dtype=bool)
    is_female[rng.choice(n, size=females, replace=False)] = True
    out = []
    one_sided = np.asarray(model.one_sided)
    for female in is_female:
        gender = rng.uniform(*(FEMALE_GENDER if female else MALE_GENDER))
        values = np.clip(rng.normal(0.0, MODIFIER_SD, size=len(model.modifier_names)),
                         -MODIFIER_LIMIT, MODIFIER_LIMIT)
        use = rng.random(len(values)) < ONE_SIDED_PROBABILITY
        values[one_sided] = np.where(use[one_sided], rng.uniform(0, ONE_SIDED_MAX, one_sided.sum()), 0.0)
        out.append(Identity(gender=float(gender), age=float(rng.uniform(*AGE_RANGE)),
                            muscle=float(rng.beta(2, 2)), weight=float(rng.beta(2, 2)),
                            race=tuple(rng.dirichlet([0.8, 0.8, 0.8]).tolist()), modifiers=values))
    return out


def study_identities(model: FaceModel, seed: int = 0, n: int = STUDY_FEMALES + STUDY_MALES) -> list:
    """The study's identities: by default 12, of which 4 female and 8 male."""
    females = round(n * STUDY_FEMALES / (STUDY_FEMALES + STUDY_MALES))
    return sample_identities(model, n, seed, females=females)


def caricature_of(identity: Identity, model: FaceModel, rng: np.random.Generator) -> tuple:
    """Apply the artists' rules to one identity; returns (Identity, rules dict)."""
    names = list(model.modifier_names)
    one_sided = np.asarray(model.one_sided)
    values = np.array(identity.modifiers, dtype=float)
    distinct = np.where(one_sided, 0.0, np.abs(values) / MODIFIER_SD)
    k = int(rng.integers(EXAGGERATED_FEATURES[0], EXAGGERATED_FEATURES[1] + 1))
    top = np.argsort(-distinct)[:k]
    factors = rng.uniform(*EXAGGERATION_FACTOR, size=k)
    values[top] *= factors
    values[one_sided] = 0.0  # the head type replaces the face's own head shape
    head_type = str(rng.choice(list(HEAD_TYPES)))
    values[names.index(HEAD_TYPES[head_type])] = rng.uniform(*HEAD_TYPE_WEIGHT)
    rules = {"exaggerated": {names[i]: float(f) for i, f in zip(top, factors)}, "head_type": head_type}
    if rng.random() < FEATURE_ENLARGEMENT_PROBABILITY:
        feature = str(rng.choice(list(ENLARGEABLE_FEATURES)))
        for mod in ENLARGEABLE_FEATURES[feature]:
            values[names.index(mod)] = max(values[names.index(mod)], rng.uniform(*ENLARGEMENT_VALUE))
        rules["enlarged"] = feature
    caricature = Identity(identity.gender, identity.age, identity.muscle, identity.weight,
                          identity.race, values)
    return caricature, rules


def sample_caricatures(model: FaceModel, n: int, seed: int) -> tuple:
    """``n`` stand-in caricatures of freshly sampled identities; returns (identities, rules)."""
    rng = np.random.default_rng([seed, 1])
    faces = sample_identities(model, n, seed=int(rng.integers(2**31)))
    pairs = [caricature_of(f, model, rng) for f in faces]
    return [p[0] for p in pairs], [p[1] for p in pairs]
