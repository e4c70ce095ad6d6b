"""Power by simulation: how many participants does the study need?

Studies are simulated from a ranking model (specified, or fitted to a
study's data) and the Friedman test on average ranks is run on each; the
power is the share of simulated studies in which it is significant.  Each
simulated study is a few array operations and all of them go through one
vectorised Friedman call, so thousands of studies take seconds.
"""
from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np
import pandas as pd
import scipy.stats as st
from tqdm import tqdm

from analysis.constants import ALPHA, METHODS, N_IDENTITIES
from analysis.data import StudyData, design_of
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
    design = design_of(data)
    cube = rank_cube(data.rankings, methods)
    pl = fit_plackett_luce(cube.ranks.reshape(-1, len(methods)), methods)
    if not pl["converged"]:
        raise BadInput("no ranking model can be fitted to these data: the Plackett-Luce worths "
                       "do not exist (a method, or a group of methods, always wins or always "
                       "loses); give the effect to plan for with --effect or --model instead")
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
            if s in design.statements and mth in methods:
                likert_mean.setdefault(s, {})[mth] = float(np.clip(mu, 1, design.points))
        resid = lk["score"] - g.transform("mean")
        likert_sd = float(resid.std(ddof=1)) if len(lk) > 1 else 0.9
    return PreferenceModel(worth=worth, likert_mean=likert_mean, participant_sd=best,
                           likert_sd=likert_sd if math.isfinite(likert_sd) else 0.9,
                           points=design.points)


# --------------------------------------------------------------------------- against the paper

# The paper's published statistics with their degrees of freedom (section 5.4,
# n = 49, k = 5).  The ANOVAs publish only p: F is recovered from p on the
# uncorrected (4, 192) degrees of freedom, since the paper names no correction.
PAPER_POWER_N = 49
PAPER_POWER_K = 5
PAPER_CHI2 = (("average_rank_friedman", "Friedman on average ranks (5.4.1)", 12.21),
              ("top1_friedman", "Friedman on Top-1 counts (5.4.2)", 4.14),
              ("top2_friedman", "Friedman on Top-2 counts (5.4.2)", 9.74),
              ("top3_friedman", "Friedman on Top-3 counts (5.4.2)", 34.60))
PAPER_ANOVA = (("likert_identity_anova", "ANOVA, statement 'identity' (5.4.4)", 5.7e-6),
               ("likert_expected_anova", "ANOVA, statement 'expected' (5.4.4)", 7.35e-6),
               ("likert_like_anova", "ANOVA, statement 'like' (5.4.4)", 2.28e-5))
PAPER_NOT_COMPUTABLE = (
    ("posthoc", "Wilcoxon post-hoc pairs (5.4.1, 5.4.2, 5.4.4)",
     "the paper gives only p < .05 / p < .01 for them, no statistic"),
    ("by_identity", "Friedman per identity (5.4.1)", "the paper gives no per-identity statistic"),
    ("per_participant_top1", "Friedman per participant (5.4.3)",
     "each participant's test has 12 trials whatever the number of participants"),
)
MAX_PARTICIPANTS = 10_000_000


def _power_at(kind: str, lam_per_participant: float, n: int, df1: int, alpha: float) -> float:
    """Power with ``n`` participants when the noncentrality grows as lam * n."""
    lam = lam_per_participant * n
    if kind == "chi2":
        crit = st.chi2.isf(alpha, df1)
        return float(st.ncx2.sf(crit, df1, lam)) if lam > 0 else alpha
    df2 = df1 * (n - 1)
    crit = st.f.isf(alpha, df1, df2)
    return float(st.ncf.sf(crit, df1, df2, lam)) if lam > 0 else alpha


@functools.lru_cache(maxsize=256)
def _smallest_n(kind: str, lam_pp: float, df1: int, alpha: float, target: float):
    """Smallest n >= 2 with power >= target (power grows with n), None beyond MAX_PARTICIPANTS.

    Cached: every analysis asks the same questions of the paper's constants."""
    if lam_pp <= 0 or _power_at(kind, lam_pp, MAX_PARTICIPANTS, df1, alpha) < target:
        return None
    lo, hi = 2, 4
    while _power_at(kind, lam_pp, hi, df1, alpha) < target:
        lo, hi = hi, hi * 2
    if _power_at(kind, lam_pp, lo, df1, alpha) >= target:
        return lo
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if _power_at(kind, lam_pp, mid, df1, alpha) >= target:
            hi = mid
        else:
            lo = mid
    return hi


