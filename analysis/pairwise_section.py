"""The pairwise part of ``caristudy analyze`` (issue #34): ``stats.json`` key
``pairwise``, its tables, the scale figure and the report's section.

:func:`read_pairwise` takes ``pairwise.csv`` from a data folder (or the export's
``pairwise`` table) and keeps the participants the analysis keeps (completed
ones, as for the rankings); :func:`pairwise_section` scales it
(:func:`analysis.pairwise.analyze_pairwise`) and, when the same data has
rankings, adds how far the two orders of the methods agree.  A study whose Part
1 was pairwise only (no ranking rows) is analysed by :func:`analyze_pairwise_only`.

``stats["pairwise"]`` is :func:`analysis.pairwise.analyze_pairwise`'s ``stats``
(docs/pairwise.md lists its keys: ``jod``, ``ci_low``, ``ci_high``,
``bradley_terry``, ``by_identity``, ``consistency``, ...) plus

* ``n_no_difference``: answers "no difference" (left out of the scaling, which
  is of forced choices);
* ``ranking_agreement`` (both tasks in the data): ``kendall_tau`` between the
  order of the pooled JOD scores and the order of the mean average ranks (rank
  1 = best, so the ranks are negated), ``ci_low``/``ci_high`` (95 %, percentile
  bootstrap: each JOD bootstrap sample paired with a resample of the ranking
  participants), ``n_ranking_participants``, ``methods`` (those in both).
"""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import kendalltau

from caristudy_common.contract import PAIRWISE_COLUMNS, PAIRWISE_FILE
from caristudy_common.errors import BadInput

from analysis.pairwise import analyze_pairwise, scale_figure

#: bootstrap samples of the analysis' intervals (docs/pairwise.md: ~18 ms a sample
#: for 13 scopes of 8 methods on the 2-core machine; pwcmp suggests 500-2000)
BOOTSTRAP = 200
SEED = 0
FIGURE = "pairwise_scale"


def read_pairwise(data_dir=None, tables=None) -> pd.DataFrame | None:
    """``pairwise.csv`` (or ``tables["pairwise"]``) as read, or None where there is none."""
    if tables is not None:
        df = tables.get("pairwise")
        return None if df is None else df.copy()
    path = Path(data_dir) / PAIRWISE_FILE
    if not path.is_file():
        return None
    try:
        df = pd.read_csv(path, dtype={c: "string" for c in ("participant", "identity", "left",
                                                            "right", "chosen")},
                         keep_default_na=False, na_values=[""])
    except pd.errors.EmptyDataError:
        raise BadInput(f"{path}: the file is empty (expected the header "
                       f"{','.join(PAIRWISE_COLUMNS)})") from None
    missing = [c for c in PAIRWISE_COLUMNS if c not in df.columns]
    if missing:
        raise BadInput(f"{path}: lacks the column(s) {', '.join(missing)} (the header is "
                       f"{','.join(PAIRWISE_COLUMNS)}, further columns may follow)")
    return df


def _kept(df: pd.DataFrame, participants: pd.DataFrame | None, keep=None) -> pd.DataFrame:
    """The rows of the participants the analysis keeps: ``keep`` (ids), else the
    completed ones of ``participants`` (all when there is no participants table)."""
    if keep is not None:
        return df[df["participant"].astype(str).isin(set(map(str, keep)))]
    if participants is None or "status" not in participants:
        return df
    done = set(participants.loc[participants["status"] == "completed", "participant"].astype(str))
    return df[df["participant"].astype(str).isin(done)]


def pairwise_section(df: pd.DataFrame, methods=None, rankings: pd.DataFrame | None = None,
                     participants: pd.DataFrame | None = None, keep=None,
                     bootstrap: int = BOOTSTRAP, seed: int = SEED):
    """(stats, tables, result) of the pairwise answers ``df``.

    ``methods``: the study's order (default: those seen); ``rankings``: the
    long ranking table of the same study, for the agreement of the two orders.
    """
    df = _kept(df, participants, keep)
    chosen = df["chosen"]
    no_diff = chosen.isna() | (chosen.astype(str) == "")
    forced = df[~no_diff].copy()
    if forced.empty:
        raise BadInput("pairwise.csv has no forced-choice answer of a kept participant to scale")
    seen = set(forced["left"].astype(str)) | set(forced["right"].astype(str))
    order = ([m for m in methods if m in seen] + sorted(seen - set(methods))
             if methods is not None else None)
    res = analyze_pairwise(forced, order, bootstrap=bootstrap, seed=seed)
    stats = dict(res.stats)
    stats["n_no_difference"] = int(no_diff.sum())
    tables = {"pairwise_scale": res.table, "pairwise_consistency": res.consistency}
    if rankings is not None and len(rankings):
        stats["ranking_agreement"] = ranking_agreement(stats, res.bootstrap.get("pooled"),
                                                       rankings, bootstrap, seed)
    return stats, tables, res


