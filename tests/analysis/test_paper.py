"""The paper's way beside the better way: the Top-1 per-participant test, paper mode,
the replication table and the power a replication needs.

Pinned values of the Top-1 test are derived by hand from R's documented formula of
``friedman.test`` (R source, stats/R/friedman.test.R):

    STATISTIC <- ((12 * sum((colSums(r) - n * (k + 1) / 2)^2)) /
                  (n * k * (k + 1) - (sum(unlist(lapply(TIES, function(u) u^3 - u))) / (k - 1))))
    PARAMETER <- k - 1;  PVAL <- pchisq(STATISTIC, PARAMETER, lower.tail = FALSE)

with ``r`` the within-block ranks (average ranks for ties).  On the Top-1 indicator each
block (trial) is one 1 (rank k) and k - 1 tied zeros (rank k / 2), so with c_j the number
of trials in which method j was ranked first, colSums(r)_j = (k / 2)(n + c_j), the ties
term is n k (k - 2), and the statistic is sum_j (c_j - n/k)^2 / (n/k): Pearson's
chi-squared of the first-place counts.  For k = 5 (4 df) the p-value is exp(-x/2)(1 + x/2).
"""
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats as st

from analysis.data import validate
from analysis.pipeline import run_analysis
from analysis.power import _power_at, paper_power, simulate_average_rank_p
from analysis.preference import PreferenceModel
from analysis.rankings import RankCube, per_participant_top1, top1_indicator
from analysis.replication import (PAPER_ANOVA_P, PAPER_COUNTS, PAPER_RANGE, PAPER_TESTS,
                                  replicate)
from analysis.synthetic import simulate_tables
from tests.analysis.conftest import run_cli

METHODS = ["edfm", "sela", "geo1", "geo2", "deep"]
PAPER_TEXT = Path("/work/shared/papers/olivier2021_3d_caricaturization_study.txt")

# Held-out participants: how often each method (in METHODS order) was ranked first
# in the 12 trials, and R's statistic worked out by hand (see the module docstring).
HELD_OUT = {
    "P00001": ([5, 3, 2, 1, 1], 14 / 3),   # (6.76 + .36 + .16 + 1.96 + 1.96) / 2.4
    "P00002": ([12, 0, 0, 0, 0], 48.0),    # (92.16 + 4 * 5.76) / 2.4
    "P00003": ([3, 3, 2, 2, 2], 0.5),      # (2 * .36 + 3 * .16) / 2.4
    "P00004": ([4, 4, 4, 0, 0], 8.0),      # (3 * 2.56 + 2 * 5.76) / 2.4
}


def r_p_4df(x):
    """pchisq(x, 4, lower.tail = FALSE) in closed form."""
    return math.exp(-x / 2) * (1 + x / 2)


def r_friedman(x):
    """R's friedman.test statistic and p, written out from its source (see above)."""
    x = np.asarray(x, dtype=float)
    n, k = x.shape
    r = np.apply_along_axis(st.rankdata, 1, x)
    ties = sum(float(np.sum(c ** 3 - c)) for c in
               (np.unique(row, return_counts=True)[1] for row in x))
    denom = n * k * (k + 1) - ties / (k - 1)
    if denom == 0:
        return math.nan, math.nan
    stat = 12 * np.sum((r.sum(axis=0) - n * (k + 1) / 2) ** 2) / denom
    return stat, float(st.chi2.sf(stat, k - 1))


@pytest.fixture(scope="module")
def held_out():
    """A study whose participants' first places are the HELD_OUT counts (other ranks random)."""
    tables = simulate_tables(PreferenceModel.uniform(), participants=4, seed=8)
    rk = tables["rankings"].copy()
    rng = np.random.default_rng(0)
    for pid, (counts, _) in HELD_OUT.items():
        firsts = [m for m, c in zip(METHODS, counts) for _ in range(c)]
        rng.shuffle(firsts)
        idents = sorted(rk.loc[rk["participant"] == pid, "identity"].unique())
        for ident, first in zip(idents, firsts):
            rows = rk.index[(rk["participant"] == pid) & (rk["identity"] == ident)]
            others = [m for m in METHODS if m != first]
            order = dict(zip(others, rng.permutation([2, 3, 4, 5])))
            order[first] = 1
            rk.loc[rows, "rank"] = [int(order[m]) for m in rk.loc[rows, "method"]]
    tables["rankings"] = rk
    data = validate(tables)
    return {"data": data, "result": run_analysis(data)}


