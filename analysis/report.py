"""The self-contained HTML report (figures embedded as base64 PNG).

Results are written as a results section states them, e.g.
"Friedman χ²(4) = 12.21, p = .016, Kendall's W = 0.06".  The page is rendered
by Jinja2 from ``templates/report.html``.
"""
from __future__ import annotations

import base64
import math
from datetime import datetime, timezone
from html import escape as _esc
from importlib import resources
from pathlib import Path

import jinja2
import numpy as np

from analysis.constants import METHOD_LABELS, STATEMENT_TEXT

# Significance markers of the tables.
_STARS = ((0.001, "***"), (0.01, "**"), (0.05, "*"))


# --------------------------------------------------------------------------- formatting

def _ok(x) -> bool:
    return x is not None and not (isinstance(x, float) and not math.isfinite(x))


def fmt_p(p, name: str = "p") -> str:
    """APA style: "p = .016", "p < .001", no leading zero."""
    if not _ok(p):
        return f"{name} undefined"
    if p < 0.001:
        return f"{name} < .001"
    if p > 0.999:
        return f"{name} > .999"
    return f"{name} = {p:.3f}".replace("0.", ".", 1)


def fmt_num(x, digits: int = 2) -> str:
    if not _ok(x):
        return "n/a"
    return f"{x:.{digits}f}"


def fmt_small(x, digits: int = 2) -> str:
    """Statistics bounded by 1 (W, epsilon, eta squared): no leading zero."""
    s = fmt_num(x, digits)
    return s.replace("0.", ".", 1) if s.startswith("0.") else s


def stars(p) -> str:
    if not _ok(p):
        return ""
    for level, mark in _STARS:
        if p < level:
            return mark
    return ""


def label(m) -> str:
    return METHOD_LABELS.get(m, str(m))


def friedman_text(f: dict, with_w: bool = True) -> str:
    """ "Friedman χ²(4) = 12.21, p = .016, Kendall's W = .06" """
    if f is None or not _ok(f.get("chi2")):
        return "Friedman test undefined (all values tied)"
    s = f"Friedman \u03c7\u00b2({f['df']}) = {fmt_num(f['chi2'])}, {fmt_p(f['p'])}"
    if with_w and _ok(f.get("kendall_w")):
        s += f", Kendall\u2019s W = {fmt_small(f['kendall_w'])}"
    return s


def anova_text(a: dict, extra: dict) -> str:
    """ "F(4, 192) = 7.47, p < .001, ε = .81, p_GG < .001, η²G = .05" """
    if not _ok(a.get("F")):
        return "repeated-measures ANOVA undefined (no variance in the scores)"
    s = (f"F({a['df1']:g}, {a['df2']:g}) = {fmt_num(a['F'])}, {fmt_p(a['p'])}; "
         f"Greenhouse-Geisser \u03b5 = {fmt_small(a['eps_gg'])}, "
         f"corrected F({a['df1'] * a['eps_gg']:.2f}, {a['df2'] * a['eps_gg']:.2f}), "
         f"{fmt_p(a['p_gg'], 'p')}; generalized \u03b7\u00b2 = {fmt_small(a['eta2_g'], 3)}")
    return s


def sphericity_text(extra: dict, k: int | None = None) -> str:
    """Mauchly's test in words; ``k``: the number of methods (to say why it is undefined)."""
    if not _ok(extra.get("mauchly_W")):
        if k is not None and k > 2 and extra.get("n", k) < k:
            return (f"Mauchly\u2019s test undefined: fewer participants ({extra['n']}) than "
                    f"methods ({k})")
        return "Mauchly's test not applicable"
    verdict = ("sphericity violated: read the Greenhouse-Geisser corrected p"
               if _ok(extra.get("p_sphericity")) and extra["p_sphericity"] < 0.05
               else "no evidence against sphericity")
    return (f"Mauchly\u2019s W = {fmt_small(extra['mauchly_W'], 3)}, "
            f"{fmt_p(extra['p_sphericity'])} ({verdict})")