def ranking_agreement(stats: dict, boot_jod, rankings: pd.DataFrame, bootstrap: int,
                      seed: int) -> dict:
    """Kendall's tau between the pooled JOD order and the ranking task's order."""
    methods = [m for m in stats["methods"] if m in set(rankings["method"].astype(str))]
    if len(methods) < 2:
        return {"methods": methods, "kendall_tau": None, "ci_low": None, "ci_high": None,
                "n_ranking_participants": int(rankings["participant"].nunique()),
                "undefined": "fewer than 2 methods in both tasks"}
    rk = rankings[rankings["method"].astype(str).isin(methods)]
    per = rk.groupby(["participant", "method"])["rank"].mean().unstack()[methods]
    jod = np.array([stats["jod"][m] for m in methods], dtype=float)
    tau = float(kendalltau(jod, -per.mean().to_numpy()).statistic)
    out = {"methods": methods, "kendall_tau": tau, "ci_low": None, "ci_high": None,
           "n_ranking_participants": int(len(per))}
    if boot_jod is not None and bootstrap > 0:
        index = [stats["methods"].index(m) for m in methods]
        rng = np.random.default_rng([seed, 34])
        arr = per.to_numpy(float)
        taus = []
        for b in range(len(boot_jod)):
            sample = arr[rng.integers(0, len(arr), len(arr))]
            t = kendalltau(np.asarray(boot_jod[b])[index], -np.nanmean(sample, axis=0)).statistic
            if np.isfinite(t):
                taus.append(t)
        if taus:
            out["ci_low"], out["ci_high"] = (float(v) for v in np.percentile(taus, [2.5, 97.5]))
        out["bootstrap"] = {"samples": len(taus), "over": "participants of each task, "
                                                          "independently", "percentile": "linear"}
    return out


def _f(x, digits=2):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def section_html(stats: dict, figure_src: str | None = None, label=None) -> str:
    """The report's "Pairwise comparisons" section (HTML), as a results section states it."""
    label = label or (lambda m: m)
    jod = stats["jod"]
    order = sorted(jod, key=lambda m: -(jod[m] if jod[m] is not None else -np.inf))
    rows = "".join(
        f"<tr><td>{html.escape(label(m))}</td><td>{_f(jod[m])}</td>"
        f"<td>[{_f(stats['ci_low'].get(m))}, {_f(stats['ci_high'].get(m))}]</td>"
        f"<td>{_f(stats['bradley_terry'].get(m))}</td></tr>" for m in order)
    cons = stats["consistency"]
    parts = [
        "<h2>Pairwise comparisons</h2>",
        f"<p class=\"result\">{stats['n_participants']} participants gave {stats['n_answers']} "
        "forced-choice answers"
        + (f" ({stats['n_no_difference']} further answers of \u201cno difference\u201d are left "
           "out of the scaling)" if stats.get("n_no_difference") else "")
        + ". Thurstone Case V scaling (pwcmp's maximum-likelihood scaling with its Gaussian "
        "prior, 1 JOD = 75 % preference, mean 0) orders the methods "
        + " &gt; ".join(f"{html.escape(label(m))} ({_f(jod[m])} JOD)" for m in order)
        + f"; 95 % bootstrap intervals over participants ({stats['bootstrap']['samples']} "
        "samples) in the table. A Bradley\u2013Terry fit (choix) agrees with Kendall's "
        f"\u03c4 = {_f(stats.get('bt_kendall_tau'))} (largest difference "
        f"{_f(stats.get('bt_max_abs_diff'))} in JOD-like units).</p>",
        "<table><tr><th>Method</th><th>JOD</th><th>95 % CI</th><th>Bradley\u2013Terry</th></tr>"
        + rows + "</table>",
        f"<p class=\"result\">Consistency: the mean share of circular triads per participant is "
        f"{_f(cons.get('mean_circular_share'))} ({cons.get('n_with_triads', 0)} participants "
        "answered all three pairs of some triple; random answers give 0.25).</p>"]
    agree = stats.get("ranking_agreement")
    if agree:
        ci = (f", 95 % CI [{_f(agree['ci_low'])}, {_f(agree['ci_high'])}]"
              if agree.get("ci_low") is not None else "")
        parts.append(
            f"<p class=\"result\">Ranking and pairwise orders of the {len(agree['methods'])} "
            f"methods in both tasks agree with Kendall's \u03c4 = {_f(agree['kendall_tau'])}{ci} "
            f"({agree['n_ranking_participants']} ranking participants).</p>")
    if figure_src:
        parts.append(f"<figure><img alt=\"JOD scale with 95 % intervals, pooled and per "
                     f"identity\" src=\"{figure_src}\"></figure>")
    return "\n".join(parts)


