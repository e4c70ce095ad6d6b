"""The report's figures as PNG files (matplotlib, headless).

One function per figure, each taking the result tables and a path; the paper's
figure each one corresponds to is named in its docstring.

Figures are :class:`matplotlib.figure.Figure` objects drawn on an Agg canvas
directly, without pyplot (no display, no global figure registry, and pyplot's
import is not paid for), created at the resolution they are saved at: the text
sizes that ``tight_layout`` measures are then cached for the draw that saves the
file, instead of being measured again at another resolution.
"""
from __future__ import annotations

import gc
import multiprocessing
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import matplotlib

# No display: figures are files.  Named, too, so that reading rcParams (boxplot
# does) does not import pyplot to resolve the default backend.
matplotlib.use("Agg")
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from analysis.constants import METHOD_LABELS, STATEMENT_TEXT  # noqa: E402
from caristudy_common.errors import BadInput  # noqa: E402

DPI = 110
# Rank 1 (best) .. 5 (worst): a sequential palette, dark = good.
RANK_COLORS = ["#1a9850", "#91cf60", "#d9ef8b", "#fc8d59", "#d73027"]
METHOD_COLOR = "#4c72b0"
FIGURE_FILES = {
    "average_rank_box": "average_rank_box.png",
    "rank_distribution": "rank_distribution.png",
    "identity_heatmap": "identity_heatmap.png",
    "plackett_luce": "plackett_luce.png",
    "position_bias": "position_bias.png",
}


def _labels(methods, labels=None):
    """Display names: ``labels`` (the design's), else the paper's for its ids."""
    names = METHOD_LABELS if labels is None else labels
    return [names.get(m, m) for m in methods]


def _rank_colors(k: int) -> list:
    """One colour per rank, dark green (best) to red (worst): the paper's five for k = 5."""
    if k == len(RANK_COLORS):
        return RANK_COLORS
    cmap = matplotlib.colormaps["RdYlGn_r"]
    return [matplotlib.colors.to_hex(cmap(0.05 + 0.9 * j / max(k - 1, 1))) for j in range(k)]


def _subplots(figsize) -> tuple[Figure, object]:
    """A figure of ``figsize`` inches at :data:`DPI` on its own Agg canvas, and its axes."""
    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig, fig.subplots()


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    return path


def average_rank_box(avg: pd.DataFrame, means: dict, path: Path, labels=None) -> Path:
    """Box plot of participants' average ranks per method (paper Fig. 10)."""
    methods = list(avg.columns)
    fig, ax = _subplots((6.4, 4.2))
    data = [avg[m].to_numpy() for m in methods]
    ax.boxplot(data, tick_labels=_labels(methods, labels), widths=0.55, patch_artist=True,
               boxprops={"facecolor": "#dbe5f1", "edgecolor": "#333"},
               medianprops={"color": "#c44e52", "linewidth": 2},
               flierprops={"marker": ".", "markersize": 3, "alpha": 0.4})
    ax.plot(range(1, len(methods) + 1), [means[m] for m in methods], "D", color="#222",
            markersize=5, label="mean", zorder=3)
    k = len(methods)
    ax.set_ylim(0.8, k + 0.2)
    ax.set_yticks(range(1, k + 1))
    ax.set_ylabel("average rank over identities (1 = best)")
    ax.set_title(f"Average rank per method (n = {len(avg)} participants)")
    ax.invert_yaxis()  # best at the top
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="lower right", frameon=False)
    return _save(fig, path)