def test_top1_friedman_equals_rs_formula_on_held_out_data(held_out):
    tests = held_out["result"].stats["per_participant_top1"]["tests"]
    assert set(tests) == set(HELD_OUT)
    rk = held_out["data"].rankings
    for pid, (counts, chi2) in HELD_OUT.items():
        got = tests[pid]
        assert got["chi2"] == pytest.approx(chi2, abs=1e-6)
        assert got["p"] == pytest.approx(r_p_4df(chi2), abs=1e-6, rel=1e-6)
        # R's formula on the 12 x 5 indicator matrix, and scipy where it applies
        wide = rk[rk["participant"] == pid].pivot(index="identity", columns="method",
                                                  values="rank")[METHODS]
        ind = (wide.to_numpy() == 1).astype(float)
        assert ind.sum(axis=0).tolist() == counts
        r_stat, r_p = r_friedman(ind)
        assert got["chi2"] == pytest.approx(r_stat, abs=1e-9)
        assert got["p"] == pytest.approx(r_p, rel=1e-9)
        sp = st.friedmanchisquare(*ind.T)
        assert got["chi2"] == pytest.approx(sp.statistic, abs=1e-9)
        assert got["p"] == pytest.approx(sp.pvalue, rel=1e-9)
        assert got["chi2"] == pytest.approx(st.chisquare(counts).statistic, abs=1e-9)
    top1 = held_out["result"].stats["per_participant_top1"]
    assert top1["alpha"] == 0.05
    # p < .05 only for 12-0-0-0-0 (p = 9.4e-10); 8.0 gives p = .092
    assert top1["n_significant"] == 1
    extra = held_out["result"].stats["extras"]["per_participant_top1"]
    assert extra["n_single_method"] == 1 and extra["single_method_counts"] == {"edfm": 1}
    table = held_out["result"].tables["per_participant_top1"].set_index("participant")
    assert table.loc["P00001", "above_expected"] == "edfm;sela"   # 5 and 3 > 12/5
    assert pd.isna(table.loc["P00004", "single_method"])           # three methods above 2.4


def test_the_ranks_test_is_kept_beside_the_top1_test(held_out):
    s = held_out["result"].stats
    assert set(s["per_participant"]) == {"alpha", "n_significant", "tests"}
    assert set(s["per_participant_top1"]) == {"alpha", "n_significant", "tests"}
    assert all(set(v) == {"chi2", "p"} for v in s["per_participant_top1"]["tests"].values())
    # the two tests differ: the ranks test uses every rank
    assert any(s["per_participant"]["tests"][p]["chi2"] != s["per_participant_top1"]["tests"][p]["chi2"]
               for p in HELD_OUT)


def test_top1_test_is_null_where_r_returns_nan():
    # A participant with no trial ranked at all, and one whose trials have no first
    # place (every block tied: R's denominator is 0, friedman.test gives NaN).
    ranks = np.full((3, 2, 5), np.nan)
    ranks[1] = [[2, 3, 4, 5, 6], [3, 2, 4, 5, 6]]
    ranks[2] = [[1, 2, 3, 4, 5], [2, 1, 3, 4, 5]]
    cube = RankCube(ranks, np.zeros_like(ranks), ["a", "b", "c"], ["id01", "id02"], METHODS)
    assert np.isnan(top1_indicator(cube)[0]).all()
    r = per_participant_top1(cube)
    assert math.isnan(r.loc[0, "chi2"]) and math.isnan(r.loc[0, "p"])
    assert math.isnan(r_friedman(np.zeros((2, 5)))[0])
    assert math.isnan(r.loc[1, "chi2"]) and math.isnan(r.loc[1, "p"])
    stat, p = r_friedman([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0]])
    assert r.loc[2, "chi2"] == pytest.approx(stat) and r.loc[2, "p"] == pytest.approx(p)
    assert not r["significant"].iloc[:2].any()
    from analysis.pipeline import _tests_dict
    assert _tests_dict(r)["a"] == {"chi2": None, "p": None}