def fmt_p_cell(p) -> str:
    """A p-value for a table cell: ".016", "< .001"."""
    return fmt_p(p).replace("p = ", "", 1).replace("p ", "", 1)


# The p-value a post-hoc call is made on (stats["mode"]["posthoc_p"]) and its name in the text.
P_NAMES = {"p_holm": "p_Holm", "p": "p"}


def posthoc_rows(posthoc, key: str = "p_holm", label=label) -> list:
    """Table rows of a post-hoc DataFrame (see analysis.stats.pairwise_wilcoxon);
    the stars follow ``key`` ("p_holm" or the uncorrected "p"); ``label`` names a method."""
    return [{"pair": f"{label(r['a'])} \u2013 {label(r['b'])}",
             "W": fmt_num(r["W"], 1), "p": fmt_p_cell(r["p"]),
             "p_holm": fmt_p_cell(r["p_holm"]), "rbc": fmt_num(r.get("rbc"), 2),
             "stars": stars(r[key])}
            for r in posthoc.to_dict(orient="records")]


def significant_pairs(posthoc: list, means: dict | None = None, lower_better: bool = True,
                      key: str = "p_holm", label=label) -> str:
    """ "EDFM over Deep (p_Holm = .012), ..." or "none"; ``key`` is the p the call is made on."""
    out = []
    name = P_NAMES[key]
    for r in posthoc:
        if _ok(r[key]) and r[key] < 0.05:
            a, b = r["a"], r["b"]
            if means is not None and _ok(means.get(a)) and _ok(means.get(b)):
                a_first = (means[a] < means[b]) == lower_better
                win, lose = (a, b) if a_first else (b, a)
                out.append(f"{label(win)} over {label(lose)} ({fmt_p(r[key], name)})")
            else:
                out.append(f"{label(a)} vs {label(b)} ({fmt_p(r[key], name)})")
    return "; ".join(out) if out else "none"


def _top1_context(st: dict, ex: dict, tb: dict, label=label) -> dict:
    """The paper's per-participant test (Friedman on the Top-1 indicator) for the report."""
    t1 = st["per_participant_top1"]
    single = ex["per_participant_top1"]["single_method_counts"]
    return {"n_sig": t1["n_significant"],
            "n_single": ex["per_participant_top1"]["n_single_method"],
            "single": ", ".join(f"{label(m)} {c}" for m, c in single.items()) or "none",
            "n_undefined": ex["per_participant_top1"]["n_undefined"]}


VERDICT_CLASS = {"same": "same", "differs": "differs", "not testable": "untestable", None: "left"}


def _replication_context(rep: dict | None):
    """Rows of the replication table and the power table (None without a replication)."""
    if rep is None or "skipped" in rep:
        return None
    claims = [{"section": c["section"], "what": c["what"], "paper": c["paper"],
               "this": c["this"], "n": f"{c['n_paper']} / {c['n_this']}",
               "verdict": c["verdict"] or "(quoted, no test)",
               "cls": VERDICT_CLASS.get(c["verdict"], "left")} for c in rep["claims"]]
    power = []
    for r in rep["power"]:
        power.append({"test": r["test"], "published": r["published"] or "",
                      "effect": "" if r["effect"] is None
                      else f"{r['effect_name']} = {fmt_small(r['effect'], 3)}",
                      "n": r["n_needed"] if r["n_needed"] is not None else "\u2013",
                      "n_plugin": r["n_needed_plugin"] if r["n_needed_plugin"] is not None
                      else "\u2013",
                      "at_paper": fmt_num(r["power_at_paper_n"]),
                      "at_this": fmt_num(r["power_at_this_n"]),
                      "reason": r["reason"] or ""})
    return {"claims": claims, "summary": rep["summary"], "power": power,
            "source": rep["source"], "paper_n": rep["paper_n"], "this_n": rep["this_n"],
            "rule": rep["verdict_rule"], "alpha": rep["alpha"]}


def _scale_text(design) -> str:
    """The Likert scale in words for a design that is not the paper's ("" for the paper's)."""
    if design is None or design.is_paper:
        return ""
    ends = design.scale_ends
    return (f"{design.points}-point scale" + (f" (1 = {ends[0]}, {design.points} = {ends[-1]})"
                                              if ends else ""))


