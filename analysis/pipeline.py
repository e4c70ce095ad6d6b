"""The whole analysis: data -> statistics (stats.json) -> figures, tables, report.

:func:`run_analysis` computes everything from validated :class:`StudyData`;
:func:`write_outputs` writes ``stats.json``, ``report.html`` (self-contained),
``figures/*.png`` and ``tables/*.csv``; :func:`analyze` does both.
"""
from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from caristudy_common.jsonable import jsonable

from analysis.constants import ALPHA, FIGURES_DIR, REPORT_FILE, STATS_FILE, TABLES_DIR, TOP_K
from analysis.data import StudyData, design_of
from analysis.design import Design
from analysis.exclusions import ExclusionRules, apply_exclusions
from analysis.likert import analyze_statement, likert_means
from analysis.plackett_luce import fit_plackett_luce
from analysis.rankings import (average_ranks, by_identity, family, identity_method_means,
                               per_participant, per_participant_top1, position_bias, rank_cube,
                               rank_distribution, top_k_counts)
from analysis.replication import replicate
from analysis.stats import MAUCHLY_UNDEFINED
from caristudy_common.errors import BadInput

# One participant is a pilot: the report says what is undefined with one.
MIN_PARTICIPANTS = 1


@dataclass
class AnalysisResult:
    """Everything the analysis found.

    Attributes
    ----------
    stats : dict
        The ``stats.json`` content (contract keys of DESIGN.md, plus extras).
    design : Design
        The design analysed (methods, labels, statements, scale).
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
    design: Design | None = None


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


class Timings(dict):
    """Seconds per stage; :meth:`stage` times one ``with`` block (repeats add up)."""

    @contextmanager
    def stage(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self[name] = self.get(name, 0.0) + time.perf_counter() - t


@dataclass
class _Run:
    """What the sections of :func:`run_analysis` read and fill in."""

    kept: StudyData
    cube: object
    methods: list
    alpha: float
    stats: dict
    tables: dict
    notes: list
    design: Design
    paper: bool = False
    extras: dict = field(default_factory=dict)


def _section_average_rank(r: _Run) -> None:
    """5.4.1: Friedman on the participants' average ranks, Wilcoxon post-hoc."""
    methods = r.methods
    avg = average_ranks(r.cube)
    fam = family(avg, "avg_rank", methods)
    fr = fam["friedman"].iloc[0]
    mean_rank = avg.groupby("method")["avg_rank"].mean().reindex(methods)
    r.stats["average_rank"] = {"mean": {m: _num(mean_rank[m]) for m in methods},
                               "friedman": _friedman_dict(fr),
                               "posthoc": _posthoc_list(fam["posthoc"])}
    if not math.isfinite(fr["chi2"]):
        r.notes.append("average ranks: the Friedman test is undefined (every participant gave "
                       "every method the same average rank)")
    _undefined_pairs(r, "average ranks", fam["posthoc"])
    r.tables["average_ranks"] = avg.pivot(index="participant", columns="method",
                                          values="avg_rank")[methods]
    r.tables["average_rank_posthoc"] = fam["posthoc"]
    r.extras["overall_kendall_w"] = _num(fr["kendall_w"])


def _undefined_pairs(r: _Run, family_name: str, posthoc: pd.DataFrame) -> None:
    """A note naming the post-hoc pairs whose Wilcoxon test is undefined (no difference)."""
    bad = posthoc[posthoc["p"].isna()]
    if len(bad):
        pairs = ", ".join(f"{r.design.label(a)} \u2013 {r.design.label(b)}"
                          for a, b in zip(bad["a"], bad["b"]))
        r.notes.append(f"{family_name}: the Wilcoxon test is undefined for {len(bad)} of "
                       f"{len(posthoc)} pair(s) ({pairs}): every participant's difference is "
                       f"zero")


