"""Simulated pairwise answers from known scores (``caristudy simulate --task
pairwise``, ``caristudy power --task pairwise``).

The observer model is the benchmark's (benchmarks/pairwise.py, docs/pairwise.md):
a method's true score ``s_m`` in JOD, the same for every identity unless
``identity_sd`` spreads it; a per-observer taste bias ``b_om ~ N(0, bias_sd^2)``;
an answer picks the left one with probability ``Phi((s_l + b_l - s_r - b_r) /
1.4826)`` (Thurstone Case V: 1 JOD = 75 %).  Pairs: every pair of every
identity (``full``) or ``pairs`` of them per participant (``random``), each
shown in a random left/right order; response times log-normal around
``rt_median_ms`` (3 s: the benchmark's assumed time per 2AFC answer).
"""
from __future__ import annotations

from datetime import datetime, timedelta, timezone
from itertools import combinations

import numpy as np
import pandas as pd
from scipy.special import ndtr

from caristudy_common.contract import PAIRWISE_COLUMNS
from caristudy_common.errors import BadInput

SIGMA = 1.4826
RT_MEDIAN_MS = 3000


def simulate_pairwise(scores: dict, participants: int, identities: int = 12, pairs=None,
                      bias_sd: float = 0.3, identity_sd: float = 0.0, seed: int = 0) -> dict:
    """Tables of a simulated pairwise study: ``{"pairwise", "participants",
    "rankings", "likert"}`` (the last two empty: the export's files of a study
    whose Part 1 is pairwise and that has no Part 2).

    Parameters
    ----------
    scores : {method: true score in JOD}
    participants, identities : int
    pairs : int or None
        Answers per participant, a random sample of the pairs; None: every pair
        of every identity (``full``).
    bias_sd, identity_sd : float
        Per-observer taste bias and per-identity spread of the scores (JOD).
    seed : int
    """
    methods = list(scores)
    if len(methods) < 2:
        raise BadInput(f"a pairwise simulation needs at least 2 methods, got {methods}")
    if participants < 1 or identities < 1:
        raise BadInput(f"participants and identities must be >= 1, got {participants}, {identities}")
    all_pairs = [(i, a, b) for i in range(identities) for a, b in combinations(range(len(methods)), 2)]
    if pairs is not None and not 1 <= pairs <= len(all_pairs):
        raise BadInput(f"pairs must be in 1..{len(all_pairs)} ({identities} identities x "
                       f"{len(methods)} methods), got {pairs}")
    rng = np.random.default_rng(seed)
    s = np.array([scores[m] for m in methods], dtype=float)
    truth = s[None, :] + rng.normal(0, identity_sd, (identities, len(methods)))
    rows, people = [], []
    t0 = datetime(2026, 1, 5, 9, 0, tzinfo=timezone.utc)
    for p in range(participants):
        pid = f"P{p + 1:05d}"
        bias = rng.normal(0, bias_sd, len(methods))
        chosen_pairs = ([all_pairs[j] for j in rng.permutation(len(all_pairs))] if pairs is None
                        else [all_pairs[j] for j in rng.choice(len(all_pairs), pairs, replace=False)])
        start = t0 + timedelta(minutes=7 * p)
        total = 0
        for t, (i, a, b) in enumerate(chosen_pairs, start=1):
            if rng.random() < 0.5:
                a, b = b, a
            q = truth[i] + bias
            left_wins = rng.random() < ndtr((q[a] - q[b]) / SIGMA)
            rt = int(np.clip(rng.lognormal(np.log(RT_MEDIAN_MS), 0.4), 300, 60000))
            total += rt
            rows.append((pid, t, f"id{i + 1:02d}", methods[a], methods[b],
                         methods[a] if left_wins else methods[b], rt))
        people.append({"participant": pid, "status": "completed",
                       "started_at": start.strftime("%Y-%m-%dT%H:%M:%SZ"),
                       "completed_at": (start + timedelta(milliseconds=total + 30000))
                       .strftime("%Y-%m-%dT%H:%M:%SZ"), "age": int(rng.integers(18, 70)),
                       "gender": ""})
    from caristudy_common.contract import (LIKERT_COLUMNS, PARTICIPANTS_COLUMNS,
                                           RANKINGS_COLUMNS)
    return {"pairwise": pd.DataFrame(rows, columns=list(PAIRWISE_COLUMNS)),
            "participants": pd.DataFrame(people, columns=list(PARTICIPANTS_COLUMNS)),
            "rankings": pd.DataFrame(columns=list(RANKINGS_COLUMNS)),
            "likert": pd.DataFrame(columns=list(LIKERT_COLUMNS))}


def write_pairwise_tables(tables: dict, out) -> dict:
    """Write the tables as the export's CSVs into ``out``; returns name -> path."""
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, df in tables.items():
        paths[name] = out / f"{name}.csv"
        df.to_csv(paths[name], index=False)
    return paths


def pairwise_power(scores: dict, sizes, identities: int = 12, pairs=None, reps: int = 100,
                   bias_sd: float = 0.3, seed: int = 0, alpha: float = 0.05) -> pd.DataFrame:
    """Power of a pairwise design to show each method apart from the best one.

    For each number of participants in ``sizes``, ``reps`` simulated studies
    (:func:`simulate_pairwise`) are scaled pooled (pwcmp's ``pw_scale``, no
    bootstrap); a difference counts as shown when a two-sided binomial test of
    the two methods' direct comparisons (all identities) rejects at ``alpha``
    *and* the JOD order of the pair is the true one.  Returns one row per size
    and method: ``power`` and the mean absolute JOD error of the method.
    """
    from scipy.stats import binomtest

    from analysis.pairwise import comparison_matrix, pw_scale

    methods = list(scores)
    best = max(methods, key=lambda m: scores[m])
    truth = np.array([scores[m] for m in methods]) - np.mean([scores[m] for m in methods])
    out = []
    for n in sizes:
        hits = {m: 0 for m in methods if m != best}
        err = np.zeros(len(methods))
        for r in range(reps):
            t = simulate_pairwise(scores, n, identities, pairs, bias_sd=bias_sd,
                                  seed=int(np.random.default_rng([seed, n, r]).integers(2**31)))
            df = t["pairwise"]
            D = comparison_matrix(df, methods)
            q, _ = pw_scale(D)
            err += np.abs(q - truth)
            ib = methods.index(best)
            for m in hits:
                j = methods.index(m)
                wins, losses = int(D[ib, j]), int(D[j, ib])
                if wins + losses and q[ib] > q[j] and \
                        binomtest(wins, wins + losses, 0.5).pvalue < alpha:
                    hits[m] += 1
        for m in methods:
            out.append({"participants": n, "method": m, "difference_jod": scores[best] - scores[m],
                        "power": hits[m] / reps if m in hits else None,
                        "mean_abs_error_jod": err[methods.index(m)] / reps})
    return pd.DataFrame(out)