# --------------------------------------------------------------------------- paper mode

@pytest.fixture(scope="module")
def weak(tmp_path_factory):
    """A mild preference: some pairs significant on the uncorrected p but not after Holm."""
    tables = simulate_tables(PreferenceModel.planted("edfm", 1.25), participants=49, seed=21)
    data = validate(tables)
    return {"data": data, "holm": run_analysis(data), "paper": run_analysis(data, paper=True)}


def test_paper_mode_changes_the_calls_not_the_numbers(weak):
    a, b = weak["holm"].stats, weak["paper"].stats
    assert a["mode"] == {"name": "recommended", "posthoc_p": "p_holm", "alpha": 0.05}
    assert b["mode"] == {"name": "paper", "posthoc_p": "p", "alpha": 0.05}
    for key in ("average_rank", "top_k", "per_participant", "per_participant_top1", "likert",
                "replication"):
        assert a[key] == b[key], key
    for r in a["average_rank"]["posthoc"]:
        assert r["p_holm"] >= r["p"] - 1e-15        # Holm's p is never smaller


def test_paper_mode_report_calls_pairs_on_the_uncorrected_p(weak):
    from analysis.report import render_report, significant_pairs
    rows = [r for fam in [weak["holm"].stats["average_rank"]["posthoc"]]
            + [v["posthoc"] for v in weak["holm"].stats["top_k"].values()]
            + [v["posthoc"] for v in weak["holm"].stats["likert"].values()] for r in fam]
    between = [r for r in rows if r["p"] < 0.05 <= r["p_holm"]]
    assert between, "the fixture needs a pair significant only without correction"
    r = between[0]
    assert significant_pairs([r], key="p_holm") == "none"
    assert "p = ." in significant_pairs([r], key="p") or "p < .001" in significant_pairs([r], key="p")
    html_holm = render_report(weak["holm"], {})
    html_paper = render_report(weak["paper"], {})
    assert "significant (Holm)" in html_holm and "significant (uncorrected p)" not in html_holm
    assert "significant (uncorrected p)" in html_paper and "paper mode" in html_paper
    assert "p_Holm" in html_holm


def test_analyze_paper_flag(weak, tmp_path):
    from analysis.synthetic import write_tables
    data = tmp_path / "data"
    write_tables(simulate_tables(PreferenceModel.planted("edfm", 1.25), participants=12,
                                 seed=2), data)
    res = run_cli("analyze", "--data", data, "--out", tmp_path / "out", "--paper",
                  "--no-figures")
    assert res.returncode == 0, res.stderr
    assert "paper mode" in res.stdout and "replication of the paper" in res.stdout
    import json
    s = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert s["mode"]["posthoc_p"] == "p" and "replication" in s and "per_participant_top1" in s


# --------------------------------------------------------------------------- replication

def _claims(stats):
    return {c["id"]: c for c in stats["replication"]["claims"]}


