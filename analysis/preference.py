"""A preference model of study participants, for simulated studies.

Used by ``caristudy simulate`` (synthetic CSVs, or participants driven through
the live server) and by the power analysis.  Rankings follow a Plackett-Luce
model: a participant ranks the methods by sampling without replacement with
probabilities proportional to ``worth`` (multiplied by per-participant noise);
Likert scores are a rounded, clipped normal around a per-method, per-statement
mean.  Every draw takes a ``numpy.random.Generator`` so that runs are seeded.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from caristudy.errors import BadInput

METHODS = ("edfm", "sela", "geo1", "geo2", "deep")
STATEMENTS = ("identity", "expected", "like")
LIKERT_MIN, LIKERT_MAX = 1, 5


@dataclass(frozen=True)
class PreferenceModel:
    """Plackett-Luce worths for rankings and Likert means per method.

    Parameters
    ----------
    worth : mapping method -> positive float
        Plackett-Luce worth; equal worths mean no preference.
    likert_mean : mapping statement -> mapping method -> float in [1, 5]
        Mean Likert score; methods missing from a statement default to 3.
    participant_sd : float
        Standard deviation of a participant's log-worth deviation (individual taste).
    likert_sd : float
        Standard deviation of a Likert answer around its mean.
    """

    worth: Mapping[str, float] = field(default_factory=lambda: {m: 1.0 for m in METHODS})
    likert_mean: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    participant_sd: float = 0.3
    likert_sd: float = 0.9

    def __post_init__(self):
        for method, w in self.worth.items():
            if not np.isfinite(w) or w <= 0:
                raise BadInput(f"worth of method {method!r} must be a positive number, got {w!r}")
        for statement, means in self.likert_mean.items():
            for method, mu in means.items():
                if not LIKERT_MIN <= mu <= LIKERT_MAX:
                    raise BadInput(
                        f"Likert mean of {method!r} for {statement!r} must be in [1, 5], got {mu!r}")
        if self.participant_sd < 0 or self.likert_sd < 0:
            raise BadInput("participant_sd and likert_sd must be non-negative")

    @classmethod
    def uniform(cls, methods: Sequence[str] = METHODS) -> "PreferenceModel":
        """No preference at all (the null hypothesis)."""
        return cls(worth={m: 1.0 for m in methods})

    @classmethod
    def planted(cls, preferred: str, strength: float = 2.0,
                methods: Sequence[str] = METHODS) -> "PreferenceModel":
        """One method preferred: its worth is ``strength`` times the others'."""
        if preferred not in methods:
            raise BadInput(f"preferred method {preferred!r} is not one of {list(methods)}")
        worth = {m: (strength if m == preferred else 1.0) for m in methods}
        likert = {s: {preferred: 3.8} for s in STATEMENTS}
        return cls(worth=worth, likert_mean=likert)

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
        """Sample one Likert score in 1..5."""
        mu = self.likert_mean.get(statement, {}).get(method, 3.0)
        score = int(np.rint(rng.normal(mu, self.likert_sd)))
        return int(np.clip(score, LIKERT_MIN, LIKERT_MAX))