def paper_power(target: float = 0.8, alpha: float = ALPHA, n_this: int | None = None) -> list:
    """Participants a replication needs for ``target`` power on each of the paper's tests.

    The effect is the paper's observed one: a noncentral chi-squared (Friedman)
    or F (repeated-measures ANOVA) whose noncentrality grows in proportion to
    the number of participants.  From the published statistic it is estimated
    by the method of moments, ``lambda = max(chi2 - df, 0)`` and
    ``lambda = max(df1 (F (df2 - 2) / df2 - 1), 0)`` (E[chi2] = df + lambda,
    E[F] = df2 / (df2 - 2) (1 + lambda / df1)), then scaled to n participants
    as ``lambda n / 49``.  The plug-in value (lambda = the statistic itself,
    "observed power") is given beside it; it is biased upwards, most for small
    effects.  Both take the observed effect as the true one, which a single
    study overestimates when it was selected for significance.

    Returns
    -------
    list of dict
        One per test: ``id, test, published, df1, df2, statistic, effect_name,
        effect, lambda_per_participant, n_needed, n_needed_plugin,
        power_at_paper_n, power_at_this_n, reason`` (``n_needed`` None with a
        ``reason`` where no size is computable or none up to 10 million reaches
        the target).
    """
    if not 0 < target < 1:
        raise BadInput(f"target power must be in (0, 1), got {target}")
    if not 0 < alpha < 1:
        raise BadInput(f"alpha must be in (0, 1), got {alpha}")
    n0, k = PAPER_POWER_N, PAPER_POWER_K
    df1 = k - 1
    rows = []

    def row(rid, test, published, kind, stat, df2, effect_name, effect, lam0):
        lam_pp = lam0 / n0
        plug = (stat if kind == "chi2" else stat * df1) / n0
        need = _smallest_n(kind, lam_pp, df1, alpha, target)
        rows.append({
            "id": rid, "test": test, "published": published, "df1": df1, "df2": df2,
            "statistic": stat, "effect_name": effect_name, "effect": effect,
            "lambda_per_participant": lam_pp, "n_needed": need,
            "n_needed_plugin": _smallest_n(kind, plug, df1, alpha, target),
            "power_at_paper_n": _power_at(kind, lam_pp, n0, df1, alpha),
            "power_at_this_n": (None if n_this is None or n_this < 2
                                else _power_at(kind, lam_pp, int(n_this), df1, alpha)),
            "reason": None if need is not None else
            (f"the estimated effect is too small (lambda = {lam0:.2f} at n = {n0}): no study "
             f"size up to {MAX_PARTICIPANTS:,} reaches power {target}")})

    for rid, test, chi2 in PAPER_CHI2:
        row(rid, test, f"\u03c7\u00b2({df1}) = {chi2:.2f}", "chi2", chi2, None, "Kendall's W",
            chi2 / (n0 * df1), max(chi2 - df1, 0.0))
    df2 = df1 * (n0 - 1)
    for rid, test, p in PAPER_ANOVA:
        F = float(st.f.isf(p, df1, df2))
        eta_p = F * df1 / (F * df1 + df2)
        row(rid, test, f"p = {p:g} (F({df1}, {df2}) = {F:.2f} recovered)", "F", F, df2,
            "partial eta squared", eta_p, max(df1 * (F * (df2 - 2) / df2 - 1), 0.0))
    for rid, test, reason in PAPER_NOT_COMPUTABLE:
        rows.append({"id": rid, "test": test, "published": None, "df1": None, "df2": None,
                     "statistic": None, "effect_name": None, "effect": None,
                     "lambda_per_participant": None, "n_needed": None, "n_needed_plugin": None,
                     "power_at_paper_n": None, "power_at_this_n": None, "reason": reason})
    return rows