def test_replication_holds_every_published_number(weak):
    rep = weak["holm"].stats["replication"]
    c = _claims(weak["holm"].stats)
    assert rep["paper_n"] == {"participants": 49, "identities": 12, "methods": 5}
    assert rep["this_n"] == {"participants": 49, "identities": 12, "methods": 5}
    assert rep["posthoc_p"] == "p" and "section 5.4" in rep["source"]
    assert c["average_rank_friedman"]["paper_stat"] == 12.21
    assert (c["top1_friedman"]["paper_stat"], c["top1_friedman"]["paper_p"]) == (4.14, 0.38)
    assert c["top2_friedman"]["paper_stat"] == 9.74
    assert c["top3_friedman"]["paper_stat"] == 34.60
    assert c["top1_friedman"]["paper_significant"] is False
    assert all(c[f"top{x}_friedman"]["paper_significant"] for x in (2, 3))
    assert c["identities_significant"]["paper"] == "6 of 12"
    assert c["participants_top1_significant"]["paper"] == "12 of 49"
    assert c["participants_top1_single_method"]["paper"] == "4 of 12"
    for s, p in {"identity": 5.7e-6, "expected": 7.35e-6, "like": 2.28e-5}.items():
        assert c[f"likert_{s}_anova"]["paper_p"] == p
    assert c["average_rank_range"]["paper"] == "2.81 (edfm) to 3.12 (deep)"
    # average ranks: the paper says "only" EDFM vs Deep, Geo.1, Sela: all 10 pairs judged
    avg_pairs = [k for k in c if k.startswith("average_rank_") and c[k]["kind"] == "posthoc"]
    assert len(avg_pairs) == 10
    assert {k for k in avg_pairs if c[k]["paper_significant"]} == {
        "average_rank_edfm_deep", "average_rank_edfm_geo1", "average_rank_edfm_sela"}
    assert c["top2_edfm_sela"]["paper_p_bound"] == "< 0.01"
    top3 = {k for k in c if k.startswith("top3_") and c[k]["kind"] == "posthoc"}
    assert len(top3) == 6 and all(c[k]["paper_significant"] for k in top3)
    assert c["top3_sela_geo2"]["paper_better"] == "geo2"
    ident = {k for k in c if k.startswith("likert_identity_") and c[k]["kind"] == "posthoc"}
    assert len(ident) == 10
    assert {k for k in ident if c[k]["paper_significant"]} == {
        "likert_identity_edfm_sela", "likert_identity_edfm_deep", "likert_identity_sela_geo1",
        "likert_identity_geo1_deep"}
    assert c["likert_identity_mean_geo2"]["paper_stat"] == 2.6
    assert c["likert_identity_mean_geo2"]["verdict"] is None
    # every claim has a verdict from the rule's vocabulary, and the summary counts them
    verdicts = [x["verdict"] for x in rep["claims"] if x["verdict"] is not None]
    assert set(verdicts) <= {"same", "differs", "not testable"}
    assert sum(rep["summary"].values()) == len(verdicts)
    assert all(x["n_paper"] in (12, 49) and x["n_this"] is not None for x in rep["claims"])


def test_replication_numbers_are_the_papers_text():
    """Every published value the replication uses appears in section 5.4 of the paper."""
    if not PAPER_TEXT.exists():
        pytest.skip(f"the paper's text is not at {PAPER_TEXT}")
    text = PAPER_TEXT.read_text(encoding="utf-8")
    sec = text[text.index("5.4 Results"):text.index("6 DISCUSSION")]
    flat = re.sub(r"\s+", " ", sec)
    for _, section, _, published, chi2, p, bound, _ in PAPER_TESTS:
        assert f"{chi2:.2f}" in flat and f"5.4.{section[-1]}" in flat
        if p is not None:
            assert f"p = {p}" in flat
    for p in ("5.7e - 6", "7.35e - 6", "2.28e - 5"):
        assert p in flat
    assert sorted(PAPER_ANOVA_P.values()) == [5.7e-6, 7.35e-6, 2.28e-5]
    assert "Out of 12 distinct identities, 6 (identities 2, 5, 6, 7, 11, 12)" in flat
    assert "Out of 49 participants" in flat and "only 12 had a significant preference" in flat
    assert "only 4 towards a specific one" in flat
    assert [x[3:] for x in PAPER_COUNTS] == [(6, 12), (12, 49), (4, 12)]
    assert "between 2.81 (EDFM) and 3.12 (Deep)" in flat
    assert PAPER_RANGE == {"best": ("edfm", 2.81), "worst": ("deep", 3.12)}
    assert "significant differences only between EDFM and Deep, Geo.1, Sela" in flat
    assert "than Deep ($p < 0.05$) and Sela ($p < 0.01$)" in flat
    assert "Deep, Sela (mean = 3), and Geo.1, EDFM (mean = 2.3)" in flat
    assert "Geo.2 (mean = 2.6)" in flat