def _data_uri(path) -> str:
    """A PNG as a data URI (the report is one file)."""
    import base64
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def write_pairwise(out, stats: dict, tables: dict, result, labels=None, figures: bool = True):
    """Tables (``tables/*.csv``) and the figure (``figures/pairwise_scale.png``);
    returns the figure's path or None."""
    out = Path(out)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    for name, df in tables.items():
        df.to_csv(out / "tables" / f"{name}.csv", index=False)
    if not figures:
        return None
    return scale_figure(result.table, out / "figures" / f"{FIGURE}.png", labels=labels)


def analyze_pairwise_only(df: pd.DataFrame, participants: pd.DataFrame | None, out=None,
                          methods=None, figures: bool = True, source: str = "",
                          bootstrap: int = BOOTSTRAP) -> dict:
    """A study with pairwise trials and no ranking: ``stats.json`` (``n_participants``,
    ``methods``, ``pairwise``, ``notes``) and a report of the pairwise section."""
    stats_pw, tables, res = pairwise_section(df, methods, participants=participants,
                                             bootstrap=bootstrap)
    stats = {"n_participants": stats_pw["n_participants"], "methods": stats_pw["methods"],
             "pairwise": stats_pw,
             "notes": ["pairwise trials only: the ranking statistics (average_rank, top_k, "
                       "per_participant, ...) are not computed"]}
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "stats.json").write_text(json.dumps(stats, indent=1, allow_nan=False) + "\n",
                                        encoding="utf-8")
        fig = write_pairwise(out, stats_pw, tables, res, figures=figures)
        body = section_html(stats_pw, _data_uri(fig) if fig else None)
        (out / "report.html").write_text(
            "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>Pairwise "
            "study report</title></head><body><h1>Pairwise study report</h1>"
            f"<p>Data: {html.escape(source)}</p>" + body + "</body></html>\n", encoding="utf-8")
    return stats


def attach(result, pairwise: pd.DataFrame, participants=None, methods=None, rankings=None,
           bootstrap: int = BOOTSTRAP) -> None:
    """Add the pairwise section to a ranking study's ``AnalysisResult`` (both tasks
    ran): ``stats["pairwise"]``, its tables, and ``result.pairwise`` (the
    :class:`~analysis.pairwise.PairwiseResult`, for the figure).  The
    participants kept are the completed ones less those the ranking analysis excluded
    among its own (a participant with pairwise answers only is kept by status)."""
    excluded = {str(e.get("participant")) for e in result.stats.get("exclusions", {})
                .get("excluded", [])}
    if rankings is not None:  # a pairwise-only participant (between-subject) is not
        # excluded for having no rankings: only for what excluded a ranking participant
        excluded &= set(rankings["participant"].astype(str))
    df = _kept(pairwise, participants)
    df = df[~df["participant"].astype(str).isin(excluded)]
    if rankings is not None:
        rankings = rankings[~rankings["participant"].astype(str).isin(excluded)]
    stats, tables, res = pairwise_section(df, methods or result.stats["methods"], rankings,
                                          bootstrap=bootstrap)
    result.stats["pairwise"] = json.loads(json.dumps(stats, allow_nan=False))
    result.tables.update(tables)
    result.pairwise = res
