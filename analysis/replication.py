"""The paper's published statistics beside this study's: a replication table.

Every number below is taken from the text of Olivier et al. (2021), section
5.4 (``/work/shared/papers/olivier2021_3d_caricaturization_study.txt`` in this
project); each claim names its subsection.  The paper had 49 participants,
12 identities and 5 methods, and made its post-hoc calls on uncorrected
Wilcoxon p-values (it names no correction), so the replication judges this
study's pairs on the uncorrected p too and shows Holm's beside it.

Verdict rule (docs/analysis.md):

* a test (Friedman, ANOVA): ``same`` when this study's p is below ``alpha``
  exactly when the paper's is;
* a post-hoc pair the paper calls significant: ``same`` when this study's
  uncorrected p is below ``alpha`` and the better method is the paper's (when
  the paper names it); a pair the paper calls not significant: ``same`` when
  this study's p is not below ``alpha``;
* a count (significant identities or participants): ``same`` when Fisher's
  exact test does not tell the two proportions apart (p >= ``alpha``);
* the range of average ranks: ``same`` when the best and the worst method are
  the paper's;
* otherwise ``differs``; ``not testable`` when this study's statistic is
  undefined.  Means the paper quotes without a test are shown with no verdict.
"""
from __future__ import annotations

import itertools
import math

import scipy.stats as st

from analysis.constants import ALPHA

SOURCE = ("Olivier et al. (2021), Study on Automatic 3D Facial Caricaturization: From Rules "
          "to Deep Learning, Frontiers in Virtual Reality, doi:10.3389/frvir.2021.785104, "
          "section 5.4")
PAPER_N = {"participants": 49, "identities": 12, "methods": 5}
SAME, DIFFERS, UNTESTABLE = "same", "differs", "not testable"

# (id, section, test, published text, statistic, exact p or None, p bound, significant)
PAPER_TESTS = (
    ("average_rank_friedman", "5.4.1", "Friedman on average ranks",
     "\u03c7\u00b2 = 12.21; p < 0.05", 12.21, None, "< 0.05", True),
    ("top1_friedman", "5.4.2", "Friedman on Top-1 counts",
     "\u03c7\u00b2 = 4.14; p = 0.38", 4.14, 0.38, None, False),
    ("top2_friedman", "5.4.2", "Friedman on Top-2 counts",
     "\u03c7\u00b2 = 9.74; p < 0.05", 9.74, None, "< 0.05", True),
    ("top3_friedman", "5.4.2", "Friedman on Top-3 counts",
     "\u03c7\u00b2 = 34.60; p < 0.001", 34.60, None, "< 0.001", True),
)
# The three ANOVA p-values, in the order the paper lists the statements (5.3).
PAPER_ANOVA_P = {"identity": 5.7e-6, "expected": 7.35e-6, "like": 2.28e-5}
PAPER_ANOVA_TEXT = {"identity": "p = 5.7e-6", "expected": "p = 7.35e-6", "like": "p = 2.28e-5"}

METHODS = ("edfm", "sela", "geo1", "geo2", "deep")


def _pairs(significant: dict, all_pairs: bool) -> dict:
    """{frozenset pair: (significant, better method or None, p bound)}; with
    ``all_pairs`` the pairs not named are the paper's non-significant ones."""
    out = {frozenset(p): v for p, v in significant.items()}
    if all_pairs:
        for a, b in itertools.combinations(METHODS, 2):
            out.setdefault(frozenset((a, b)), (False, None, None))
    return out


