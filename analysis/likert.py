"""Analyses of Part 2 (Likert statements), paper section 5.4.4.

For each statement: mean score per method with a 95% t interval, one-way
repeated-measures ANOVA with method as the within factor (Mauchly's test,
Greenhouse-Geisser epsilon and corrected p, generalized eta squared) and
Holm-corrected Wilcoxon post-hoc tests.
"""
from __future__ import annotations

import pandas as pd

from analysis.constants import CI_LEVEL
from analysis.stats import mean_ci, pairwise_wilcoxon, rm_anova

MEANS_COLUMNS = ["statement", "method", "mean", "ci_low", "ci_high", "sd", "n"]


def likert_means(likert: pd.DataFrame, methods, statements=None,
                 level: float = CI_LEVEL) -> pd.DataFrame:
    """Mean score with a t confidence interval per statement and method.

    ``statements``: their order (default: as they first appear).

    Returns
    -------
    DataFrame
        Columns ``statement, method, mean, ci_low, ci_high, sd, n``.
    """
    rows = []
    present = list(likert["statement"].unique())
    order = present if statements is None else [s for s in statements if s in set(present)]
    for s in order:
        sub = likert[likert["statement"] == s]
        for m in methods:
            v = sub.loc[sub["method"] == m, "score"].to_numpy(dtype=float)
            mean, lo, hi = mean_ci(v, level)
            rows.append({"statement": s, "method": m, "mean": mean, "ci_low": lo,
                         "ci_high": hi, "sd": float(v.std(ddof=1)) if v.size > 1 else float("nan"),
                         "n": int(v.size)})
    return pd.DataFrame(rows, columns=MEANS_COLUMNS)


def analyze_statement(likert: pd.DataFrame, statement: str, methods) -> dict:
    """ANOVA and post-hoc tests of one statement.

    Returns
    -------
    dict
        ``anova`` (one-row DataFrame, see :func:`analysis.stats.rm_anova`) and
        ``posthoc`` (see :func:`analysis.stats.pairwise_wilcoxon`).
    """
    sub = likert[likert["statement"] == statement]
    sub = sub[sub["method"].isin(list(methods))]
    data = sub[["participant", "method", "score"]].astype({"score": float})
    return {"anova": rm_anova(data, dv="score", within="method", subject="participant"),
            "posthoc": pairwise_wilcoxon(data, dv="score", within="method",
                                         subject="participant", levels=methods)}
