"""A preference model of study participants, for simulated studies.

Used by ``caristudy simulate`` (synthetic CSVs, or participants driven through
the live server) and by the power analysis.  Rankings follow a Plackett-Luce
model: a participant ranks the methods by sampling without replacement with
probabilities proportional to ``worth`` (multiplied by per-participant noise);
Likert scores are a rounded normal around a per-method, per-statement mean,
clipped to the scale 1..``points`` (5 by default, the paper's).  Every draw takes
a ``numpy.random.Generator`` so that runs are seeded.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from analysis.constants import LIKERT_MAX, LIKERT_MIN, METHODS, STATEMENTS
from caristudy_common.contract import MAX_SCALE_POINTS, MIN_SCALE_POINTS, check_id
from caristudy_common.errors import BadInput

#: The paper's scale and the planted preference's Likert mean on it.
PAPER_POINTS = LIKERT_MAX - LIKERT_MIN + 1
_PLANTED_MEAN = 3.8

__all__ = ["PreferenceModel", "METHODS", "STATEMENTS", "LIKERT_MIN", "LIKERT_MAX"]


@dataclass(frozen=True)
class PreferenceModel:
    """Plackett-Luce worths for rankings and Likert means per method.

    Parameters
    ----------
    worth : mapping method -> positive float
        Plackett-Luce worth; equal worths mean no preference.
    likert_mean : mapping statement -> mapping method -> float in [1, points]
        Mean Likert score; methods missing from a statement default to the
        scale's midpoint (3 on 5 points).
    participant_sd : float
        Standard deviation of a participant's log-worth deviation (individual taste).
    likert_sd : float
        Standard deviation of a Likert answer around its mean.
    points : int
        Points of the Likert scale (scores 1..points; 2-11).
    """

    worth: Mapping[str, float] = field(default_factory=lambda: {m: 1.0 for m in METHODS})
    likert_mean: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    participant_sd: float = 0.3
    likert_sd: float = 0.9
    points: int = PAPER_POINTS

    def __post_init__(self):
        if isinstance(self.points, bool) or not isinstance(self.points, (int, np.integer)) \
                or not MIN_SCALE_POINTS <= self.points <= MAX_SCALE_POINTS:
            raise BadInput(f"points must be an integer from {MIN_SCALE_POINTS} to "
                           f"{MAX_SCALE_POINTS}, got {self.points!r}")
        for method, w in self.worth.items():
            if not np.isfinite(w) or w <= 0:
                raise BadInput(f"worth of method {method!r} must be a positive number, got {w!r}")
        for statement, means in self.likert_mean.items():
            for method, mu in means.items():
                if not LIKERT_MIN <= mu <= self.points:
                    raise BadInput(f"Likert mean of {method!r} for {statement!r} must be in "
                                   f"[1, {self.points}], got {mu!r}")
        if self.participant_sd < 0 or self.likert_sd < 0:
            raise BadInput("participant_sd and likert_sd must be non-negative")

    @classmethod
    def uniform(cls, methods: Sequence[str] = METHODS) -> "PreferenceModel":
        """No preference at all (the null hypothesis)."""
        return cls(worth={m: 1.0 for m in methods})

    @property
    def midpoint(self) -> float:
        """The scale's middle score, the Likert mean of a method the model says nothing of."""
        return (self.points + 1) / 2

    @classmethod
    def planted(cls, preferred: str, strength: float = 2.0,
                methods: Sequence[str] = METHODS, statements: Sequence[str] = STATEMENTS,
                points: int = PAPER_POINTS) -> "PreferenceModel":
        """One method preferred: its worth is ``strength`` times the others', and its
        Likert mean is 3.8 on 5 points (the same share of the scale, 1 + 0.7 (points - 1),
        on another scale) while the others sit at the midpoint."""
        if preferred not in methods:
            raise BadInput(f"preferred method {preferred!r} is not one of {list(methods)}")
        worth = {m: (strength if m == preferred else 1.0) for m in methods}
        mean = _PLANTED_MEAN if points == PAPER_POINTS else \
            1 + (_PLANTED_MEAN - 1) / (PAPER_POINTS - 1) * (points - 1)
        likert = {s: {preferred: mean} for s in statements}
        return cls(worth=worth, likert_mean=likert, points=points)

    @classmethod
    def from_mapping(cls, mapping: Mapping, where: str = "model") -> "PreferenceModel":
        """A model from a dict such as a parsed TOML file.

        Keys: ``worth`` (method -> worth), ``likert_mean`` (statement -> method
        -> mean), ``participant_sd``, ``likert_sd``, ``points`` (the scale, default
        5); unknown keys, and method or statement names that are not ids, are
        errors naming them.  The paper's five methods get worth 1 unless given.
        """
        known = {"worth", "likert_mean", "participant_sd", "likert_sd", "points"}
        unknown = sorted(set(mapping) - known)
        if unknown:
            raise BadInput(f"{where}: unknown key(s) {unknown} (known: {sorted(known)})")
        worth = dict(mapping.get("worth", {}))

        def valid(value, what):
            try:
                return check_id(value, what)
            except ValueError as exc:
                raise BadInput(f"{where}: {exc}") from None

        for m in worth:
            valid(m, "method id in worth")
        likert = {}
        for s, means in dict(mapping.get("likert_mean", {})).items():
            valid(s, "statement id in likert_mean")
            if not isinstance(means, Mapping):
                raise BadInput(f"{where}: likert_mean.{s} must be a table method -> mean")
            for m in means:
                valid(m, f"method id in likert_mean.{s}")
            likert[s] = {m: float(v) for m, v in means.items()}
        kw = {}
        if "points" in mapping:
            kw["points"] = mapping["points"]
        for key in ("participant_sd", "likert_sd"):
            if key in mapping:
                v = mapping[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise BadInput(f"{where}: {key} must be a number, got {v!r}")
                kw[key] = float(v)
        try:
            full = {m: float(worth.get(m, 1.0)) for m in METHODS}
            full.update({m: float(w) for m, w in worth.items()})
        except (TypeError, ValueError):
            raise BadInput(f"{where}: worths must be numbers, got {worth!r}") from None
        return cls(worth=full, likert_mean=likert, **kw)

    @classmethod
    def from_toml(cls, path) -> "PreferenceModel":
        """A model from a TOML file (see :meth:`from_mapping`); a ``[model]`` table is used if present."""
        import tomllib
        from pathlib import Path
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise BadInput(f"{path}: model file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise BadInput(f"{path}: not valid TOML ({exc})") from None
        return cls.from_mapping(doc.get("model", doc), where=str(path))

    def to_mapping(self) -> dict:
        """The model as plain data (inverse of :meth:`from_mapping`); ``points`` only
        when the scale is not the paper's 5 points."""
        out = {"worth": {m: float(w) for m, w in self.worth.items()},
               "likert_mean": {s: {m: float(v) for m, v in d.items()}
                               for s, d in self.likert_mean.items()},
               "participant_sd": float(self.participant_sd), "likert_sd": float(self.likert_sd)}
        if self.points != PAPER_POINTS:
            out["points"] = int(self.points)
        return out

    def sample_ranks(self, n_participants: int, n_trials: int, methods: Sequence[str],
                     rng: np.random.Generator) -> np.ndarray:
        """Rankings of many participants at once (vectorised :meth:`rank`).

        Each participant draws individual worths (as :meth:`participant_worths`)
        and ranks ``n_trials`` times by the Gumbel trick.

        Returns
        -------
        ndarray of int, shape (n_participants, n_trials, len(methods))
            Rank of each method (1 = best).
        """
        k = len(methods)
        base = np.log(np.array([self.worth.get(m, 1.0) for m in methods], dtype=float))
        logw = base + rng.normal(0.0, self.participant_sd, size=(n_participants, 1, k))
        keys = logw + rng.gumbel(size=(n_participants, n_trials, k))
        order = np.argsort(-keys, axis=-1)
        ranks = np.empty_like(order)
        np.put_along_axis(ranks, order, np.arange(1, k + 1), axis=-1)
        return ranks

    def sample_likert(self, n_participants: int, methods: Sequence[str],
                      statements: Sequence[str], rng: np.random.Generator) -> np.ndarray:
        """Likert scores of many participants at once (vectorised :meth:`likert`).

        Returns
        -------
        ndarray of int, shape (n_participants, len(methods), len(statements))
        """
        mu = np.array([[self.likert_mean.get(s, {}).get(m, self.midpoint) for s in statements]
                       for m in methods], dtype=float)
        scores = np.rint(rng.normal(mu, self.likert_sd, size=(n_participants,) + mu.shape))
        return np.clip(scores, LIKERT_MIN, self.points).astype(int)

    def participant_worths(self, methods: Sequence[str], rng: np.random.Generator) -> dict:
        """One participant's own worths (the model's, with individual noise)."""
        base = np.array([self.worth.get(m, 1.0) for m in methods], dtype=float)
        noise = rng.normal(0.0, self.participant_sd, size=len(methods))
        return dict(zip(methods, base * np.exp(noise)))

    def rank(self, methods: Sequence[str], rng: np.random.Generator,
             worths: Mapping[str, float] | None = None) -> dict:
        """Sample one ranking; returns method -> rank (1 = best)."""
        worths = worths or {m: self.worth.get(m, 1.0) for m in methods}
        w = np.array([worths[m] for m in methods], dtype=float)
        # Plackett-Luce by the Gumbel trick: sort log-worth + Gumbel noise.
        keys = np.log(w) + rng.gumbel(size=len(methods))
        order = np.argsort(-keys)
        return {methods[i]: r + 1 for r, i in enumerate(order)}

    def likert(self, method: str, statement: str, rng: np.random.Generator) -> int:
        """Sample one Likert score in 1..points."""
        mu = self.likert_mean.get(statement, {}).get(method, self.midpoint)
        # round() rounds half to even, as np.rint does; scalar NumPy calls cost
        # the live simulator ~50 us a score
        score = round(float(rng.normal(mu, self.likert_sd)))
        return min(max(score, LIKERT_MIN), self.points)