def _section_by_identity(r: _Run) -> None:
    """5.4.1 (second half): one Friedman test per identity, participants as blocks."""
    ident = by_identity(r.cube, r.alpha)
    r.stats["by_identity"] = {str(x.identity): {"chi2": _num(x.chi2), "df": int(x.df),
                                                "p": _num(x.p)} for x in ident.itertuples()}
    r.tables["by_identity"] = ident
    r.tables["identity_method_mean_rank"] = identity_method_means(r.cube)
    undefined = ident.loc[ident["chi2"].isna(), "identity"].astype(str).tolist()
    if undefined:
        r.notes.append(f"per identity: the Friedman test is undefined for {len(undefined)} "
                       f"identit{'y' if len(undefined) == 1 else 'ies'} ({', '.join(undefined)}): "
                       f"every participant ranked the methods of that identity alike in ties, "
                       f"or nobody ranked it completely")


def _section_top_k(r: _Run) -> None:
    """5.4.2: Friedman on the Top-X counts, Wilcoxon post-hoc."""
    r.stats["top_k"] = {}
    top_rows, top_w = [], {}
    skipped = [x for x in TOP_K if x >= len(r.methods)]
    if skipped:
        r.notes.append(f"Top-{'/'.join(map(str, skipped))}: not computed with "
                       f"{len(r.methods)} methods (Top-X compares methods only for X below the "
                       f"number of methods: every method is in the top {len(r.methods)} of "
                       f"every trial)")
    for x in TOP_K:
        if x >= len(r.methods):
            continue
        cnt = top_k_counts(r.cube, x)
        f = family(cnt, "count", r.methods)
        row = f["friedman"].iloc[0]
        top_w[str(x)] = _num(row["kendall_w"])
        r.stats["top_k"][str(x)] = {"friedman": _friedman_dict(row, w=False),
                                    "posthoc": _posthoc_list(f["posthoc"])}
        if not math.isfinite(row["chi2"]):
            r.notes.append(f"Top-{x}: the Friedman test is undefined (every participant's "
                           f"counts are tied across methods)")
        _undefined_pairs(r, f"Top-{x} counts", f["posthoc"])
        top_rows.append(f["posthoc"].assign(top=x))
        r.tables[f"top{x}_counts"] = cnt.pivot(index="participant", columns="method",
                                               values="count")[r.methods]
    if top_rows:
        r.tables["top_k_posthoc"] = pd.concat(top_rows, ignore_index=True)
    r.extras["top_k_kendall_w"] = top_w


def _tests_dict(df: pd.DataFrame) -> dict:
    return {str(x.participant): {"chi2": _num(x.chi2), "p": _num(x.p)} for x in df.itertuples()}


def _section_per_participant(r: _Run) -> None:
    """5.4.3: one Friedman test per participant, on ranks and on the Top-1 indicator."""
    pp = per_participant(r.cube, r.alpha)
    r.stats["per_participant"] = {"alpha": r.alpha, "n_significant": int(pp["significant"].sum()),
                                  "tests": _tests_dict(pp)}
    r.tables["per_participant"] = pp
    top1 = per_participant_top1(r.cube, r.alpha)
    sig = top1[top1["significant"]]
    r.stats["per_participant_top1"] = {"alpha": r.alpha,
                                       "n_significant": int(top1["significant"].sum()),
                                       "tests": _tests_dict(top1)}
    r.tables["per_participant_top1"] = top1
    single = sig["single_method"].dropna()
    r.extras["per_participant_top1"] = {
        "n_single_method": int(len(single)),
        "single_method_counts": {str(m): int(c) for m, c in single.value_counts().items()},
        "n_undefined": int(top1["chi2"].isna().sum())}