# Post-hoc calls: "better" is the method with the better mean (lower average
# rank, more Top-X choices, higher agreement); None where the text does not say.
PAPER_POSTHOC = {
    # 5.4.1 "significant differences only between EDFM and Deep, Geo.1, Sela (all p < 0.05)";
    # EDFM is better: it has the best average rank (2.81).
    "average_rank": ("5.4.1", True, {("edfm", "deep"): (True, "edfm", "< 0.05"),
                                     ("edfm", "geo1"): (True, "edfm", "< 0.05"),
                                     ("edfm", "sela"): (True, "edfm", "< 0.05")}),
    # 5.4.2 "EDFM was chosen significantly more often ... than Deep (p < 0.05) and Sela (p < 0.01)"
    "top2": ("5.4.2", False, {("edfm", "deep"): (True, "edfm", "< 0.05"),
                              ("edfm", "sela"): (True, "edfm", "< 0.01")}),
    # 5.4.2 "EDFM over Deep, Geo.1, and Sela (p < 0.05), as well as a significant lower
    # preference for Sela over all others (p < 0.05)"
    "top3": ("5.4.2", False, {("edfm", "deep"): (True, "edfm", "< 0.05"),
                              ("edfm", "geo1"): (True, "edfm", "< 0.05"),
                              ("edfm", "sela"): (True, "edfm", "< 0.05"),
                              ("geo1", "sela"): (True, "geo1", "< 0.05"),
                              ("geo2", "sela"): (True, "geo2", "< 0.05"),
                              ("deep", "sela"): (True, "deep", "< 0.05")}),
    # 5.4.4 identity: groups Deep, Sela (mean 3) vs Geo.1, EDFM (mean 2.3); Geo.2 (2.6)
    # not different from the others.
    "likert_identity": ("5.4.4", True, {("deep", "geo1"): (True, "deep", None),
                                        ("deep", "edfm"): (True, "deep", None),
                                        ("sela", "geo1"): (True, "sela", None),
                                        ("sela", "edfm"): (True, "sela", None)}),
    # 5.4.4 expected, like: "the only significant differences were between the group of
    # Geo.1, Geo.2, EDFM, and Sela, Deep being in between" (direction not stated).
    "likert_expected": ("5.4.4", True, {("geo1", "sela"): (True, None, None),
                                        ("geo2", "sela"): (True, None, None),
                                        ("edfm", "sela"): (True, None, None)}),
    "likert_like": ("5.4.4", True, {("geo1", "sela"): (True, None, None),
                                    ("geo2", "sela"): (True, None, None),
                                    ("edfm", "sela"): (True, None, None)}),
}
# 5.4.4 identity means as quoted (group means, no test of their own).
PAPER_LIKERT_MEANS = {"identity": {"deep": 3.0, "sela": 3.0, "geo1": 2.3, "edfm": 2.3,
                                   "geo2": 2.6}}
# (id, section, what, paper count, paper denominator)
PAPER_COUNTS = (
    ("identities_significant", "5.4.1", "identities with significantly different rankings "
     "(Friedman per identity, p < .05; the paper's: 2, 5, 6, 7, 11, 12)", 6, 12),
    ("participants_top1_significant", "5.4.3", "participants with a significant Top-1 "
     "preference (Friedman per participant on the Top-1 indicator)", 12, 49),
    ("participants_top1_single_method", "5.4.3", "of those, participants whose preference is "
     "towards one method", 4, 12),
)
PAPER_RANGE = {"best": ("edfm", 2.81), "worst": ("deep", 3.12)}


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _sig(p, alpha):
    p = _num(p)
    return None if p is None else p < alpha


def _test_verdict(paper_sig: bool, this_sig) -> str:
    if this_sig is None:
        return UNTESTABLE
    return SAME if this_sig == paper_sig else DIFFERS


def _better(means: dict, a: str, b: str, lower_better: bool):
    ma, mb = _num(means.get(a)), _num(means.get(b))
    if ma is None or mb is None or ma == mb:
        return None
    return a if (ma < mb) == lower_better else b


def _claim(**kw) -> dict:
    base = {"id": None, "section": None, "kind": None, "what": None, "paper": None,
            "paper_stat": None, "paper_p": None, "paper_p_bound": None,
            "paper_significant": None, "paper_better": None, "this": None, "this_stat": None,
            "this_p": None, "this_p_holm": None, "this_significant": None, "this_better": None,
            "n_paper": None, "n_this": None, "verdict": None}
    base.update(kw)
    return base


def _fmt(x, digits=2):
    return "n/a" if _num(x) is None else f"{x:.{digits}f}"


def _fmt_p(p):
    p = _num(p)
    if p is None:
        return "p undefined"
    return f"p = {p:.3g}"


def _posthoc_claims(family: str, posthoc: list, means: dict, lower_better: bool, n_this: int,
                    alpha: float, what: str) -> list:
    section, all_pairs, named = PAPER_POSTHOC[family]
    pairs = _pairs(named, all_pairs)
    rows = []
    by_pair = {frozenset((r["a"], r["b"])): r for r in posthoc}
    for a, b in itertools.combinations(METHODS, 2):
        key = frozenset((a, b))
        if key not in pairs:
            continue
        paper_sig, paper_better, bound = pairs[key]
        r = by_pair.get(key)
        if r is None:
            continue
        this_sig = _sig(r["p"], alpha)
        better = _better(means, a, b, lower_better)
        if this_sig is None:
            verdict = UNTESTABLE
        elif paper_sig:
            verdict = SAME if this_sig and (paper_better is None or better == paper_better) \
                else DIFFERS
        else:
            verdict = SAME if not this_sig else DIFFERS
        paper_text = ("significant" + (f", p {bound}" if bound else "")
                      + (f", {paper_better} better" if paper_better else "")
                      if paper_sig else "not significant")
        rows.append(_claim(
            id=f"{family}_{a}_{b}", section=section, kind="posthoc",
            what=f"{what}: {a} vs {b} (Wilcoxon)", paper=paper_text,
            paper_p_bound=bound, paper_significant=paper_sig, paper_better=paper_better,
            this=f"{_fmt_p(r['p'])} (Holm {_fmt_p(r['p_holm'])[2:]})"
                 + (f", {better} better" if better else ""),
            this_stat=_num(r["W"]), this_p=_num(r["p"]), this_p_holm=_num(r["p_holm"]),
            this_significant=this_sig, this_better=better,
            n_paper=PAPER_N["participants"], n_this=n_this, verdict=verdict))
    return rows


