"""The statistical tests, with the conventions of ../shared/DESIGN.md.

Friedman (R ``friedman.test``, ties-corrected), Kendall's W, the Wilcoxon
signed-rank test as R's ``wilcox.test(a, b, paired = TRUE)`` computes it, Holm's
correction and the one-way repeated-measures ANOVA (pingouin).

Two layers:

* array functions (:func:`friedman_batch`, :func:`wilcoxon_r`), which take
  many tests at once where that matters for speed (one Friedman test per
  participant or identity: 10,000 participants are one scipy call, not 10,000);
* pingouin-style functions on long-format DataFrames (:func:`friedman`,
  :func:`pairwise_wilcoxon`, :func:`rm_anova`) returning DataFrames with
  stable column names.
"""
from __future__ import annotations

import itertools
import math
import warnings
from typing import Sequence

import numpy as np
import pandas as pd
import pingouin as pg
import scipy.stats as st

from analysis.constants import WILCOXON_DECIMALS, WILCOXON_EXACT_BELOW
from caristudy_common.errors import BadInput

FRIEDMAN_COLUMNS = ["chi2", "df", "p", "kendall_w", "n", "k"]
POSTHOC_COLUMNS = ["a", "b", "n", "W", "p", "p_holm", "rbc", "method", "median_diff"]
ANOVA_COLUMNS = ["F", "df1", "df2", "p", "eps_gg", "p_gg", "eta2_g",
                 "mauchly_W", "p_sphericity", "sphericity", "n"]


# --------------------------------------------------------------------------- Friedman

