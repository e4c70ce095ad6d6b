"""The statistical tests, with the conventions of ../shared/DESIGN.md.

Friedman (R ``friedman.test``, ties-corrected), Kendall's W, the Wilcoxon
signed-rank test as R's ``wilcox.test(a, b, paired = TRUE)`` computes it, Holm's
correction (statsmodels) and the one-way repeated-measures ANOVA with Mauchly's
test and the Greenhouse-Geisser correction (written here with numpy and scipy,
as pingouin 0.7 computes them: pingouin's import, with pyplot, xarray and
scipy.integrate, cost ``caristudy analyze`` ~0.4 s of CPU; the tests hold these
functions to pingouin's results).

Two layers:

* array functions (:func:`friedman_batch`, :func:`wilcoxon_r`), which take
  many tests at once where that matters for speed (one Friedman test per
  participant or identity: 10,000 participants are one scipy call, not 10,000);
* pingouin-style functions on long-format DataFrames (:func:`friedman`,
  :func:`pairwise_wilcoxon`, :func:`rm_anova`, :func:`sphericity`) returning DataFrames with
  stable column names.
"""
from __future__ import annotations

import gc
import itertools
import math
from typing import Sequence

import numpy as np
import pandas as pd
import scipy.stats as st
from statsmodels.stats.multitest import multipletests

from analysis.constants import WILCOXON_DECIMALS, WILCOXON_EXACT_BELOW
from caristudy_common.errors import BadInput

FRIEDMAN_COLUMNS = ["chi2", "df", "p", "kendall_w", "n", "k"]
POSTHOC_COLUMNS = ["a", "b", "n", "W", "p", "p_holm", "rbc", "method", "median_diff"]
ANOVA_COLUMNS = ["F", "df1", "df2", "p", "eps_gg", "p_gg", "eta2_g",
                 "mauchly_W", "p_sphericity", "sphericity", "n"]
SPHERICITY_COLUMNS = ["sphericity", "W", "chi2", "dof", "p"]
# Mauchly's test: sphericity is taken as met when its p is above this (pingouin's default).
SPHERICITY_ALPHA = 0.05
#: Why Mauchly's test is undefined with fewer subjects than levels.
MAUCHLY_UNDEFINED = ("Mauchly's test of sphericity is undefined with fewer participants than "
                     "methods (the covariance of the contrasts is singular)")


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
    if k < 2:
        raise BadInput(f"Friedman test needs at least 2 treatments, got {k}")
    if n < 1:
        raise BadInput("Friedman test needs at least one block")
    if k == 2:
        return _friedman_r(x)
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