def _count_claim(cid, section, what, x_paper, n_paper, x_this, n_this, alpha):
    if n_this is None or n_this == 0:
        p, verdict = None, UNTESTABLE
    else:
        p = float(st.fisher_exact([[x_paper, n_paper - x_paper],
                                   [x_this, n_this - x_this]])[1])
        verdict = SAME if p >= alpha else DIFFERS
    return _claim(id=cid, section=section, kind="count", what=what,
                  paper=f"{x_paper} of {n_paper}", paper_stat=float(x_paper),
                  this=f"{x_this} of {n_this}" + ("" if p is None
                                                  else f" (Fisher exact p = {p:.3g})"),
                  this_stat=float(x_this), this_p=p, n_paper=n_paper, n_this=n_this,
                  verdict=verdict)


def replicate(stats: dict, tables: dict, n_single_method: int, alpha: float = ALPHA) -> dict:
    """The ``replication`` section of ``stats.json``.

    Parameters
    ----------
    stats : dict
        The statistics computed so far (``average_rank``, ``by_identity``,
        ``top_k``, ``per_participant_top1``, ``likert``).
    tables : dict of DataFrame
        The result tables (Top-X counts for the post-hoc directions).
    n_single_method : int
        Participants with a significant Top-1 test whose preference is
        towards one method (see :func:`analysis.rankings.per_participant_top1`).
    alpha : float
        Level of this study's calls (the paper's is .05).

    Returns
    -------
    dict
        ``source``, ``paper_n``, ``this_n``, ``alpha``, ``posthoc_p`` ("p":
        the replication judges pairs on the uncorrected p, as the paper),
        ``verdict_rule``, ``claims`` (one dict per claim: ``id, section, kind,
        what, paper, paper_stat, paper_p, paper_p_bound, paper_significant,
        paper_better, this, this_stat, this_p, this_p_holm, this_significant,
        this_better, n_paper, n_this, verdict``), ``summary`` (verdict counts)
        and ``power`` (participants a replication needs, see
        :func:`analysis.power.paper_power`).
    """
    from analysis.power import paper_power
    n = int(stats["n_participants"])
    methods = list(stats["methods"])
    claims = (_friedman_claims(stats, n, alpha) + _range_claims(stats, n)
              + _ranking_posthoc_claims(stats, tables, n, alpha)
              + _count_claims(stats, n, n_single_method, alpha)
              + _likert_claims(stats, methods, n, alpha))
    summary = {SAME: 0, DIFFERS: 0, UNTESTABLE: 0}
    for c in claims:
        if c["verdict"] is not None:
            summary[c["verdict"]] += 1
    return {
        "source": SOURCE, "paper_n": dict(PAPER_N),
        "this_n": {"participants": n, "identities": len(stats["by_identity"]),
                   "methods": len(methods)},
        "alpha": alpha, "posthoc_p": "p",
        "verdict_rule": ("tests: same when this study's p < alpha exactly when the paper's is; "
                         "post-hoc pairs (uncorrected p, as the paper): same when significance "
                         "and, where the paper names it, the better method agree; counts: same "
                         "when Fisher's exact test does not tell the proportions apart "
                         "(p >= alpha); average-rank range: same best and worst method; "
                         "quoted means: no verdict"),
        "claims": claims, "summary": summary,
        "power": paper_power(n_this=n, alpha=ALPHA),
    }


def _friedman_claims(stats: dict, n: int, alpha: float) -> list:
    """5.4.1 and 5.4.2: the Friedman tests of the average ranks and the Top-X counts."""
    ar = stats["average_rank"]
    ours = {"average_rank_friedman": ar["friedman"]}
    for x in ("1", "2", "3"):
        if x in stats["top_k"]:
            ours[f"top{x}_friedman"] = stats["top_k"][x]["friedman"]
    claims = []
    for cid, section, what, text, chi2, p, bound, sig in PAPER_TESTS:
        f = ours.get(cid)
        if f is None:
            continue
        this_sig = _sig(f["p"], alpha)
        claims.append(_claim(
            id=cid, section=section, kind="test", what=what, paper=text, paper_stat=chi2,
            paper_p=p, paper_p_bound=bound, paper_significant=sig,
            this=f"\u03c7\u00b2 = {_fmt(f['chi2'])}; {_fmt_p(f['p'])}",
            this_stat=_num(f["chi2"]), this_p=_num(f["p"]), this_significant=this_sig,
            n_paper=PAPER_N["participants"], n_this=n, verdict=_test_verdict(sig, this_sig)))
    return claims


