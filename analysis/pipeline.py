"""The whole analysis: data -> statistics (stats.json) -> figures, tables, report.

:func:`run_analysis` computes everything from validated :class:`StudyData`;
:func:`write_outputs` writes ``stats.json``, ``report.html`` (self-contained),
``figures/*.png`` and ``tables/*.csv``; :func:`analyze` does both.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from caristudy_common.jsonable import jsonable

from analysis.constants import (ALPHA, FIGURES_DIR, REPORT_FILE, STATEMENTS, STATS_FILE,
                                TABLES_DIR, TOP_K)
from analysis.data import StudyData
from analysis.exclusions import ExclusionRules, apply_exclusions
from analysis.likert import analyze_statement, likert_means
from analysis.plackett_luce import fit_plackett_luce
from analysis.rankings import (average_ranks, by_identity, family, identity_method_means,
                               per_participant, position_bias, rank_cube, rank_distribution,
                               top_k_counts)
from caristudy_common.errors import BadInput

MIN_PARTICIPANTS = 2


@dataclass
class AnalysisResult:
    """Everything the analysis found.

    Attributes
    ----------
    stats : dict
        The ``stats.json`` content (contract keys of DESIGN.md, plus extras).
    tables : dict of DataFrame
        Result tables, written as ``tables/<name>.csv``.
    notes : list of str
        Stated reasons for tests that could not be computed, and remarks.
    timings : dict
        Seconds per stage.
    """

    stats: dict
    tables: dict
    notes: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    source: str = ""


def _num(x):
    """A JSON-safe number: NaN and infinities become None."""
    if x is None:
        return None
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    x = float(x)
    return x if math.isfinite(x) else None


def _friedman_dict(row, w: bool = True) -> dict:
    d = {"chi2": _num(row["chi2"]), "df": int(row["df"]), "p": _num(row["p"])}
    if w:
        d["kendall_w"] = _num(row["kendall_w"])
    return d


def _posthoc_list(df: pd.DataFrame) -> list:
    return [{"a": r.a, "b": r.b, "W": _num(r.W), "p": _num(r.p), "p_holm": _num(r.p_holm)}
            for r in df.itertuples()]


def run_analysis(data: StudyData, rules: ExclusionRules | None = None,
                 alpha: float = ALPHA) -> AnalysisResult:
    """Compute every statistic of the paper's section 5.4 and the extras.

    Parameters
    ----------
    data : StudyData
        Validated answers (see :func:`analysis.data.load`).
    rules : ExclusionRules, optional
        Applied first; default: completed participants with complete data.
    alpha : float
        Significance level for counting significant identities and participants.

    Raises
    ------
    BadInput
        When fewer than 2 participants remain after the exclusions.
    """
    t0 = time.perf_counter()
    timings = {}
    rules = rules or ExclusionRules()
    n_total = len(data.participants)
    kept, excluded, notes = apply_exclusions(data, rules)
    n = kept.rankings["participant"].nunique()
    if n < MIN_PARTICIPANTS:
        where = f" in {data.source}" if data.source else ""
        raise BadInput(f"{n} participant(s) with complete answers left{where} after the "
                       f"exclusions ({len(excluded)} of {n_total} excluded); the within-subject "
                       f"tests need at least {MIN_PARTICIPANTS}")
    methods = list(kept.methods)
    k = len(methods)
    timings["exclusions"] = time.perf_counter() - t0

    t = time.perf_counter()
    cube = rank_cube(kept.rankings, methods)
    timings["cube"] = time.perf_counter() - t
    tables = {"exclusions": excluded}
    stats = {"n_participants": int(n), "methods": methods}

    # 5.4.1 average rankings
    t = time.perf_counter()
    avg = average_ranks(cube)
    fam = family(avg, "avg_rank", methods)
    fr = fam["friedman"].iloc[0]
    mean_rank = avg.groupby("method")["avg_rank"].mean().reindex(methods)
    stats["average_rank"] = {"mean": {m: _num(mean_rank[m]) for m in methods},
                             "friedman": _friedman_dict(fr),
                             "posthoc": _posthoc_list(fam["posthoc"])}
    if not math.isfinite(fr["chi2"]):
        notes.append("average ranks: the Friedman test is undefined (every participant gave "
                     "every method the same average rank)")
    tables["average_ranks"] = avg.pivot(index="participant", columns="method",
                                        values="avg_rank")[methods]
    tables["average_rank_posthoc"] = fam["posthoc"]
    timings["average_rank"] = time.perf_counter() - t

    # per identity
    t = time.perf_counter()
    ident = by_identity(cube, alpha)
    stats["by_identity"] = {str(r.identity): {"chi2": _num(r.chi2), "df": int(r.df), "p": _num(r.p)}
                            for r in ident.itertuples()}
    tables["by_identity"] = ident
    tables["identity_method_mean_rank"] = identity_method_means(cube)
    timings["by_identity"] = time.perf_counter() - t

    # 5.4.2 top-X
    t = time.perf_counter()
    stats["top_k"] = {}
    top_rows = []
    top_w = {}
    for x in TOP_K:
        if x >= k:
            continue
        cnt = top_k_counts(cube, x)
        f = family(cnt, "count", methods)
        row = f["friedman"].iloc[0]
        top_w[str(x)] = _num(row["kendall_w"])
        stats["top_k"][str(x)] = {"friedman": _friedman_dict(row, w=False),
                                  "posthoc": _posthoc_list(f["posthoc"])}
        if not math.isfinite(row["chi2"]):
            notes.append(f"Top-{x}: the Friedman test is undefined (every participant's counts "
                         f"are tied across methods)")
        top_rows.append(f["posthoc"].assign(top=x))
        tables[f"top{x}_counts"] = cnt.pivot(index="participant", columns="method",
                                             values="count")[methods]
    if top_rows:
        tables["top_k_posthoc"] = pd.concat(top_rows, ignore_index=True)
    timings["top_k"] = time.perf_counter() - t

    # 5.4.3 per participant
    t = time.perf_counter()
    pp = per_participant(cube, alpha)
    stats["per_participant"] = {
        "alpha": alpha, "n_significant": int(pp["significant"].sum()),
        "tests": {str(r.participant): {"chi2": _num(r.chi2), "p": _num(r.p)}
                  for r in pp.itertuples()}}
    tables["per_participant"] = pp
    timings["per_participant"] = time.perf_counter() - t

    # 5.4.4 Likert
    t = time.perf_counter()
    stats["likert"] = {}
    lk = kept.likert
    means = likert_means(lk, methods) if len(lk) else pd.DataFrame()
    tables["likert_means"] = means
    anova_rows, lk_posthoc = [], []
    likert_extra = {}
    if not len(lk):
        notes.append("no Likert answers: Part 2 is not analysed")
    for s in [s for s in STATEMENTS if len(lk) and s in set(lk["statement"])]:
        res = analyze_statement(lk, s, methods)
        a = res["anova"].iloc[0]
        ms = means[means["statement"] == s].set_index("method")
        stats["likert"][s] = {
            "mean": {m: _num(ms.loc[m, "mean"]) for m in methods},
            "anova": {"F": _num(a["F"]), "df1": _num(a["df1"]), "df2": _num(a["df2"]),
                      "p": _num(a["p"]), "eps_gg": _num(a["eps_gg"]), "p_gg": _num(a["p_gg"]),
                      "eta2_g": _num(a["eta2_g"])},
            "posthoc": _posthoc_list(res["posthoc"])}
        likert_extra[s] = {"ci95": {m: [_num(ms.loc[m, "ci_low"]), _num(ms.loc[m, "ci_high"])]
                                    for m in methods},
                           "mauchly_W": _num(a["mauchly_W"]),
                           "p_sphericity": _num(a["p_sphericity"]),
                           "sphericity": a["sphericity"], "n": int(a["n"])}
        if not math.isfinite(a["F"]):
            notes.append(f"Likert '{s}': the ANOVA is undefined (no variance in the scores)")
        anova_rows.append(res["anova"].assign(statement=s))
        lk_posthoc.append(res["posthoc"].assign(statement=s))
    if anova_rows:
        tables["likert_anova"] = pd.concat(anova_rows, ignore_index=True)
        tables["likert_posthoc"] = pd.concat(lk_posthoc, ignore_index=True)
    timings["likert"] = time.perf_counter() - t

    # beyond the paper
    t = time.perf_counter()
    pl = fit_plackett_luce(cube.ranks.reshape(-1, k), methods)
    if not pl["converged"]:
        notes.append("Plackett-Luce: the worths cannot be estimated (the maximum-likelihood "
                     "estimate does not exist when a method always wins or always loses)")
    tables["plackett_luce"] = pl["table"]
    pos = position_bias(cube)
    tables["position_bias"] = pos["table"]
    tables["rank_distribution"] = rank_distribution(cube)
    ptab = pl["table"].set_index("method")
    extras = {
        "plackett_luce": {
            "worth": {m: _num(ptab.loc[m, "worth"]) for m in methods},
            "ci95": {m: [_num(ptab.loc[m, "ci_low"]), _num(ptab.loc[m, "ci_high"])] for m in methods},
            "log_worth": {m: _num(ptab.loc[m, "log_worth"]) for m in methods},
            "se": {m: _num(ptab.loc[m, "se"]) for m in methods},
            "lr_test": {key: _num(v) for key, v in pl["lr_test"].items()},
            "n_rankings": pl["n_rankings"], "converged": pl["converged"]},
        "position_bias": {
            "mean_rank": {str(r.position): _num(r.mean_rank) for r in pos["table"].itertuples()},
            "friedman": (None if pos["friedman"] is None
                         else _friedman_dict(pos["friedman"].iloc[0]))},
        "agreement": {
            "overall_kendall_w": _num(fr["kendall_w"]),
            "by_identity_kendall_w": {str(r.identity): _num(r.kendall_w) for r in ident.itertuples()},
            "n_identities_significant": int(ident["significant"].sum()),
            "identities_significant": [str(i) for i in ident.loc[ident["significant"], "identity"]],
            "by_identity_p_holm": {str(r.identity): _num(r.p_holm) for r in ident.itertuples()}},
        "likert": likert_extra,
        "top_k_kendall_w": top_w,
    }
    timings["extras"] = time.perf_counter() - t

    people = kept.participants
    ages = pd.to_numeric(people["age"], errors="coerce").dropna()
    genders = people["gender"].fillna("unknown").replace("", "unknown").value_counts()
    stats["demographics"] = {
        "age_mean": _num(ages.mean()) if len(ages) else None,
        "age_sd": _num(ages.std(ddof=1)) if len(ages) > 1 else None,
        "age_min": _num(ages.min()) if len(ages) else None,
        "age_max": _num(ages.max()) if len(ages) else None,
        "n_age": int(len(ages)),
        "gender": {str(g): int(c) for g, c in genders.items()}}
    stats["exclusions"] = {"n_total": int(n_total), "n_excluded": int(len(excluded)),
                           "rules": rules.describe(),
                           "excluded": excluded.to_dict(orient="records")}
    stats["extras"] = extras
    stats["notes"] = notes
    stats = jsonable(stats)
    timings["total"] = time.perf_counter() - t0
    return AnalysisResult(stats=stats, tables=tables, notes=notes, timings=timings,
                          source=data.source)


def write_outputs(result: AnalysisResult, out, figures: bool = True) -> dict:
    """Write stats.json, tables/*.csv, figures/*.png and report.html into ``out``.

    Returns
    -------
    dict
        Paths written: ``stats``, ``report``, ``figures`` (list), ``tables`` (list).
    """
    from analysis.report import render_report
    out = Path(out)
    try:
        (out / TABLES_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"cannot create output folder {str(out)!r}: {exc.strerror}") from None
    t = time.perf_counter()
    stats_path = out / STATS_FILE
    stats_path.write_text(json.dumps(result.stats, indent=1, allow_nan=False) + "\n",
                          encoding="utf-8")
    table_paths = []
    for name, df in result.tables.items():
        path = out / TABLES_DIR / f"{name}.csv"
        keep_index = not isinstance(df.index, pd.RangeIndex)
        df.to_csv(path, index=keep_index)
        table_paths.append(path)
    result.timings["write_tables"] = time.perf_counter() - t
    figs = {}
    if figures:
        from analysis.figures import make_figures
        t = time.perf_counter()
        figs = make_figures(result, out / FIGURES_DIR)
        result.timings["figures"] = time.perf_counter() - t
    t = time.perf_counter()
    report_path = out / REPORT_FILE
    report_path.write_text(render_report(result, figs), encoding="utf-8")
    result.timings["report"] = time.perf_counter() - t
    return {"stats": stats_path, "report": report_path, "figures": list(figs.values()),
            "tables": table_paths}


def analyze(data_dir=None, tables=None, out=None, rules: ExclusionRules | None = None,
            figures: bool = True, source: str | None = None) -> AnalysisResult:
    """Load (a CSV folder, or export tables), analyse and (if ``out`` is given) write everything."""
    from analysis.data import load
    t = time.perf_counter()
    data = load(data_dir=data_dir, tables=tables, source=source)
    load_s = time.perf_counter() - t
    result = run_analysis(data, rules)
    result.timings["load"] = load_s
    if out is not None:
        write_outputs(result, out, figures=figures)
    return result
