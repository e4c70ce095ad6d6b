"""Between-subject conditions: each condition's analysis, and the conditions compared.

A study with ``[[conditions]]`` assigns each participant to one condition
(export column ``condition``); a condition may override the methods.  When the
data hold at least two conditions:

* each condition is analysed on its own, as a study of its own
  (stats.json ``conditions.by_condition.<name>``: the top-level keys for that
  condition's participants);
* the top level of stats.json pools every participant of the analysed version
  on the methods all conditions share (rankings re-ranked within each trial
  among those methods: a participant who ranked A < C < B < D ranks the shared
  A, B, C as 1, 3, 2; when the conditions show the same methods, as with a
  render-style condition, nothing is re-ranked);
* the conditions are compared (``conditions.comparison``):

  - Likert, per statement, on the shared methods: a mixed ANOVA with condition
    between and method within participants (:func:`mixed_anova`; rows named as
    ``pingouin.mixed_anova`` names them: ``Source`` "condition", "method",
    "Interaction", with ``F``, ``df1``, ``df2``, ``p``, ``np2``; Type III sums
    of squares as R's ``afex::aov_ez(..., between = "condition", within =
    "method")``, with which it agrees for any group sizes; ``pingouin.mixed_anova``
    gives the same for equal group sizes);
  - rankings, for each shared method (two conditions): a Mann-Whitney test of
    the participants' average ranks of that method (:func:`mann_whitney`, R's
    ``wilcox.test(a, b)`` defaults), Holm over the methods.

The tables of each condition and their pooling are made where the answers are
read (:mod:`analysis.versions`, called by :func:`analysis.data.load`); this
module holds the statistics and the comparison.
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy import stats as sps

from analysis.exclusions import apply_exclusions
from analysis.rankings import average_ranks, rank_cube
from analysis.stats import holm
from caristudy_common.errors import BadInput

#: Sources of a mixed ANOVA, as pingouin names them.
SOURCES = ("condition", "method", "Interaction")
# Average ranks are means of integers over identities: rounded before ranking so that
# equal means tie whatever the floating-point noise (as the paired Wilcoxon does).
_DECIMALS = 9


# --------------------------------------------------------------------------- statistics

def mixed_anova(data: pd.DataFrame, dv: str, within: str, between: str,
                subject: str) -> pd.DataFrame:
    """Two-way mixed ANOVA (one between, one within factor), Type III sums of squares.

    R's ``afex::aov_ez(subject, dv, data, between = between, within = within)``:
    the within factor's effects are tests on each participant's orthonormal
    contrasts of the within levels (sum-to-zero coding of the between factor),
    so that unequal group sizes give R's Type III values.

    Parameters
    ----------
    data : DataFrame
        Long format, one row per subject and within level (every subject has
        every level once).

    Returns
    -------
    DataFrame
        Rows ``Source`` = between, within, "Interaction"; columns ``Source, SS,
        df1, df2, MS, F, p, np2`` (partial eta squared) and, for the within
        rows, ``eps_gg`` (Greenhouse-Geisser epsilon) and ``p_gg``.

    Raises
    ------
    BadInput
        A subject in several groups or without every within level, fewer than
        2 groups or 2 within levels.
    """
    wide = data.pivot_table(index=subject, columns=within, values=dv, aggfunc="size")
    if (wide != 1).any().any() or wide.isna().any().any():
        raise BadInput(f"mixed ANOVA: every {subject} needs exactly one {dv} per {within}")
    y = data.pivot(index=subject, columns=within, values=dv).astype(float)
    groups = data.groupby(subject)[between].nunique()
    if (groups != 1).any():
        raise BadInput(f"mixed ANOVA: {subject} {groups.index[groups != 1][0]!r} is in several "
                       f"{between} groups")
    g = data.groupby(subject)[between].first().reindex(y.index)
    levels = list(pd.unique(g))
    J, k = len(levels), y.shape[1]
    if J < 2 or k < 2:
        raise BadInput(f"mixed ANOVA needs at least 2 {between} groups and 2 {within} levels "
                       f"(got {J} and {k})")
    Y = y.to_numpy()
    codes = pd.Index(levels).get_indexer(g)
    n_j = np.bincount(codes, minlength=J).astype(float)
    N = len(Y)
    rows = []

    # Between subjects: one-way ANOVA of the subject means (scaled by k).
    s = Y.mean(axis=1)
    gm = np.array([s[codes == j].mean() for j in range(J)])
    ss_b = k * float((n_j * (gm - s.mean()) ** 2).sum())
    ss_eb = k * float(sum(((s[codes == j] - gm[j]) ** 2).sum() for j in range(J)))
    rows.append(_row(between, ss_b, J - 1, ss_eb, N - J))

    # Within subjects: orthonormal contrasts of the within levels.
    C = _orthonormal_contrasts(k)
    Z = Y @ C                                      # N x (k-1)
    zm = np.array([Z[codes == j].mean(axis=0) for j in range(J)])  # J x (k-1)
    resid = Z - zm[codes]
    E = resid.T @ resid                            # error SSCP
    ss_e = float(np.trace(E))
    df_e = (N - J) * (k - 1)
    # Type III intercept of the contrasts: the unweighted mean of the group means.
    u = zm.mean(axis=0)
    ss_w = float((u ** 2).sum() / ((1.0 / n_j).sum() / J ** 2))
    # Interaction: the between factor on the contrasts.
    ss_i = float((n_j[:, None] * (zm - Z.mean(axis=0)) ** 2).sum())
    eps = _gg_epsilon(E)
    for name, ss, df in ((within, ss_w, k - 1), ("Interaction", ss_i, (J - 1) * (k - 1))):
        r = _row(name, ss, df, ss_e, df_e)
        r["eps_gg"] = eps
        r["p_gg"] = (float(sps.f.sf(r["F"], df * eps, df_e * eps))
                     if math.isfinite(r["F"]) and math.isfinite(eps) else math.nan)
        rows.append(r)
    return pd.DataFrame(rows, columns=["Source", "SS", "df1", "df2", "MS", "F", "p", "np2",
                                       "eps_gg", "p_gg"])


def _row(name, ss, df1, ss_err, df2) -> dict:
    ms, mse = ss / df1, (ss_err / df2 if df2 > 0 else math.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        F = float(np.float64(ms) / np.float64(mse)) if math.isfinite(mse) else math.nan
    p = float(sps.f.sf(F, df1, df2)) if math.isfinite(F) else math.nan
    total = ss + ss_err
    return {"Source": name, "SS": ss, "df1": int(df1), "df2": int(df2), "MS": ms, "F": F,
            "p": p, "np2": ss / total if total > 0 else math.nan,
            "eps_gg": math.nan, "p_gg": math.nan}


def _orthonormal_contrasts(k: int) -> np.ndarray:
    """k x (k-1) orthonormal columns orthogonal to the constant."""
    q, _ = np.linalg.qr(np.column_stack([np.ones(k), np.eye(k)[:, :k - 1]]))
    return q[:, 1:]


def _gg_epsilon(E: np.ndarray) -> float:
    """Greenhouse-Geisser epsilon of an error SSCP matrix of orthonormal contrasts."""
    tr = float(np.trace(E))
    tr2 = float(np.trace(E @ E))
    if tr2 <= 0:
        return math.nan
    return tr ** 2 / (E.shape[0] * tr2)


def mann_whitney(a, b) -> dict:
    """R's ``wilcox.test(a, b)`` (two-sided; its defaults ``exact = NULL, correct = TRUE``).

    Exact p when both samples have fewer than 50 values and no ties, else the
    normal approximation with tie-corrected variance and continuity
    correction.  ``U`` is R's W: the rank sum of ``a`` minus n_a (n_a + 1) / 2.
    Values are rounded to 9 decimals first (equal means of ranks tie).

    Returns
    -------
    dict
        ``U``, ``p``, ``n_a``, ``n_b``, ``exact`` (bool); ``p`` NaN when a sample
        is empty or every value is the same.
    """
    a = np.round(np.asarray(a, dtype=float), _DECIMALS)
    b = np.round(np.asarray(b, dtype=float), _DECIMALS)
    out = {"U": math.nan, "p": math.nan, "n_a": int(a.size), "n_b": int(b.size),
           "exact": False}
    if not a.size or not b.size:
        return out
    both = np.concatenate([a, b])
    ranks = sps.rankdata(both)
    U = float(ranks[:a.size].sum() - a.size * (a.size + 1) / 2)
    out["U"] = U
    ties = len(np.unique(both)) < both.size
    if a.size < 50 and b.size < 50 and not ties:
        out["exact"] = True
        out["p"] = float(sps.mannwhitneyu(a, b, alternative="two-sided", method="exact").pvalue)
        return out
    n1, n2 = a.size, b.size
    _, counts = np.unique(both, return_counts=True)
    n = n1 + n2
    sigma = math.sqrt(n1 * n2 / 12 * ((n + 1) - float((counts ** 3 - counts).sum())
                                      / (n * (n - 1))))
    if sigma == 0:
        return out
    z = U - n1 * n2 / 2
    z = (z - math.copysign(0.5, z) if z != 0 else 0.0) / sigma
    out["p"] = float(min(1.0, 2 * sps.norm.sf(abs(z))))
    return out


# --------------------------------------------------------------------------- analysis

def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def compare_likert(parts: dict, methods: list, statements: list) -> dict:
    """statement -> mixed ANOVA rows (condition between, method within) on ``methods``."""
    out = {}
    frames = []
    for name, d in parts.items():
        lk = d.likert
        frames.append(lk[lk["method"].isin(methods)].assign(condition=name))
    if not frames:
        return out
    lk = pd.concat(frames, ignore_index=True)
    for s in statements:
        sub = lk[lk["statement"] == s][["participant", "condition", "method", "score"]]
        if sub["condition"].nunique() < 2 or sub["method"].nunique() < 2:
            continue
        # Participants with every shared method's score (complete within blocks).
        n_m = sub.groupby("participant")["method"].nunique()
        sub = sub[sub["participant"].isin(n_m.index[n_m == len(methods)])]
        tab = mixed_anova(sub.astype({"score": float}), dv="score", within="method",
                          between="condition", subject="participant")
        out[s] = [{"Source": r.Source, "F": _num(r.F), "df1": int(r.df1), "df2": int(r.df2),
                   "p": _num(r.p), "np2": _num(r.np2), "eps_gg": _num(r.eps_gg),
                   "p_gg": _num(r.p_gg)} for r in tab.itertuples()]
    return out


def compare_rankings(avg: dict, methods: list) -> dict:
    """method -> Mann-Whitney of the two conditions' average ranks, Holm over ``methods``.

    ``avg``: condition -> DataFrame (participant x method average ranks).
    """
    (na, a), (nb, b) = avg.items()
    tests = {m: mann_whitney(a[m].dropna(), b[m].dropna()) for m in methods}
    adj = holm([tests[m]["p"] for m in methods])
    return {m: {"U": _num(tests[m]["U"]), "p": _num(tests[m]["p"]), "p_holm": _num(p),
                "exact": tests[m]["exact"], "n": {na: tests[m]["n_a"], nb: tests[m]["n_b"]},
                "mean": {na: _num(a[m].mean()), nb: _num(b[m].mean())}}
            for m, p in zip(methods, adj)}


def analyze_conditions(data, rules, analyse) -> tuple:
    """stats.json's ``conditions`` and the notes for it (``data.by_condition``: name -> StudyData).

    ``analyse(StudyData)``: the whole analysis of one condition (the pipeline's
    ``run_analysis`` with the run's rules and options); ``rules``: the exclusions,
    applied again here to compare the participants each condition's analysis kept.

    Returns
    -------
    (dict, list of str, dict of DataFrame)
        The ``conditions`` key, notes, and tables (``conditions_*``).
    """
    parts = data.by_condition
    by, kept, avg, notes = {}, {}, {}, []
    for name, d in parts.items():
        try:
            res = analyse(d)
        except BadInput as exc:
            notes.append(f"condition {name!r}: not analysed ({exc})")
            continue
        by[name] = res.stats
        kept[name], _, _ = apply_exclusions(d, rules)
        cube = rank_cube(kept[name].rankings, list(kept[name].methods))
        avg[name] = average_ranks(cube).pivot(index="participant", columns="method",
                                              values="avg_rank")
    names = list(kept)
    method_sets = {n: list(kept[n].methods) for n in names}
    shared = [m for m in (method_sets[names[0]] if names else [])
              if all(m in method_sets[n] for n in names)]
    statements = [s for s in (list(kept[names[0]].design.statements) if names else [])
                  if all(s in kept[n].design.statements for n in names)]
    comparison = {"methods": shared, "statements": statements, "likert": {}, "rankings": {}}
    tables = {}
    if len(names) >= 2 and len(shared) >= 2:
        comparison["likert"] = compare_likert({n: kept[n] for n in names}, shared, statements)
    elif len(names) >= 2:
        notes.append(f"conditions: the Likert scores are not compared (the conditions share "
                     f"{len(shared)} method(s); a mixed ANOVA needs 2)")
    if len(names) == 2 and shared:
        comparison["rankings"] = compare_rankings(avg, shared)
        if len({tuple(sorted(v)) for v in method_sets.values()}) > 1:
            notes.append("conditions: the conditions rank different sets of methods ("
                         + "; ".join(f"{n}: {', '.join(method_sets[n])}" for n in names)
                         + "); a method's average rank is its rank among its own condition's "
                         "methods, so the Mann-Whitney tests compare ranks against different "
                         "competitors")
    elif len(names) > 2:
        notes.append(f"conditions: the rankings of {len(names)} conditions are not compared "
                     f"(the Mann-Whitney test compares two)")
    for s, rows in comparison["likert"].items():
        tables.setdefault("conditions_likert_anova", []).extend(dict(r, statement=s)
                                                               for r in rows)
    if comparison["rankings"]:
        tables["conditions_rankings"] = [dict(method=m, U=v["U"], p=v["p"], p_holm=v["p_holm"])
                                         for m, v in comparison["rankings"].items()]
    out = {"names": list(parts), "n": {n: int(by[n]["n_participants"]) for n in by},
           "methods": method_sets, "by_condition": by, "comparison": comparison}
    return out, notes, {k: pd.DataFrame(v) for k, v in tables.items()}
