"""Power by simulation: how many participants does the study need?

Studies are simulated from a ranking model (specified, or fitted to a
study's data) and the Friedman test on average ranks is run on each; the
power is the share of simulated studies in which it is significant.  Each
simulated study is a few array operations and all of them go through one
vectorised Friedman call, so thousands of studies take seconds.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import pandas as pd
from tqdm import tqdm

from analysis.constants import ALPHA, METHODS, N_IDENTITIES, STATEMENTS
from analysis.data import StudyData
from analysis.plackett_luce import fit_plackett_luce
from analysis.preference import PreferenceModel
from analysis.rankings import rank_cube
from analysis.stats import friedman_batch
from caristudy_common.errors import BadInput

POWER_COLUMNS = ["participants", "power", "se", "ci_low", "ci_high", "n_sims"]
# Elements (participants x trials x methods) simulated per batch: bounds memory.
_BATCH_ELEMENTS = 4_000_000
# Candidate participant_sd values when fitting a model to data.
_SD_GRID = np.round(np.arange(0.0, 2.01, 0.1), 2)


def simulate_average_rank_p(model: PreferenceModel, participants: int, n_sims: int,
                            rng: np.random.Generator, n_identities: int = N_IDENTITIES,
                            methods: Sequence[str] = METHODS) -> np.ndarray:
    """p-values of the average-rank Friedman test in ``n_sims`` simulated studies."""
    k = len(methods)
    per_sim = participants * n_identities * k
    batch = max(1, _BATCH_ELEMENTS // per_sim)
    out = []
    done = 0
    while done < n_sims:
        b = min(batch, n_sims - done)
        ranks = model.sample_ranks(b * participants, n_identities, methods, rng)
        avg = ranks.reshape(b, participants, n_identities, k).mean(axis=2)
        out.append(friedman_batch(avg)[1])
        done += b
    return np.concatenate(out)


def power_curve(model: PreferenceModel, participants: Sequence[int] = (20, 50, 100, 200),
                n_sims: int = 1000, alpha: float = ALPHA, seed: int = 0,
                n_identities: int = N_IDENTITIES, methods: Sequence[str] = METHODS,
                progress: bool = False) -> pd.DataFrame:
    """Probability that the Friedman test on average ranks is significant.

    Parameters
    ----------
    model : PreferenceModel
        The ranking model studies are drawn from.
    participants : sequence of int
        Study sizes to evaluate.
    n_sims : int
        Simulated studies per size.
    alpha : float
        Significance level.
    seed : int
        Seed of the simulation.

    Returns
    -------
    DataFrame
        Columns ``participants, power, se, ci_low, ci_high, n_sims`` (Monte
        Carlo standard error and 95% Wilson interval).
    """
    sizes = [int(n) for n in participants]
    if not sizes or min(sizes) < 2:
        raise BadInput(f"participants must be integers of at least 2, got {list(participants)}")
    if n_sims < 1:
        raise BadInput(f"the number of simulations must be positive, got {n_sims}")
    if not 0 < alpha < 1:
        raise BadInput(f"alpha must be in (0, 1), got {alpha}")
    rng = np.random.default_rng(seed)
    rows = []
    for n in tqdm(sizes, desc="power", unit="size", disable=not progress):
        p = simulate_average_rank_p(model, n, n_sims, rng, n_identities, methods)
        hits = int(np.sum(p < alpha))
        power = hits / n_sims
        z = 1.959963984540054
        centre = (power + z * z / (2 * n_sims)) / (1 + z * z / n_sims)
        half = z * math.sqrt(power * (1 - power) / n_sims + z * z / (4 * n_sims ** 2)) / (1 + z * z / n_sims)
        rows.append({"participants": n, "power": power,
                     "se": math.sqrt(power * (1 - power) / n_sims),
                     # (guard the rounding of the exact endpoints at 0 and 1)
                     "ci_low": min(max(centre - half, 0.0), power),
                     "ci_high": max(min(centre + half, 1.0), power),
                     "n_sims": n_sims})
    return pd.DataFrame(rows, columns=POWER_COLUMNS)


def smallest_sufficient(curve: pd.DataFrame, target: float = 0.8):
    """The smallest study size whose power reaches ``target`` (None if none does)."""
    ok = curve[curve["power"] >= target]
    return int(ok["participants"].min()) if len(ok) else None


def fit_model(data: StudyData, seed: int = 0) -> PreferenceModel:
    """A preference model fitted to a study's answers.

    Worths are the Plackett-Luce estimates (geometric mean 1).  The spread of
    individual tastes (``participant_sd``) is chosen so that simulated
    participants' average ranks vary as much as the observed ones (mean
    variance over methods).  Likert means and spread are the observed ones.
    """
    methods = list(data.methods)
    cube = rank_cube(data.rankings, methods)
    pl = fit_plackett_luce(cube.ranks.reshape(-1, len(methods)), methods)
    logw = pl["table"]["log_worth"].to_numpy()
    worth = dict(zip(methods, np.exp(logw - logw.mean())))
    observed = float(np.nanmean(np.nanvar(np.nanmean(cube.ranks, axis=1), axis=0, ddof=1)))
    n_id = cube.ranks.shape[1]
    rng = np.random.default_rng(seed)
    best, best_err = 0.0, np.inf
    for sd in _SD_GRID:
        m = PreferenceModel(worth=worth, participant_sd=float(sd))
        sim = m.sample_ranks(2000, n_id, methods, rng).mean(axis=1)
        err = abs(float(sim.var(axis=0, ddof=1).mean()) - observed)
        if err < best_err:
            best, best_err = float(sd), err
    likert_mean, likert_sd = {}, 0.9
    lk = data.likert
    if len(lk):
        g = lk.groupby(["statement", "method"])["score"]
        for (s, mth), mu in g.mean().items():
            if s in STATEMENTS and mth in methods:
                likert_mean.setdefault(s, {})[mth] = float(np.clip(mu, 1, 5))
        resid = lk["score"] - g.transform("mean")
        likert_sd = float(resid.std(ddof=1)) if len(lk) > 1 else 0.9
    return PreferenceModel(worth=worth, likert_mean=likert_mean, participant_sd=best,
                           likert_sd=likert_sd if math.isfinite(likert_sd) else 0.9)