def rank_distribution(dist: pd.DataFrame, path: Path, labels=None) -> Path:
    """Stacked share of each rank per method (paper Fig. 11)."""
    methods = list(dist.index)
    ranks = list(dist.columns)
    fig, ax = _subplots((7.2, 3.8))
    left = np.zeros(len(methods))
    y = np.arange(len(methods))
    colors = _rank_colors(len(ranks))
    for j, r in enumerate(ranks):
        v = dist[r].to_numpy()
        ax.barh(y, v, left=left, color=colors[j], edgecolor="white",
                label=f"rank {r}")
        for yi, (l, w) in enumerate(zip(left, v)):
            if w >= 0.06:
                ax.text(l + w / 2, yi, f"{100 * w:.0f}%", ha="center", va="center", fontsize=8)
        left += v
    ax.set_yticks(y, _labels(methods, labels))
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.xaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
    ax.set_xlabel("share of trials")
    ax.set_title(f"Distribution of ranks per method (Top-1 ... Top-{len(ranks)})")
    ax.legend(ncol=len(ranks), loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    return _save(fig, path)


def likert_means_plot(means: pd.DataFrame, statement: str, posthoc: pd.DataFrame | None,
                      path: Path, key: str = "p_holm", labels=None, text=None, points: int = 5,
                      ends=("Strongly disagree", "Strongly agree")) -> Path:
    """Mean Likert score with 95% CI per method for one statement (paper Figs. 12-14);
    brackets mark the pairs whose ``key`` column ("p_holm" or "p") is below .05.

    ``labels``: method display names; ``text``: the statement's wording;
    ``points``: the scale's (scores 1..points); ``ends``: its end labels, or ()
    when unknown."""
    fig = likert_figure(means, statement, posthoc, key, labels, text, points, ends)
    return _save(fig, path)


def likert_figure(means: pd.DataFrame, statement: str, posthoc: pd.DataFrame | None,
                  key: str = "p_holm", labels=None, text=None, points: int = 5,
                  ends=("Strongly disagree", "Strongly agree")) -> Figure:
    """The figure of :func:`likert_means_plot`, not yet laid out or saved."""
    sub = means[means["statement"] == statement]
    methods = list(sub["method"])
    m = sub["mean"].to_numpy()
    err = np.vstack([m - sub["ci_low"].to_numpy(), sub["ci_high"].to_numpy() - m])
    err = np.nan_to_num(err)
    fig, ax = _subplots((6.4, 4.0))
    x = np.arange(len(methods))
    ax.bar(x, m - 1, bottom=1, color=METHOD_COLOR, alpha=0.8, width=0.6)
    ax.errorbar(x, m, yerr=err, fmt="none", ecolor="#222", capsize=5, linewidth=1.3)
    for xi, v in zip(x, m):
        ax.text(xi, 1.08, f"{v:.2f}", ha="center", va="bottom", color="white", fontsize=9,
                fontweight="bold")
    ax.set_xticks(x, _labels(methods, labels))
    top_score = int(points)
    ax.set_ylim(1, top_score + 0.05)
    ax.set_yticks(range(1, top_score + 1))
    wording = STATEMENT_TEXT.get(statement, statement) if text is None else text
    ax.set_title(f"\u201c{wording}\u201d", fontsize=10)
    scale = (f"1 = {ends[0].lower()}, {top_score} = {ends[-1].lower()}" if ends
             else f"scale 1 to {top_score}")
    ax.set_ylabel(f"mean score, 95% CI\n({scale})", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    # Significant pairs (on ``key``: Holm's p, or the uncorrected p in paper mode)
    # as brackets above the bars, the shortest first.
    if posthoc is not None and len(posthoc):
        sig = posthoc[posthoc[key] < 0.05].copy()
        if len(sig):
            pos = {mm: i for i, mm in enumerate(methods)}
            sig["span"] = [abs(pos[a] - pos[b]) for a, b in zip(sig["a"], sig["b"])]
            sig = sig.sort_values("span")
            top = max(np.nanmax(sub["ci_high"].to_numpy()), np.nanmax(m)) + 0.12
            step = (top_score + 0.55 - top) / max(len(sig), 1)
            step = min(step, 0.2)
            for i, r in enumerate(sig.itertuples()):
                x0, x1 = sorted((pos[r.a], pos[r.b]))
                yb = top + i * step
                ax.plot([x0, x0, x1, x1], [yb - 0.04, yb, yb, yb - 0.04], color="#444", lw=0.8)
                p = getattr(r, key)
                stars = "***" if p < 0.001 else "**" if p < 0.01 else "*"
                ax.text((x0 + x1) / 2, yb - 0.01, stars, ha="center", va="bottom", fontsize=7)
            ax.set_ylim(1, max(top_score + 0.05, top + len(sig) * step + 0.05))
    return fig


def identity_heatmap(table: pd.DataFrame, significant: pd.Series, path: Path,
                     labels=None) -> Path:
    """Mean rank per identity x method; identities whose Friedman p < .05 are starred."""
    methods = list(table.columns)
    ids = list(table.index)
    fig, ax = _subplots((6.4, 0.38 * len(ids) + 1.6))
    v = table.to_numpy()
    k = len(methods)
    # Centre the colours on the no-preference rank so that small differences show.
    mid = (k + 1) / 2
    span = max(float(np.nanmax(np.abs(v - mid))) if np.isfinite(v).any() else 0.0, 0.25)
    im = ax.imshow(v, cmap="RdYlGn_r", vmin=mid - span, vmax=mid + span, aspect="auto")
    for i in range(len(ids)):
        for j in range(k):
            ax.text(j, i, f"{v[i, j]:.2f}", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(k), _labels(methods, labels))
    ax.set_yticks(range(len(ids)), [f"{s} *" if significant.get(s, False) else str(s) for s in ids])
    ax.set_title("Mean rank per identity (* Friedman p < .05)", fontsize=10)
    cb = fig.colorbar(im, ax=ax, fraction=0.05)
    cb.set_label("mean rank (1 = best)")
    return _save(fig, path)


def plackett_luce_plot(table: pd.DataFrame, path: Path, labels=None) -> Path:
    """Plackett-Luce worths (probability of being ranked first) with 95% CIs."""
    methods = list(table["method"])
    w = table["worth"].to_numpy()
    err = np.vstack([w - table["ci_low"].to_numpy(), table["ci_high"].to_numpy() - w])
    fig, ax = _subplots((6.4, 3.8))
    x = np.arange(len(methods))
    ax.errorbar(x, w, yerr=err, fmt="o", color=METHOD_COLOR, ecolor="#333", capsize=5,
                markersize=7)
    ax.axhline(1 / len(methods), color="#999", ls="--", lw=1, label="no preference")
    ax.set_xticks(x, _labels(methods, labels))
    ax.set_ylabel("worth = P(ranked first)")
    ax.set_title("Plackett-Luce worths (95% CI)")
    lo = min(np.nanmin(table["ci_low"]), 1 / len(methods))
    hi = max(np.nanmax(table["ci_high"]), 1 / len(methods))
    pad = 0.15 * (hi - lo) + 1e-3
    ax.set_ylim(max(lo - pad, 0), hi + pad)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(frameon=False, loc="best")
    return _save(fig, path)


def position_bias_plot(table: pd.DataFrame, path: Path) -> Path:
    """Mean rank by screen position (a check of the randomization)."""
    fig, ax = _subplots((5.2, 3.4))
    ax.bar(table["position"].astype(str), table["mean_rank"], color="#8172b2", width=0.6)
    k = len(table)
    ax.axhline((k + 1) / 2, color="#999", ls="--", lw=1, label="no bias")
    ax.set_ylim(1, max(k, 2))
    ax.set_xlabel("screen position")
    ax.set_ylabel("mean rank")
    ax.set_title("Mean rank by screen position")
    ax.legend(frameon=False, loc="upper right")
    return _save(fig, path)


def _jobs(result, folder: Path) -> list:
    """(name, function, args) of every figure of a result, in the report's order."""
    tb, st = result.tables, result.stats
    design = result.design
    labels = None if design is None else {m: design.label(m) for m in design.methods}
    jobs = [("average_rank_box", average_rank_box,
             (tb["average_ranks"], st["average_rank"]["mean"],
              folder / FIGURE_FILES["average_rank_box"], labels)),
            ("rank_distribution", rank_distribution,
             (tb["rank_distribution"], folder / FIGURE_FILES["rank_distribution"], labels))]
    key = st.get("mode", {}).get("posthoc_p", "p_holm")
    scale = ({} if design is None else
             {"text": None, "points": design.points, "ends": design.scale_ends})
    for s in st["likert"]:
        post = tb["likert_posthoc"]
        kw = dict(scale, text=design.text(s)) if design is not None else {}
        jobs.append((f"likert_{s}", _likert_job,
                     (tb["likert_means"], s, post[post["statement"] == s],
                      folder / f"likert_{s}.png", key, labels, kw)))
    sig = tb["by_identity"].set_index("identity")["significant"]
    jobs.append(("identity_heatmap", identity_heatmap,
                 (tb["identity_method_mean_rank"], sig,
                  folder / FIGURE_FILES["identity_heatmap"], labels)))
    if tb["plackett_luce"]["worth"].notna().all():
        jobs.append(("plackett_luce", plackett_luce_plot,
                     (tb["plackett_luce"], folder / FIGURE_FILES["plackett_luce"], labels)))
    if len(tb["position_bias"]):
        jobs.append(("position_bias", position_bias_plot,
                     (tb["position_bias"], folder / FIGURE_FILES["position_bias"])))
    return jobs


def _likert_job(means, statement, posthoc, path, key, labels, kw):
    """:func:`likert_means_plot` with the design's keywords (jobs carry positional args)."""
    return likert_means_plot(means, statement, posthoc, path, key, labels=labels, **kw)


def _draw(jobs) -> dict:
    return {name: function(*args) for name, function, args in jobs}


def default_processes() -> int:
    """2 on Linux where this process may use at least 2 CPUs, else 1.

    Linux only: the second process is forked (it has matplotlib and the tables
    already), and forking is not safe on macOS.
    """
    if not sys.platform.startswith("linux"):
        return 1
    return 2 if len(os.sched_getaffinity(0)) >= 2 else 1


def make_figures(result, folder, processes: int | None = None) -> dict:
    """All figures of a result; returns name -> path, in the report's order.

    Parameters
    ----------
    result : AnalysisResult
    folder : path
        Created if missing; one PNG per figure.
    processes : int, optional
        1: all figures drawn here.  2 or more (2 is the default where
        :func:`default_processes` finds 2 CPUs): a forked process draws every
        other figure while this one draws the rest; where the platform cannot
        fork, all are drawn here.  Drawing (text layout and rasterising,
        ~0.1-0.3 s a figure) is a third of what ``analyze`` costs at 1,000
        participants, and the figures are independent; the files are the same
        either way.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(result, folder)
    processes = default_processes() if processes is None else processes
    if processes < 1:
        raise BadInput(f"processes must be at least 1, got {processes}")
    if processes == 1 or len(jobs) < 2 or "fork" not in multiprocessing.get_all_start_methods():
        return _draw(jobs)
    # The heaviest figures first, dealt alternately, so that both halves take
    # about as long.  Fork: the child has matplotlib and the tables already.
    order = sorted(jobs, key=lambda job: -_COST.get(job[1].__name__, 1.0))
    # Frozen, the objects that exist at the fork are not walked by either
    # process's garbage collector, which would otherwise write to (and so copy)
    # every page of the heap they share.
    frozen = gc.get_freeze_count() == 0
    if frozen:
        gc.freeze()
    try:
        with ProcessPoolExecutor(max_workers=1,
                                 mp_context=multiprocessing.get_context("fork")) as pool:
            theirs = pool.submit(_draw, order[1::2])
            drawn = _draw(order[0::2])
            try:
                drawn.update(theirs.result())
            except BrokenProcessPool:  # the process died (killed, out of memory): draw here
                drawn.update(_draw(order[1::2]))
    finally:
        if frozen:
            gc.unfreeze()
    return {name: drawn[name] for name, _, _ in jobs}


# Drawing time of each figure relative to the others' (measured at 1,000 and 10,000
# participants: 0.32 s, 0.19 s and 0.12-0.14 s on a loaded machine), to share them out.
_COST = {"identity_heatmap": 2.5, "rank_distribution": 1.5}