def _embed(path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f"data:image/png;base64,{data}"


# --------------------------------------------------------------------------- report

def _average_context(st: dict, tb: dict, methods, key: str, label) -> dict:
    """The "Average rankings" section: the means table, the extremes and the post-hoc calls.

    Parameters
    ----------
    st, tb : dict
        ``stats.json`` and the result's tables.
    methods : list of str
    key : str
        The p a post-hoc call is made on (:data:`P_NAMES`).
    label : callable
        Names a method.

    Returns
    -------
    dict
        The template's ``avg_*`` and ``mean_table`` values.
    """
    ar = st["average_rank"]
    avg = tb["average_ranks"]
    mean_table = [{"method": label(m), "mean": fmt_num(ar["mean"][m]),
                   "sd": fmt_num(float(avg[m].std(ddof=1))),
                   "median": fmt_num(float(avg[m].median()))} for m in methods]
    lo = min(methods, key=lambda m: ar["mean"][m] if _ok(ar["mean"][m]) else np.inf)
    hi = max(methods, key=lambda m: ar["mean"][m] if _ok(ar["mean"][m]) else -np.inf)
    return {"avg_friedman": friedman_text(ar["friedman"]), "mean_table": mean_table,
            "avg_lo": label(lo), "avg_hi": label(hi), "avg_lo_v": fmt_num(ar["mean"][lo]),
            "avg_hi_v": fmt_num(ar["mean"][hi]),
            "avg_pairs": significant_pairs(ar["posthoc"], ar["mean"], key=key, label=label),
            "avg_posthoc": posthoc_rows(tb["average_rank_posthoc"], key, label)}


def _identity_context(tb: dict, label) -> dict:
    """The per-identity Friedman tests: table rows, the significant identities, Holm's count.

    Parameters
    ----------
    tb : dict
        The result's tables (``by_identity``, ``identity_method_mean_rank``).
    label : callable
        Names a method.

    Returns
    -------
    dict
        The template's ``n_identities``, ``ident_rows``, ``sig_ids`` and ``n_sig_holm``.
    """
    ident = tb["by_identity"]
    means = tb["identity_method_mean_rank"]
    rows = [{"identity": r.identity, "chi2": fmt_num(r.chi2), "df": r.df,
             "p": fmt_p_cell(r.p), "w": fmt_small(r.kendall_w),
             "p_holm": fmt_p_cell(r.p_holm), "stars": stars(r.p),
             "worst": label(means.loc[r.identity].idxmax()),
             "best": label(means.loc[r.identity].idxmin())}
            for r in ident.itertuples()]
    return {"n_identities": len(ident), "ident_rows": rows,
            "sig_ids": [r.identity for r in ident.itertuples() if r.significant],
            "n_sig_holm": int((ident["p_holm"] < 0.05).sum())}


def _top_k_rows(st: dict, ex: dict, tb: dict, methods, key: str, label) -> list:
    """One entry per Top-k analysis: its Friedman test, mean counts and post-hoc calls.

    Parameters
    ----------
    st, ex, tb : dict
        ``stats.json``, its ``extras`` and the result's tables.
    methods : list of str
    key : str
        The p a post-hoc call is made on.
    label : callable
        Names a method.

    Returns
    -------
    list of dict
    """
    top = []
    for x, d in st["top_k"].items():
        counts = tb[f"top{x}_counts"]
        post = tb["top_k_posthoc"]
        fx = dict(d["friedman"], kendall_w=ex["top_k_kendall_w"].get(x))
        top.append({"x": x, "friedman": friedman_text(fx),
                    "mean": ", ".join(f"{label(m)} {counts[m].mean():.2f}" for m in methods),
                    "pairs": significant_pairs(d["posthoc"],
                                               {m: counts[m].mean() for m in methods},
                                               lower_better=False, key=key, label=label),
                    "posthoc": posthoc_rows(post[post["top"] == int(x)], key, label)})
    return top


def _per_participant_context(st: dict, tb: dict, label) -> dict:
    """The per-participant Friedman tests: alpha, how many were significant, whom they preferred.

    Parameters
    ----------
    st, tb : dict
        ``stats.json`` and the result's tables (``per_participant``).
    label : callable
        Names a method.

    Returns
    -------
    dict
        The template's ``pp_*`` values.
    """
    pp = tb["per_participant"]
    pref_counts = pp[pp["significant"]]["preferred"].value_counts()
    pref_text = ", ".join(f"{label(m)} {int(c)}" for m, c in pref_counts.items()) or "none"
    return {"pp_alpha": fmt_small(st["per_participant"]["alpha"], 3).rstrip("0"),
            "pp_sig": st["per_participant"]["n_significant"],
            "pp_pref": pref_text, "pp_median_w": fmt_small(float(pp["kendall_w"].median()))}


def _likert_rows(st: dict, ex: dict, tb: dict, methods, key: str, label, text_of,
                 img: dict) -> list:
    """One entry per Likert statement: its ANOVA, sphericity, means, post-hoc calls, figure.

    Parameters
    ----------
    st, ex, tb : dict
        ``stats.json``, its ``extras`` and the result's tables.
    methods : list of str
    key : str
        The p a post-hoc call is made on.
    label, text_of : callable
        Name a method; give a statement's wording.
    img : dict
        Figure name -> embedded PNG (``data:`` URL).

    Returns
    -------
    list of dict
    """
    likert = []
    for s, d in st["likert"].items():
        extra = ex["likert"][s]
        means, post = tb["likert_means"], tb["likert_posthoc"]
        mrows = means[means["statement"] == s]
        likert.append({
            "id": s, "text": text_of(s),
            "anova": anova_text(d["anova"], extra),
            "sphericity": sphericity_text(extra, len(methods)),
            "means": [{"method": label(r.method), "mean": fmt_num(r.mean),
                       "ci": f"[{fmt_num(r.ci_low)}, {fmt_num(r.ci_high)}]",
                       "sd": fmt_num(r.sd), "n": r.n} for r in mrows.itertuples()],
            "pairs": significant_pairs(d["posthoc"], d["mean"], lower_better=False, key=key,
                                       label=label),
            "posthoc": posthoc_rows(post[post["statement"] == s], key, label),
            "figure": img.get(f"likert_{s}")})
    return likert


def _plackett_luce_context(pl: dict, methods, label) -> dict:
    """The Plackett-Luce fit: worths with their intervals, the likelihood-ratio test.

    Parameters
    ----------
    pl : dict
        ``stats.json``'s ``extras.plackett_luce``.
    methods : list of str
    label : callable
        Names a method.

    Returns
    -------
    dict
        The template's ``pl_*`` values.
    """
    rows = [{"method": label(m), "worth": fmt_num(pl["worth"][m], 3),
             "ci": f"[{fmt_num(pl['ci95'][m][0], 3)}, {fmt_num(pl['ci95'][m][1], 3)}]",
             "log": fmt_num(pl["log_worth"][m], 3), "se": fmt_num(pl["se"][m], 3)}
            for m in methods]
    lr = pl["lr_test"]
    return {"pl_rows": rows,
            "pl_lr": f"\u03c7\u00b2({lr['df']}) = {fmt_num(lr['chi2'])}, {fmt_p(lr['p'])}",
            "pl_n": pl["n_rankings"], "pl_ok": bool(pl["converged"])}


def _position_context(ex: dict) -> dict:
    """Screen-position bias and overall agreement in words.

    Parameters
    ----------
    ex : dict
        ``stats.json``'s ``extras``.

    Returns
    -------
    dict
        The template's ``pos_means``, ``pos_friedman`` and ``agree_w``.
    """
    pos = ex["position_bias"]
    return {"pos_means": ", ".join(f"position {k_}: {fmt_num(v)}"
                                   for k_, v in pos["mean_rank"].items()),
            "pos_friedman": friedman_text(pos["friedman"]) if pos["friedman"] else
            pos.get("undefined", "not testable (fewer than 3 screen positions)"),
            "agree_w": fmt_small(ex["agreement"]["overall_kendall_w"])}


def _template() -> jinja2.Template:
    """The report's Jinja2 template (``templates/report.html``), escaping and strict."""
    env = jinja2.Environment(autoescape=jinja2.select_autoescape(default=True),
                             undefined=jinja2.StrictUndefined, trim_blocks=True,
                             lstrip_blocks=True)
    return env.from_string(resources.files("analysis").joinpath("templates/report.html")
                           .read_text(encoding="utf-8"))


def _correction_text(paper_mode: bool) -> str:
    """Which p the post-hoc calls are made on, in words."""
    return ("uncorrected (the paper's calls; Holm-corrected p beside them)" if paper_mode
            else "Holm-corrected over the pairs of each family (uncorrected p beside them)")


def render_report(result, figures: dict) -> str:
    """The report's HTML (one string, no external resources).

    Parameters
    ----------
    result : analysis.pipeline.AnalysisResult
    figures : dict
        Figure name -> PNG path (embedded as base64).

    Returns
    -------
    str
    """
    st = result.stats
    tb = result.tables
    methods = st["methods"]
    design = result.design
    label = globals()["label"] if design is None else design.label
    text_of = (lambda s: STATEMENT_TEXT.get(s, s)) if design is None else design.text
    ex = st["extras"]
    key = st.get("mode", {}).get("posthoc_p", "p_holm")
    paper_mode = key == "p"
    excl = st["exclusions"]
    img = {name: _embed(path) for name, path in figures.items()}
    html = _template().render(
        generated=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        source=result.source, n=st["n_participants"], k=len(methods),
        methods=[label(m) for m in methods],
        demographics=st.get("demographics", {}),
        excl=excl, excluded=excl["excluded"],
        paper_mode=paper_mode, correction=_correction_text(paper_mode),
        top1=_top1_context(st, ex, tb, label),
        replication=_replication_context(st.get("replication")),
        replication_skipped=(st.get("replication") or {}).get("skipped"),
        scale=_scale_text(design),
        top=_top_k_rows(st, ex, tb, methods, key, label),
        likert=_likert_rows(st, ex, tb, methods, key, label, text_of, img),
        notes=st["notes"], img=img, timings=result.timings,
        pairwise_html=_pairwise_html(st, img, label),
        **_average_context(st, tb, methods, key, label),
        **_identity_context(tb, label),
        **_per_participant_context(st, tb, label),
        **_plackett_luce_context(ex["plackett_luce"], methods, label),
        **_position_context(ex))
    return insert_sections(html, st, label)


# ------------------------------------------------------------ versions, pilots, conditions
# The sections for study versions, pilots and between-subject conditions (issue 33),
# inserted into the rendered page; empty for data without them.

#: The heading the sections go before.
ANCHOR = "<h2>Beyond the paper</h2>"


def _f_text(r: dict) -> str:
    """ "F(1, 38) = 0.71, p = .405, ηp² = .018" """
    if not _ok(r.get("F")):
        return "F undefined (no variance)"
    s = f"F({r['df1']}, {r['df2']}) = {fmt_num(r['F'])}, {fmt_p(r['p'])}"
    if _ok(r.get("eps_gg")):
        s += f" (Greenhouse-Geisser \u03b5 = {fmt_small(r['eps_gg'])}, {fmt_p(r['p_gg'], 'p')})"
    return s + f", \u03b7p\u00b2 = {fmt_small(r['np2'], 3)}"


def versions_html(st: dict) -> str:
    """One paragraph: the versions analysed and the pilots (nothing for older exports)."""
    parts = []
    v = st.get("versions")
    if v:
        others = [x for x in v["present"] if x not in v["analysed"]]
        parts.append(f"Study version{'s' if len(v['analysed']) > 1 else ''} "
                     f"{', '.join(map(str, v['analysed']))} analysed"
                     + (f" (version{'s' if len(others) > 1 else ''} "
                        f"{', '.join(map(str, others))} left out: a changed design is not "
                        f"pooled)" if others else "") + ".")
    p = st.get("pilots")
    if p and p["n"]:
        parts.append(f"{p['n']} pilot participant(s) "
                     + ("included (--include-pilot)." if p["included"] else "left out."))
    if not parts:
        return ""
    return f'<p class="result">{_esc(" ".join(parts))}</p>\n'


def conditions_html(st: dict, label) -> str:
    """The "Conditions" section, written as a results section states it."""
    c = st.get("conditions")
    if not c:
        return ""
    comp = c["comparison"]
    out = ["<h2>Conditions</h2>"]
    sizes = ", ".join(f"{_esc(n)} (n = {k})" for n, k in c["n"].items())
    out.append(f'<p class="result">Participants were assigned to {len(c["names"])} '
               f"between-subject conditions: {sizes}. The sections above pool them on the "
               f"{len(comp['methods'])} methods they share "
               f"({_esc(', '.join(label(m) for m in comp['methods']))}).</p>")
    for name, s in c["by_condition"].items():
        ar = s["average_rank"]
        own = s.get("design", {}).get("labels", {})  # the condition's own methods' labels
        means = ", ".join(f"{own.get(m) or label(m)} {fmt_num(x)}"
                          for m, x in ar["mean"].items())
        out.append(f"<h3>Condition {_esc(name)}</h3>")
        out.append(f'<p class="result">n = {s["n_participants"]}; average ranks: '
                   f"{_esc(means)}; {_esc(friedman_text(ar['friedman']))}.</p>")
    for s, rows in comp["likert"].items():
        by = {r["Source"]: r for r in rows}
        out.append(f"<h3>Likert &lsquo;{_esc(s)}&rsquo;: conditions compared</h3>")
        out.append('<p class="result">A mixed ANOVA (condition between, method within '
                   f"participants): condition {_esc(_f_text(by['condition']))}; method "
                   f"{_esc(_f_text(by['method']))}; condition &times; method "
                   f"{_esc(_f_text(by['Interaction']))}.</p>")
    if comp["rankings"]:
        a, b = c["names"][:2]
        cells = []
        for m, r in comp["rankings"].items():
            cells.append(f"<tr><td>{_esc(label(m))}</td><td>{fmt_num(r['mean'][a])}</td>"
                         f"<td>{fmt_num(r['mean'][b])}</td><td>{fmt_num(r['U'], 1)}</td>"
                         f"<td>{_esc(fmt_p(r['p']))}</td>"
                         f"<td>{_esc(fmt_p(r['p_holm'], 'p_Holm'))}</td></tr>")
        sig = [label(m) for m, r in comp["rankings"].items()
               if _ok(r["p_holm"]) and r["p_holm"] < 0.05]
        out.append("<h3>Rankings: conditions compared</h3>")
        out.append(f'<p class="result">Mann-Whitney tests of the participants\' average rank '
                   f"of each shared method between {_esc(a)} and {_esc(b)}, Holm over the "
                   f"{len(comp['rankings'])} methods: the conditions differ for "
                   f"{_esc(', '.join(sig)) if sig else 'none of them'}.</p>")
        out.append(f"<table><tr><th>method</th><th>mean rank {_esc(a)}</th>"
                   f"<th>mean rank {_esc(b)}</th><th>U</th><th>p</th><th>p (Holm)</th></tr>"
                   + "".join(cells) + "</table>")
    return "\n".join(out) + "\n"


def insert_sections(html: str, st: dict, label) -> str:
    """``html`` with the versions paragraph after "Participants" and the conditions section
    before "Beyond the paper"."""
    v = versions_html(st)
    if v:
        html = html.replace("<h2>Average rankings</h2>", v + "\n<h2>Average rankings</h2>", 1)
    c = conditions_html(st, label)
    if c:
        html = html.replace(ANCHOR, c + "\n" + ANCHOR, 1)
    return html


def _pairwise_html(st: dict, img: dict, label) -> str:
    """The pairwise section (issue #34), where the study had pairwise trials."""
    if "pairwise" not in st:
        return ""
    from analysis.pairwise_section import FIGURE, section_html
    return section_html(st["pairwise"], img.get(FIGURE), label)