def _friedman_r(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R ``friedman.test``'s statistic written out (scipy's refuses fewer than 3 treatments).

    ``12 sum_j (R_j - n (k + 1) / 2)^2 / (n k (k + 1) - sum(t^3 - t) / (k - 1))``
    with R_j the rank sums and t the sizes of the tied groups within blocks;
    chi-squared on k - 1 degrees of freedom.  NaN where every block is tied.
    """
    n, k = x.shape[-2:]
    r = st.rankdata(x, axis=-1)
    rsum = r.sum(axis=-2)
    # tied groups of a block: for each value, how many of the block's values equal it
    same = (x[..., :, None] == x[..., None, :]).sum(axis=-1).astype(float)   # (..., n, k)
    ties = (same ** 2 - 1).sum(axis=(-2, -1))   # sum over groups of t^3 - t (t per member)
    with np.errstate(divide="ignore", invalid="ignore"):
        chi2 = 12 * ((rsum - n * (k + 1) / 2) ** 2).sum(axis=-1) / (n * k * (k + 1)
                                                                   - ties / (k - 1))
    chi2 = np.where(np.isfinite(chi2), chi2, np.nan)
    return chi2, np.where(np.isfinite(chi2), st.chi2.sf(chi2, k - 1), np.nan)


def kendall_w(chi2, n, k):
    """Kendall's coefficient of concordance from a Friedman statistic: chi2 / (n (k - 1)).

    >>> float(kendall_w(6.4, n=5, k=3))
    0.64
    """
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

    Examples
    --------
    Five people rank three methods (1 = best):

    >>> import pandas as pd
    >>> ranks = pd.DataFrame({"subject": [1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5],
    ...                       "method": list("abc") * 5,
    ...                       "rank": [1, 2, 3, 1, 3, 2, 1, 2, 3, 2, 1, 3, 1, 2, 3]})
    >>> friedman(ranks, "rank", "method", "subject").iloc[0].round(4).to_dict()
    {'chi2': 6.4, 'df': 2.0, 'p': 0.0408, 'kendall_w': 0.64, 'n': 5.0, 'k': 3.0}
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
    
    Examples
    --------
    >>> r = wilcoxon_r([1.0, 2.0, -0.5, 3.0, 1.5])   # no ties, no zeros: the exact test
    >>> r["W"], r["p"], r["method"]
    (14.0, 0.125, 'exact')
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
    """Holm-adjusted p-values; NaN entries (undefined tests) stay NaN and don't count.

    statsmodels' ``multipletests(method="holm")``.

    >>> holm([0.01, 0.04, float("nan"), 0.03]).round(4).tolist()
    [0.03, 0.06, nan, 0.06]
    """
    p = np.asarray(p, dtype=float)
    out = np.full(p.shape, np.nan)
    ok = np.isfinite(p)
    if ok.any():
        # multipletests runs a full gc.collect() after Holm, which walks every
        # object of the process (pandas, scipy, matplotlib: 50-70 ms a call, a
        # dozen calls per analysis).  Frozen objects are left out of a
        # collection; unfreeze hands them back to the collector.  Where objects
        # are frozen already (a pre-forking server does that), they are left so.
        if gc.get_freeze_count():
            out[ok] = multipletests(p[ok], method="holm")[1]
        else:
            gc.freeze()
            try:
                out[ok] = multipletests(p[ok], method="holm")[1]
            finally:
                gc.unfreeze()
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

    Examples
    --------
    >>> import pandas as pd
    >>> ranks = pd.DataFrame({"subject": [1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4, 5, 5, 5],
    ...                       "method": list("abc") * 5,
    ...                       "rank": [1, 2, 3, 1, 3, 2, 1, 2, 3, 2, 1, 3, 1, 2, 3]})
    >>> posthoc = pairwise_wilcoxon(ranks, "rank", "method", "subject")
    >>> print(posthoc[["a", "b", "W", "p", "p_holm"]].round(4).to_string(index=False))
    a b   W      p  p_holm
    a b 2.5 0.2031  0.4062
    a c 0.0 0.0533  0.1600
    b c 2.5 0.2031  0.4062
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

def _contrast_cov(y: np.ndarray) -> np.ndarray:
    """Covariance matrix of orthonormal contrasts of the columns, shape (k - 1, k - 1).

    Mauchly's W and the Greenhouse-Geisser epsilon are functions of it; they do
    not depend on which orthonormal basis of the contrasts (vectors orthogonal
    to the grand mean) is taken.  This one is pingouin's: QR of [1, I].
    """
    k = y.shape[1]
    q, _ = np.linalg.qr(np.column_stack([np.ones(k), np.eye(k)[:, :-1]]))
    c = q[:, 1:]
    return c.T @ np.cov(y, rowvar=False, ddof=1) @ c


def _gg_epsilon(m: np.ndarray) -> float:
    """Greenhouse-Geisser epsilon from the contrast covariance: tr(M)^2 / (d tr(M M)), at most 1."""
    d = m.shape[0]
    if d <= 1:
        return 1.0  # one contrast (two levels): sphericity holds trivially
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(np.min([np.trace(m) ** 2 / (d * np.trace(m @ m)), 1.0]))


def _mauchly(m: np.ndarray, n: int) -> tuple[float, float, float, float]:
    """Mauchly's test from the contrast covariance of ``n`` subjects: W, chi2, dof, p.

    As R's ``mauchly.test`` (and pingouin 0.7): W = det(M) / (tr(M) / d)^d,
    chi2 = -(n - 1) f log W with f = 1 - (2 d^2 + d + 2) / (6 d (n - 1)), and
    the p-value with the second-order term w2 (R uses the number of levels
    k = d + 1 in its ``3 k`` term).  Undefined (NaN) with fewer subjects than
    levels (``n < d + 1``): :data:`MAUCHLY_UNDEFINED`.
    """
    d = m.shape[0]
    k = d + 1
    df_resid = n - 1
    dof = d * (d + 1) / 2 - 1
    if df_resid < d:
        # Fewer subjects than levels: the contrast covariance is singular, W = 0
        # and the test's correction term divides by zero (R's mauchly.test fails too).
        return math.nan, math.nan, float(dof), math.nan
    sign, logdet = np.linalg.slogdet(m)
    with np.errstate(divide="ignore", invalid="ignore"):
        log_w = logdet - d * np.log(np.trace(m) / d) if sign > 0 else -np.inf
        f = 1 - (2 * d ** 2 + d + 2) / (6 * d * df_resid)
        w2 = ((d + 2) * (d - 1) * (d - 2) * (2 * d ** 3 + 6 * d ** 2 + 3 * k + 2)
              / (288 * (df_resid * d * f) ** 2))
        chi2 = -df_resid * f * log_w
        p1 = st.chi2.sf(chi2, dof)
        p2 = st.chi2.sf(chi2, dof + 4)
    return float(np.exp(log_w)), float(chi2), float(dof), float(p1 + w2 * (p2 - p1))


def sphericity(data: pd.DataFrame, dv: str, within: str, subject: str,
               alpha: float = SPHERICITY_ALPHA) -> pd.DataFrame:
    """Mauchly's test of sphericity of a one-way repeated-measures design.

    Parameters
    ----------
    data : DataFrame
        Long format, one value per subject and level; subjects missing a level
        are dropped (complete blocks only).
    dv, within, subject : str
        Column names.
    alpha : float
        Sphericity is taken as met when the test's p is above ``alpha``.

    Returns
    -------
    DataFrame
        One row, columns ``sphericity, W, chi2, dof, p`` (as
        :func:`pingouin.sphericity`).  With two levels sphericity holds
        trivially: True, W and chi2 NaN, dof 1, p = 1, as pingouin reports it.
    """
    wide = _wide(data, dv, within, subject)
    n, k = wide.shape
    if k < 2 or n < 2:
        raise BadInput(f"Mauchly's test needs at least 2 levels and 2 subjects with complete "
                       f"data, got {k} level(s) and {n} subject(s)")
    if k == 2:
        row = {"sphericity": True, "W": math.nan, "chi2": math.nan, "dof": 1, "p": 1.0}
    else:
        w, chi2, dof, p = _mauchly(_contrast_cov(wide.to_numpy(dtype=float)), n)
        row = {"sphericity": bool(p > alpha) if math.isfinite(p) else None, "W": w,
               "chi2": chi2, "dof": int(dof), "p": p}
    return pd.DataFrame([row], columns=SPHERICITY_COLUMNS, index=["mauchly"])


def rm_anova_array(y: np.ndarray) -> dict:
    """One-way repeated-measures ANOVA of a subjects x levels matrix (no missing values).

    Parameters
    ----------
    y : ndarray, shape (n, k), float
        One row per subject, one column per level of the within factor.

    Returns
    -------
    dict
        The :data:`ANOVA_COLUMNS`: ``F`` on ``df1 = k - 1`` and ``df2 = (k - 1)(n - 1)``
        degrees of freedom, its ``p``; ``eps_gg`` (Greenhouse-Geisser epsilon) and
        ``p_gg`` (p on both degrees of freedom times epsilon, each at least 1);
        ``eta2_g`` (generalized eta squared, SS_levels / SS_total for a one-way
        design, Bakeman 2005); Mauchly's ``mauchly_W`` and ``p_sphericity`` and
        ``sphericity`` (p > .05).  With two levels there is no sphericity to test:
        ``eps_gg`` = 1, ``p_gg`` = ``p``, the Mauchly entries NaN and None, as
        pingouin reports them.
    """
    y = np.asarray(y, dtype=float)
    n, k = y.shape
    grand = y.mean()
    ss_levels = n * float(np.sum((y.mean(axis=0) - grand) ** 2))
    ss_subjects = k * float(np.sum((y.mean(axis=1) - grand) ** 2))
    ss_total = float(np.sum((y - grand) ** 2))
    ss_error = ss_total - ss_levels - ss_subjects
    df1, df2 = k - 1, (k - 1) * (n - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        # numpy floats: no residual variance gives F = inf (and 0 / 0 NaN), not an exception
        f = np.float64(ss_levels / df1) / np.float64(ss_error / df2)
        eta2_g = np.float64(ss_levels) / np.float64(ss_total)
    p = float(st.f.sf(f, df1, df2))
    row = {"F": float(f), "df1": df1, "df2": df2, "p": p, "eps_gg": 1.0, "p_gg": p,
           "eta2_g": float(eta2_g), "mauchly_W": math.nan, "p_sphericity": math.nan,
           "sphericity": None, "n": n}
    if k >= 3:
        m = _contrast_cov(y)
        eps = _gg_epsilon(m)
        w, _, _, p_spher = _mauchly(m, n)
        row.update(eps_gg=eps,
                   p_gg=float(st.f.sf(f, max(df1 * eps, 1.0), max(df2 * eps, 1.0))),
                   mauchly_W=w, p_sphericity=p_spher,
                   sphericity=bool(p_spher > SPHERICITY_ALPHA) if math.isfinite(p_spher)
                   else None)
    return row


def rm_anova(data: pd.DataFrame, dv: str, within: str, subject: str) -> pd.DataFrame:
    """One-way repeated-measures ANOVA with the Greenhouse-Geisser correction.

    What :func:`pingouin.rm_anova` (``correction=True``, ``effsize="ng2"``)
    reports, from :func:`rm_anova_array`.

    Parameters
    ----------
    data : DataFrame
        Long format, one value per subject and level; subjects missing a level
        are dropped (complete blocks only).
    dv, within, subject : str
        Column names.

    Returns
    -------
    DataFrame
        One row, columns ``F, df1, df2, p, eps_gg, p_gg, eta2_g, mauchly_W,
        p_sphericity, sphericity, n``.  Where the ANOVA is undefined (no
        variance at all, fewer than 2 subjects) the numbers are NaN.

    Examples
    --------
    Four people score three methods on a 5-point scale:

    >>> import pandas as pd
    >>> scores = pd.DataFrame({"subject": [1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4],
    ...                        "method": list("abc") * 4,
    ...                        "score": [4, 3, 1, 5, 3, 2, 4, 4, 2, 5, 2, 1]})
    >>> row = rm_anova(scores, "score", "method", "subject").iloc[0]
    >>> row[["F", "df1", "df2", "p", "p_gg"]].astype(float).round(4).to_dict()
    {'F': 20.25, 'df1': 2.0, 'df2': 6.0, 'p': 0.0021, 'p_gg': 0.0161}
    """
    wide = _wide(data, dv, within, subject)
    n, k = wide.shape
    nan_row = {c: math.nan for c in ANOVA_COLUMNS}
    nan_row.update(df1=k - 1, df2=(k - 1) * (n - 1), n=n, sphericity=None)
    if n < 2 or k < 2:
        return pd.DataFrame([nan_row], columns=ANOVA_COLUMNS)
    values = wide.to_numpy(dtype=float)
    # No variance within subjects: F is 0/0.
    if np.allclose(values - values.mean(axis=1, keepdims=True), 0):
        return pd.DataFrame([nan_row], columns=ANOVA_COLUMNS)
    return pd.DataFrame([rm_anova_array(values)], columns=ANOVA_COLUMNS)


def mean_ci(values, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and two-sided t confidence interval of a sample (NaN where undefined).

    >>> [round(x, 3) for x in mean_ci([4, 5, 3, 4, 4])]
    [4.0, 3.122, 4.878]
    """
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    m = float(v.mean())
    if v.size < 2:
        return m, math.nan, math.nan
    half = float(st.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return m, m - half, m + half