def _with(stats, path, value):
    import copy
    s = copy.deepcopy(stats)
    d = s
    for key in path[:-1]:
        d = d[key]
    d[path[-1]] = value
    return s


def test_verdict_rule(weak):
    s = weak["holm"].stats
    tables = weak["holm"].tables
    n1 = 1

    def claim(stats, cid):
        return {c["id"]: c for c in replicate(stats, tables, n1)["claims"]}[cid]

    # tests: the paper's Top-1 is not significant, Top-2 is
    assert claim(_with(s, ["top_k", "1", "friedman", "p"], 0.5), "top1_friedman")["verdict"] == "same"
    assert claim(_with(s, ["top_k", "1", "friedman", "p"], 0.01), "top1_friedman")["verdict"] == "differs"
    assert claim(_with(s, ["top_k", "2", "friedman", "p"], 0.01), "top2_friedman")["verdict"] == "same"
    assert claim(_with(s, ["top_k", "2", "friedman", "p"], None),
                 "top2_friedman")["verdict"] == "not testable"
    # pairs: significance and, where the paper names it, the better method
    post = s["average_rank"]["posthoc"]
    i = next(j for j, r in enumerate(post) if {r["a"], r["b"]} == {"edfm", "deep"})
    sig = _with(s, ["average_rank", "posthoc", i, "p"], 0.01)
    good = _with(sig, ["average_rank", "mean"], {"edfm": 2.8, "sela": 3, "geo1": 3, "geo2": 3,
                                                  "deep": 3.2})
    bad = _with(sig, ["average_rank", "mean"], {"edfm": 3.2, "sela": 3, "geo1": 3, "geo2": 3,
                                                 "deep": 2.8})
    assert claim(good, "average_rank_edfm_deep")["verdict"] == "same"
    assert claim(bad, "average_rank_edfm_deep")["verdict"] == "differs"
    nonsig = _with(good, ["average_rank", "posthoc", i, "p"], 0.2)
    assert claim(nonsig, "average_rank_edfm_deep")["verdict"] == "differs"
    assert claim(good, "average_rank_range")["verdict"] == "same"
    assert claim(bad, "average_rank_range")["verdict"] == "differs"
    # counts: Fisher's exact test of 6/12 against this study's proportion
    ids = {f"id{j:02d}": {"chi2": 1.0, "df": 4, "p": 0.01 if j <= 5 else 0.5}
           for j in range(1, 13)}
    c = claim(_with(s, ["by_identity"], ids), "identities_significant")
    assert c["this"].startswith("5 of 12") and c["verdict"] == "same"
    assert c["this_p"] == pytest.approx(st.fisher_exact([[6, 6], [5, 7]])[1])
    ids0 = {k: dict(v, p=0.5) for k, v in ids.items()}
    c = claim(_with(s, ["by_identity"], ids0), "identities_significant")
    # 6/12 against 0/12: the two tables as extreme, each C(12, 6) / C(24, 6)
    assert c["this_p"] == pytest.approx(2 * math.comb(12, 6) / math.comb(24, 6))
    assert c["verdict"] == "differs"


# --------------------------------------------------------------------------- power