def _range_claims(stats: dict, n: int) -> list:
    """5.4.1: the range of average ranks (best and worst method)."""
    means = {m: v for m, v in stats["average_rank"]["mean"].items() if _num(v) is not None}
    if not means:
        return []
    best, worst = min(means, key=means.get), max(means, key=means.get)
    (pb, vb), (pw, vw) = PAPER_RANGE["best"], PAPER_RANGE["worst"]
    return [_claim(
        id="average_rank_range", section="5.4.1", kind="range",
        what="average ranks per method, lowest (best) to highest",
        paper=f"{vb:.2f} ({pb}) to {vw:.2f} ({pw})",
        this=f"{means[best]:.2f} ({best}) to {means[worst]:.2f} ({worst})",
        paper_better=pb, this_better=best, paper_stat=vw - vb,
        this_stat=means[worst] - means[best], n_paper=PAPER_N["participants"], n_this=n,
        verdict=SAME if (best, worst) == (pb, pw) else DIFFERS)]


def _ranking_posthoc_claims(stats: dict, tables: dict, n: int, alpha: float) -> list:
    """The post-hoc pairs of 5.4.1 (average ranks) and 5.4.2 (Top-2, Top-3 counts)."""
    ar = stats["average_rank"]
    claims = _posthoc_claims("average_rank", ar["posthoc"], ar["mean"], True, n, alpha,
                             "average ranks")
    for x in ("2", "3"):
        if x in stats["top_k"] and f"top{x}_counts" in tables:
            counts = tables[f"top{x}_counts"].mean().to_dict()
            claims += _posthoc_claims(f"top{x}", stats["top_k"][x]["posthoc"], counts, False,
                                      n, alpha, f"Top-{x} counts")
    return claims


def _count_claims(stats: dict, n: int, n_single_method: int, alpha: float) -> list:
    """Counts: 5.4.1 significant identities, 5.4.3 significant participants."""
    n_id_sig = sum(1 for v in stats["by_identity"].values() if _sig(v["p"], alpha))
    top1 = stats["per_participant_top1"]
    this_counts = {"identities_significant": (n_id_sig, len(stats["by_identity"])),
                   "participants_top1_significant": (int(top1["n_significant"]), n),
                   "participants_top1_single_method": (int(n_single_method),
                                                       int(top1["n_significant"]))}
    claims = []
    for cid, section, what, x_paper, n_paper in PAPER_COUNTS:
        x_this, n_this = this_counts[cid]
        claims.append(_count_claim(cid, section, what, x_paper, n_paper, x_this, n_this, alpha))
    return claims


def _likert_claims(stats: dict, methods: list, n: int, alpha: float) -> list:
    """5.4.4: the ANOVAs, their post-hoc groups and the quoted means."""
    claims = []
    for s, p_paper in PAPER_ANOVA_P.items():
        d = stats["likert"].get(s)
        if d is None:
            continue
        a = d["anova"]
        this_sig = _sig(a["p"], alpha)
        claims.append(_claim(
            id=f"likert_{s}_anova", section="5.4.4", kind="test",
            what=f"repeated-measures ANOVA, statement '{s}'", paper=PAPER_ANOVA_TEXT[s],
            paper_p=p_paper, paper_significant=True,
            this=(f"F({_fmt(a['df1'], 0)}, {_fmt(a['df2'], 0)}) = {_fmt(a['F'])}; "
                  f"{_fmt_p(a['p'])} (Greenhouse-Geisser {_fmt_p(a['p_gg'])[2:]})"),
            this_stat=_num(a["F"]), this_p=_num(a["p"]), this_significant=this_sig,
            n_paper=PAPER_N["participants"], n_this=n, verdict=_test_verdict(True, this_sig)))
        claims += _posthoc_claims(f"likert_{s}", d["posthoc"], d["mean"], False, n, alpha,
                                  f"Likert '{s}'")
        for m, v in PAPER_LIKERT_MEANS.get(s, {}).items():
            if m in methods:
                claims.append(_claim(
                    id=f"likert_{s}_mean_{m}", section="5.4.4", kind="mean",
                    what=f"Likert '{s}': mean score of {m} (a group mean as quoted; no test)",
                    paper=f"{v:.1f}", paper_stat=v, this=_fmt(d["mean"].get(m)),
                    this_stat=_num(d["mean"].get(m)), n_paper=PAPER_N["participants"],
                    n_this=n, verdict=None))
    return claims