def _section_likert(r: _Run) -> None:
    """5.4.4: one-way repeated-measures ANOVA per statement, Wilcoxon post-hoc."""
    methods = r.methods
    r.stats["likert"] = {}
    lk = r.kept.likert
    statements = list(r.design.statements)
    means = likert_means(lk, methods, statements) if len(lk) else pd.DataFrame()
    r.tables["likert_means"] = means
    anova_rows, lk_posthoc, likert_extra = [], [], {}
    if not len(lk):
        r.notes.append("no Likert answers: Part 2 is not analysed")
    present = set(lk["statement"].unique()) if len(lk) else set()
    for s in [s for s in statements if s in present]:
        res = analyze_statement(lk, s, methods)
        a = res["anova"].iloc[0]
        ms = means[means["statement"] == s].set_index("method")
        r.stats["likert"][s] = {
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
            r.notes.append(f"Likert '{s}': the ANOVA is undefined ({_anova_reason(a)})")
        elif len(methods) > 2 and not math.isfinite(a["p_sphericity"]):
            r.notes.append(f"Likert '{s}': {MAUCHLY_UNDEFINED} (n = {int(a['n'])}, "
                           f"{len(methods)} methods); the Greenhouse-Geisser epsilon is still "
                           f"computed, at its lower bound 1/(k - 1) when n = 2")
        _undefined_pairs(r, f"Likert '{s}'", res["posthoc"])
        anova_rows.append(res["anova"].assign(statement=s))
        lk_posthoc.append(res["posthoc"].assign(statement=s))
    if anova_rows:
        r.tables["likert_anova"] = pd.concat(anova_rows, ignore_index=True)
        r.tables["likert_posthoc"] = pd.concat(lk_posthoc, ignore_index=True)
    r.extras["likert"] = likert_extra


def _anova_reason(a) -> str:
    """Why a repeated-measures ANOVA row is undefined."""
    if int(a["n"]) < 2:
        return f"{int(a['n'])} participant(s) with every method's score: it needs at least 2"
    if math.isinf(a["F"]):
        return ("no residual variance: every participant's scores differ between methods in "
                "exactly the same way, F is infinite")
    return "no variance in the scores within participants"


#: stats.json's ``replication`` for a design that is not the paper's.
REPLICATION_SKIPPED = ("the design is not the paper's (its five methods edfm, sela, geo1, geo2, "
                       "deep in this order, its three statements identity, expected, like, "
                       "5 points); the paper's published values compare with it only with "
                       "--paper")


def _section_replication(r: _Run) -> None:
    """The paper's published values beside this study's (analysis.replication).

    Only for the paper's design, or in paper mode; otherwise ``replication`` is
    ``{"skipped": reason}`` and there is no replication table.
    """
    if not (r.design.is_paper or r.paper):
        d = r.design
        r.stats["replication"] = {"skipped": REPLICATION_SKIPPED + (
            f"; this study: methods {', '.join(d.methods)}; statements "
            f"{', '.join(d.statements) or 'none'}; {d.points} points")}
        return
    top1 = r.tables["per_participant_top1"]
    r.stats["replication"] = replicate(r.stats, r.tables, n_single_method=int(
        top1.loc[top1["significant"], "single_method"].notna().sum()), alpha=r.alpha)
    r.tables["replication"] = pd.DataFrame(r.stats["replication"]["claims"])


def _section_beyond(r: _Run) -> None:
    """Beyond the paper: Plackett-Luce, position bias, agreement."""
    methods, cube = r.methods, r.cube
    pl = fit_plackett_luce(cube.ranks.reshape(-1, len(methods)), methods)
    if not pl["converged"]:
        r.notes.append("Plackett-Luce: the worths cannot be estimated (the maximum-likelihood "
                       "estimate does not exist when a method always wins or always loses)")
    r.tables["plackett_luce"] = pl["table"]
    pos = position_bias(cube)
    if pos["friedman"] is None:
        r.notes.append(f"position bias: {pos['reason']}")
    r.tables["position_bias"] = pos["table"]
    r.tables["rank_distribution"] = rank_distribution(cube)
    ptab = pl["table"].set_index("method")
    ident = r.tables["by_identity"]
    r.extras["plackett_luce"] = {
        "worth": {m: _num(ptab.loc[m, "worth"]) for m in methods},
        "ci95": {m: [_num(ptab.loc[m, "ci_low"]), _num(ptab.loc[m, "ci_high"])] for m in methods},
        "log_worth": {m: _num(ptab.loc[m, "log_worth"]) for m in methods},
        "se": {m: _num(ptab.loc[m, "se"]) for m in methods},
        "lr_test": {key: _num(v) for key, v in pl["lr_test"].items()},
        "n_rankings": pl["n_rankings"], "converged": pl["converged"]}
    r.extras["position_bias"] = {
        "mean_rank": {str(x.position): _num(x.mean_rank) for x in pos["table"].itertuples()},
        "friedman": (None if pos["friedman"] is None
                     else _friedman_dict(pos["friedman"].iloc[0]))}
    if pos["friedman"] is None:
        r.extras["position_bias"]["undefined"] = pos["reason"]
    r.extras["agreement"] = {
        "overall_kendall_w": r.extras["overall_kendall_w"],
        "by_identity_kendall_w": {str(x.identity): _num(x.kendall_w) for x in ident.itertuples()},
        "n_identities_significant": int(ident["significant"].sum()),
        "identities_significant": [str(i) for i in ident.loc[ident["significant"], "identity"]],
        "by_identity_p_holm": {str(x.identity): _num(x.p_holm) for x in ident.itertuples()}}


# In the order of the paper's section 5.4; each fills its part of stats and tables.
SECTIONS = (("average_rank", _section_average_rank),      # 5.4.1
            ("by_identity", _section_by_identity),        # 5.4.1
            ("top_k", _section_top_k),                    # 5.4.2
            ("per_participant", _section_per_participant),  # 5.4.3
            ("likert", _section_likert),                  # 5.4.4
            ("extras", _section_beyond),
            ("replication", _section_replication))


def _demographics(people: pd.DataFrame) -> dict:
    ages = pd.to_numeric(people["age"], errors="coerce").dropna()
    genders = people["gender"].fillna("unknown").replace("", "unknown").value_counts()
    return {"age_mean": _num(ages.mean()) if len(ages) else None,
            "age_sd": _num(ages.std(ddof=1)) if len(ages) > 1 else None,
            "age_min": _num(ages.min()) if len(ages) else None,
            "age_max": _num(ages.max()) if len(ages) else None,
            "n_age": int(len(ages)),
            "gender": {str(g): int(c) for g, c in genders.items()}}


def _section_versions_and_conditions(data: StudyData, rules, alpha, paper, stats, tables,
                                     notes) -> None:
    """Which version(s) and pilots were analysed (analysis.versions); with between-subject
    conditions, each condition's analysis and their comparison (analysis.conditions)."""
    selection = getattr(data, "selection", None)
    if selection is not None:
        stats.update(selection.stats())
        notes.extend(selection.notes)
    if getattr(data, "by_condition", None):
        from analysis.conditions import analyze_conditions
        stats["conditions"], more, extra = analyze_conditions(
            data, rules, lambda d: run_analysis(d, rules, alpha=alpha, paper=paper))
        notes.extend(more)
        tables.update(extra)


def run_analysis(data: StudyData, rules: ExclusionRules | None = None,
                 alpha: float = ALPHA, paper: bool = False) -> AnalysisResult:
    """Compute every statistic of the paper's section 5.4 and the extras.

    Parameters
    ----------
    data : StudyData
        Validated answers (see :func:`analysis.data.load`).
    rules : ExclusionRules, optional
        Applied first; default: completed participants with complete data.
    alpha : float
        Significance level for counting significant identities and participants.
    paper : bool
        Paper mode: the report calls post-hoc pairs significant on the
        uncorrected p, as the paper does; by default it uses Holm's p.
        ``stats.json`` holds both either way (``mode`` says which the report used).
        Paper mode also gives the paper's labels to the paper's method ids and
        adds the replication table whatever the design; without it the
        replication table is there only for the paper's design.

    Raises
    ------
    BadInput
        When no participant remains after the exclusions.  One participant
        gives a report, with the reasons for what is undefined.
    """
    timings = Timings()
    with timings.stage("total"):
        with timings.stage("exclusions"):
            rules = rules or ExclusionRules()
            n_total = len(data.participants)
            kept, excluded, notes = apply_exclusions(data, rules)
            n = kept.rankings["participant"].nunique()
            if n < MIN_PARTICIPANTS:
                where = f" in {data.source}" if data.source else ""
                raise BadInput(f"{n} participant(s) with complete answers left{where} after the "
                               f"exclusions ({len(excluded)} of {n_total} excluded); the "
                               f"analysis needs at least {MIN_PARTICIPANTS}")
            methods = list(kept.methods)
            design = design_of(kept)
            if paper:
                design = design.with_paper_labels()
        with timings.stage("cube"):
            cube = rank_cube(kept.rankings, methods)
        stats = {"n_participants": int(n), "methods": methods,
                 "mode": {"name": "paper" if paper else "recommended",
                          "posthoc_p": "p" if paper else "p_holm", "alpha": alpha}}
        run = _Run(kept=kept, cube=cube, methods=methods, alpha=alpha, stats=stats,
                   tables={"exclusions": excluded}, notes=notes, design=design, paper=paper)
        if n == 1:
            notes.append("1 participant: the tests across participants (Friedman on average "
                         "ranks and Top-X counts, per identity, Wilcoxon pairs) have a single "
                         "block; their values are what R gives, but they say nothing about other "
                         "participants; the Likert ANOVAs need at least 2")
        for name, section in SECTIONS:
            with timings.stage(name):
                section(run)
        stats["demographics"] = _demographics(kept.participants)
        stats["exclusions"] = {"n_total": int(n_total), "n_excluded": int(len(excluded)),
                               "rules": rules.describe(),
                               "excluded": excluded.to_dict(orient="records")}
        ex = run.extras
        stats["extras"] = {key: ex[key] for key in ("plackett_luce", "position_bias", "agreement",
                                                    "likert", "top_k_kendall_w",
                                                    "per_participant_top1")}
        stats["partial_trials"] = data.partial_trials
        if not design.is_paper:
            # The paper's design keeps the stats.json it always had: no "design" key.
            stats["design"] = design.describe()
        if data.partial_trials:
            notes.append(f"{data.partial_trials} ranking trial(s) ranked fewer than every method "
                         "(the study app left flagged images out of them) and are left out of "
                         "the rank statistics, which compare methods within complete trials"
                         + ("" if getattr(data.selection, "present", None) else
                            "; if the study's design changed while it ran, the export has no "
                            "study_version column to tell the designs apart"))
        _section_versions_and_conditions(data, rules, alpha, paper, stats, run.tables, notes)
        stats["notes"] = notes
        stats = jsonable(stats)
    return AnalysisResult(stats=stats, tables=run.tables, notes=notes, timings=timings,
                          source=data.source, design=design)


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
    timings = result.timings if isinstance(result.timings, Timings) else Timings(result.timings)
    result.timings = timings
    stats_path = out / STATS_FILE
    table_paths = []
    with timings.stage("write_tables"):
        stats_path.write_text(json.dumps(result.stats, indent=1, allow_nan=False) + "\n",
                              encoding="utf-8")
        for name, df in result.tables.items():
            path = out / TABLES_DIR / f"{name}.csv"
            keep_index = not isinstance(df.index, pd.RangeIndex)
            df.to_csv(path, index=keep_index)
            table_paths.append(path)
    figs = {}
    if figures:
        from analysis.figures import make_figures
        with timings.stage("figures"):
            figs = make_figures(result, out / FIGURES_DIR)
            if getattr(result, "pairwise", None) is not None:  # issue #34
                from analysis.pairwise_section import FIGURE, scale_figure
                figs[FIGURE] = scale_figure(result.pairwise.table, out / FIGURES_DIR / f"{FIGURE}.png",
                                            labels=getattr(result.design, "labels", None))
    report_path = out / REPORT_FILE
    with timings.stage("report"):
        report_path.write_text(render_report(result, figs), encoding="utf-8")
    return {"stats": stats_path, "report": report_path, "figures": list(figs.values()),
            "tables": table_paths}


def analyze(data_dir=None, tables=None, out=None, rules: ExclusionRules | None = None,
            figures: bool = True, source: str | None = None,
            paper: bool = False) -> AnalysisResult:
    """Load (a CSV folder, or export tables), analyse and (if ``out`` is given) write everything."""
    from analysis.data import load
    load_timer = Timings()
    with load_timer.stage("load"):
        data = load(data_dir=data_dir, tables=tables, source=source)
    result = run_analysis(data, rules, paper=paper)
    result.timings.update(load_timer)
    if out is not None:
        write_outputs(result, out, figures=figures)
    return result