def test_paper_power_sizes_are_the_smallest_reaching_80_percent():
    rows = {r["id"]: r for r in paper_power(n_this=30)}
    crit = st.chi2.isf(0.05, 4)
    for rid, chi2 in (("average_rank_friedman", 12.21), ("top1_friedman", 4.14),
                      ("top2_friedman", 9.74), ("top3_friedman", 34.60)):
        r = rows[rid]
        lam = (chi2 - 4) / 49
        n = r["n_needed"]
        assert st.ncx2.sf(crit, 4, lam * n) >= 0.8 > st.ncx2.sf(crit, 4, lam * (n - 1))
        assert r["effect"] == pytest.approx(chi2 / (49 * 4))          # Kendall's W
        assert r["n_needed_plugin"] <= n                                # plug-in is optimistic
        assert r["power_at_this_n"] == pytest.approx(st.ncx2.sf(crit, 4, lam * 30))
    assert rows["average_rank_friedman"]["n_needed"] == 72
    assert rows["top1_friedman"]["n_needed"] == 4178
    assert rows["top3_friedman"]["n_needed"] == 20
    for rid, p in (("likert_identity_anova", 5.7e-6), ("likert_expected_anova", 7.35e-6),
                   ("likert_like_anova", 2.28e-5)):
        r = rows[rid]
        F = st.f.isf(p, 4, 192)
        assert r["statistic"] == pytest.approx(F)
        assert st.f.sf(r["statistic"], 4, 192) == pytest.approx(p)
        lam = 4 * (F * 190 / 192 - 1) / 49
        n = r["n_needed"]
        df2 = lambda m: 4 * (m - 1)  # noqa: E731
        assert st.ncf.sf(st.f.isf(0.05, 4, df2(n)), 4, df2(n), lam * n) >= 0.8
        assert st.ncf.sf(st.f.isf(0.05, 4, df2(n - 1)), 4, df2(n - 1), lam * (n - 1)) < 0.8
    assert rows["posthoc"]["n_needed"] is None and rows["posthoc"]["reason"]


def test_noncentral_approximation_predicts_simulated_power():
    """lambda from the mean chi2 at 49 participants predicts the simulated power at 100."""
    # A small effect (power about .2 at 49, .4 at 100), where the prediction matters.
    model = PreferenceModel(worth={"edfm": 1.12, "sela": 1, "geo1": 1, "geo2": 1, "deep": 0.95},
                            participant_sd=0.3)
    rng = np.random.default_rng(3)
    p49 = simulate_average_rank_p(model, 49, 800, rng)
    lam_pp = (float(np.mean(st.chi2.isf(p49, 4))) - 4) / 49
    p100 = simulate_average_rank_p(model, 100, 800, rng)
    simulated = float(np.mean(p100 < 0.05))
    predicted = _power_at("chi2", lam_pp, 100, 4, 0.05)
    # Monte Carlo SE of the simulated power ~.017; lambda's estimate adds some more.
    assert 0.25 < simulated < 0.6
    assert abs(predicted - simulated) < 0.07, (predicted, simulated)


def test_power_paper_command(tmp_path):
    res = run_cli("power", "--paper")
    assert res.returncode == 0, res.stderr
    assert re.search(r"Friedman on average ranks \(5\.4\.1\)\s+Kendall's W 0\.062\s+72", res.stdout)
    assert "not computable" in res.stdout
    res = run_cli("power", "--paper", "--out", tmp_path / "p.json", "--json")
    assert res.returncode == 0
    import json
    assert json.loads((tmp_path / "p.json").read_text())["tests"][0]["n_needed"] == 72
    res = run_cli("power", "--paper", "--effect", "edfm=2")
    assert res.returncode == 2 and "--paper" in res.stderr
    res = run_cli("power", "--paper", "--target", "1.5")
    assert res.returncode == 2 and "--target" in res.stderr


def test_report_shows_the_replication_and_power_tables(weak):
    from analysis.report import render_report
    html = render_report(weak["holm"], {})
    assert "Replication of the paper" in html and "Power of a replication" in html
    assert "\u03c7\u00b2 = 12.21; p &lt; 0.05" in html
    assert "12 of 49" in html and "p = 5.7e-6" in html
    rows = re.findall(r'<td class="(same|differs|untestable)">', html)
    assert len(rows) == sum(weak["holm"].stats["replication"]["summary"].values())