def friedman_batch(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ties-corrected Friedman tests of many blocks x treatments matrices.

    Parameters
    ----------
    x : ndarray, shape (..., n_blocks, k)
        The values; each block (row) is ranked across its ``k`` treatments,
        ties getting the average rank.  Leading axes index separate tests.

    Returns
    -------
    chi2, p : ndarray, shape (...)
        R ``friedman.test``'s statistic (with the ties correction) and its
        chi-squared p-value on ``k - 1`` degrees of freedom.  A test whose
        blocks are all entirely tied is undefined: NaN.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim < 2:
        raise BadInput(f"Friedman test needs a blocks x treatments matrix, got shape {x.shape}")
    n, k = x.shape[-2:]
    if k < 3:
        raise BadInput(f"Friedman test needs at least 3 treatments, got {k}")
    if n < 1:
        raise BadInput("Friedman test needs at least one block")
    # scipy's implementation is vectorised over the other axes and applies the
    # same ties correction as R (statistic / (1 - sum(t^3 - t) / (n k (k^2 - 1)))).
    with np.errstate(divide="ignore", invalid="ignore"):
        res = st.friedmanchisquare(*np.moveaxis(x, -1, 0), axis=-1)
    chi2 = np.asarray(res.statistic, dtype=float)
    p = np.asarray(res.pvalue, dtype=float)
    bad = ~np.isfinite(chi2)
    if bad.any():
        chi2 = np.where(bad, np.nan, chi2)
        p = np.where(bad, np.nan, p)
    return chi2, p


def kendall_w(chi2, n, k):
    """Kendall's coefficient of concordance from a Friedman statistic: chi2 / (n (k - 1))."""
    return np.asarray(chi2, dtype=float) / (np.asarray(n, dtype=float) * (k - 1))


def friedman(data: pd.DataFrame, dv: str, within: str, subject: str,
             levels: Sequence | None = None) -> pd.DataFrame:
    """Friedman test on a long-format DataFrame (one value per subject and level).

    Parameters
    ----------
    data : DataFrame
        Long format; subjects missing a level are dropped (complete blocks only).
    dv, within, subject : str
        Columns of the dependent variable, the within factor and the block.
    levels : sequence, optional
        Order of the within levels (default: sorted).

    Returns
    -------
    DataFrame
        One row, columns ``chi2, df, p, kendall_w, n, k``.
    """
    wide = _wide(data, dv, within, subject, levels)
    n, k = wide.shape
    chi2, p = friedman_batch(wide.to_numpy())
    chi2, p = float(chi2), float(p)
    return pd.DataFrame([{"chi2": chi2, "df": k - 1, "p": p,
                          "kendall_w": float(kendall_w(chi2, n, k)), "n": n, "k": k}],
                        columns=FRIEDMAN_COLUMNS, index=["Friedman"])


def _wide(data, dv, within, subject, levels=None) -> pd.DataFrame:
    for col in (dv, within, subject):
        if col not in data.columns:
            raise BadInput(f"column {col!r} is not in the data (columns: {list(data.columns)})")
    if data.duplicated([subject, within]).any():
        row = data[data.duplicated([subject, within])].iloc[0]
        raise BadInput(f"more than one value for {subject} {row[subject]!r} and {within} "
                       f"{row[within]!r}")
    wide = data.pivot(index=subject, columns=within, values=dv)
    if levels is not None:
        wide = wide.reindex(columns=list(levels))
    return wide.dropna()


# --------------------------------------------------------------------------- Wilcoxon

def wilcoxon_r(d) -> dict:
    """Wilcoxon signed-rank test of paired differences, as R's ``wilcox.test``.

    R's defaults for ``wilcox.test(a, b, paired = TRUE)``: zero differences
    are dropped; the exact null distribution is used when fewer than 50
    differences remain and there are neither ties nor zeros; otherwise the
    normal approximation with tie-corrected variance and continuity
    correction.  The differences are first rounded to 9 decimals (DESIGN.md).

    Parameters
    ----------
    d : array_like
        Differences a - b.

    Returns
    -------
    dict
        ``W`` (R's V: the sum of the ranks of the positive differences), ``p``
        (two-sided), ``n`` (non-zero differences), ``rbc`` (matched-pairs
        rank-biserial correlation, the effect size: 2 V / (n (n + 1) / 2) - 1),
        ``method`` ("exact" or "normal"), ``median_diff``.  With no non-zero
        difference the test is undefined: ``p`` is NaN.
    """
    d = np.round(np.asarray(d, dtype=float), WILCOXON_DECIMALS)
    if not np.isfinite(d).all():
        raise BadInput("Wilcoxon test: the differences contain missing or infinite values")
    median = float(np.median(d)) if d.size else math.nan
    zeros = bool((d == 0).any())
    nz = d[d != 0]
    n = int(nz.size)
    if n == 0:
        return {"W": 0.0, "p": math.nan, "n": 0, "rbc": math.nan, "method": "undefined",
                "median_diff": median}
    ranks = st.rankdata(np.abs(nz))
    v = float(ranks[nz > 0].sum())
    ties = np.unique(ranks).size != n
    exact = n < WILCOXON_EXACT_BELOW and not ties and not zeros
    if exact:
        # scipy's exact two-sided p (2 * min tail, capped at 1) equals R's psignrank rule.
        p = float(st.wilcoxon(nz, method="exact").pvalue)
    else:
        # Normal approximation, written out as R does it: scipy's "approx"
        # matches it too, but this keeps the tie and continuity terms explicit.
        _, counts = np.unique(ranks, return_counts=True)
        z = v - n * (n + 1) / 4
        sigma = math.sqrt(n * (n + 1) * (2 * n + 1) / 24 - float(np.sum(counts ** 3 - counts)) / 48)
        if sigma == 0:
            p = math.nan
        else:
            z = (z - math.copysign(0.5, z) * (z != 0)) / sigma
            p = float(2 * min(st.norm.cdf(z), st.norm.sf(z)))
            p = min(p, 1.0)
    return {"W": v, "p": p, "n": n, "rbc": 2 * v / (n * (n + 1) / 2) - 1,
            "method": "exact" if exact else "normal", "median_diff": median}


def holm(p) -> np.ndarray:
    """Holm-adjusted p-values; NaN entries (undefined tests) stay NaN and don't count."""
    p = np.asarray(p, dtype=float)
    out = np.full(p.shape, np.nan)
    ok = np.isfinite(p)
    if ok.any():
        # pingouin's Holm (statsmodels' multipletests gives the same values but
        # runs a full gc.collect() per call, ~60 ms).
        out[ok] = pg.multicomp(p[ok], method="holm")[1]
    return out


def pairwise_wilcoxon(data: pd.DataFrame, dv: str, within: str, subject: str,
                      levels: Sequence | None = None) -> pd.DataFrame:
    """Wilcoxon signed-rank tests for every pair of levels, Holm-corrected.

    Parameters
    ----------
    data : DataFrame
        Long format, one value per subject and level (complete blocks only).
    dv, within, subject : str
        Column names.
    levels : sequence, optional
        Order of the levels; pairs follow ``itertools.combinations`` of it.

    Returns
    -------
    DataFrame
        Columns ``a, b, n, W, p, p_holm, rbc, method, median_diff`` (the test
        is of the differences a - b; W is R's V; rbc the rank-biserial effect size).
    """
    wide = _wide(data, dv, within, subject, levels)
    cols = list(wide.columns)
    rows = []
    for a, b in itertools.combinations(cols, 2):
        r = wilcoxon_r(wide[a].to_numpy() - wide[b].to_numpy())
        rows.append({"a": a, "b": b, **r})
    out = pd.DataFrame(rows, columns=[c for c in POSTHOC_COLUMNS if c != "p_holm"])
    out.insert(5, "p_holm", holm(out["p"].to_numpy()) if len(out) else [])
    return out


# --------------------------------------------------------------------------- ANOVA

def rm_anova(data: pd.DataFrame, dv: str, within: str, subject: str) -> pd.DataFrame:
    """One-way repeated-measures ANOVA with the Greenhouse-Geisser correction.

    Wraps :func:`pingouin.rm_anova` (``correction=True``, generalized eta
    squared) and :func:`pingouin.sphericity` (Mauchly).

    Returns
    -------
    DataFrame
        One row, columns ``F, df1, df2, p, eps_gg, p_gg, eta2_g, mauchly_W,
        p_sphericity, sphericity, n``.  Where the ANOVA is undefined (no
        variance at all, fewer than 2 subjects) the numbers are NaN.
    """
    wide = _wide(data, dv, within, subject)
    n, k = wide.shape
    nan_row = {c: math.nan for c in ANOVA_COLUMNS}
    nan_row.update(df1=k - 1, df2=(k - 1) * (n - 1), n=n, sphericity=None)
    if n < 2 or k < 2:
        return pd.DataFrame([nan_row], columns=ANOVA_COLUMNS)
    values = wide.to_numpy(dtype=float)
    # No variance within subjects: F is 0/0 (pingouin then drops the column).
    if np.allclose(values - values.mean(axis=1, keepdims=True), 0):
        return pd.DataFrame([nan_row], columns=ANOVA_COLUMNS)
    long = wide.reset_index().melt(id_vars=subject, var_name=within, value_name=dv)
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        # pingouin 0.7 calls pandas APIs that pandas 3 deprecates; not our concern here.
        warnings.simplefilter("ignore", category=FutureWarning)
        warnings.simplefilter("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*inplace.*")
        aov = pg.rm_anova(data=long, dv=dv, within=within, subject=subject,
                          correction=True, detailed=False, effsize="ng2").iloc[0]
    row = {"F": float(aov.get("F", math.nan)), "df1": int(aov["ddof1"]), "df2": int(aov["ddof2"]),
           "p": float(aov["p_unc"]), "eps_gg": float(aov["eps"]),
           # pingouin omits the corrected p when the factor has two levels (eps = 1).
           "p_gg": float(aov.get("p_GG_corr", aov["p_unc"])),
           "eta2_g": float(aov["ng2"]),
           "mauchly_W": float(aov.get("W_spher", math.nan)),
           "p_sphericity": float(aov.get("p_spher", math.nan)),
           "sphericity": (None if "sphericity" not in aov or pd.isna(aov["sphericity"])
                          else bool(aov["sphericity"])),
           "n": n}
    return pd.DataFrame([row], columns=ANOVA_COLUMNS)


def mean_ci(values, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and two-sided t confidence interval of a sample."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    m = float(v.mean())
    if v.size < 2:
        return m, math.nan, math.nan
    half = float(st.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return m, m - half, m + half
