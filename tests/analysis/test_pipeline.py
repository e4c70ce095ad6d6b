"""The whole `caristudy analyze` path on simulated studies, and the stats.json contract."""
import base64
import io
import json
import re

import numpy as np
import pandas as pd
import pingouin as pg
import pytest
import scipy.stats as st
from PIL import Image

from analysis.data import validate
from analysis.figures import make_figures
from analysis.pipeline import run_analysis
from analysis.power import simulate_average_rank_p
from analysis.preference import PreferenceModel
from analysis.rankings import average_ranks, rank_cube
from analysis.synthetic import simulate_tables
from analysis.stats import friedman_batch, pairwise_wilcoxon, rm_anova
from caristudy_common.errors import BadInput
from tests.analysis.conftest import run_process

METHODS = ["edfm", "sela", "geo1", "geo2", "deep"]
POSTHOC_KEYS = {"a", "b", "W", "p", "p_holm"}


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """`caristudy simulate` with geo2 preferred, then `caristudy analyze`, as real processes."""
    root = tmp_path_factory.mktemp("planted")
    data, out = root / "data", root / "out"
    res = run_process("simulate", "--out", data, "--participants", 60, "--seed", 4,
                      "--prefer", "geo2", "--strength", 2)
    assert res.returncode == 0, res.stderr
    res = run_process("analyze", "--data", data, "--out", out)
    assert res.returncode == 0, res.stderr
    return {"data": data, "out": out, "stdout": res.stdout,
            "stats": json.loads((out / "stats.json").read_text())}


def test_stats_json_follows_the_contract(planted):
    s = planted["stats"]
    for key in ("n_participants", "methods", "average_rank", "by_identity", "top_k",
                "per_participant", "likert"):
        assert key in s
    assert s["n_participants"] == 60 and s["methods"] == METHODS
    ar = s["average_rank"]
    assert set(ar) == {"mean", "friedman", "posthoc"}
    assert set(ar["mean"]) == set(METHODS)
    assert set(ar["friedman"]) == {"chi2", "df", "p", "kendall_w"} and ar["friedman"]["df"] == 4
    assert len(ar["posthoc"]) == 10 and all(set(r) == POSTHOC_KEYS for r in ar["posthoc"])
    assert len(s["by_identity"]) == 12
    assert all(set(v) == {"chi2", "df", "p"} for v in s["by_identity"].values())
    assert set(s["top_k"]) == {"1", "2", "3"}
    for v in s["top_k"].values():
        assert set(v) == {"friedman", "posthoc"} and set(v["friedman"]) == {"chi2", "df", "p"}
        assert len(v["posthoc"]) == 10 and all(set(r) == POSTHOC_KEYS for r in v["posthoc"])
    pp = s["per_participant"]
    assert set(pp) == {"alpha", "n_significant", "tests"} and pp["alpha"] == 0.05
    assert len(pp["tests"]) == 60 and all(set(v) == {"chi2", "p"} for v in pp["tests"].values())
    assert pp["n_significant"] == sum(v["p"] < 0.05 for v in pp["tests"].values())
    t1 = s["per_participant_top1"]
    assert set(t1) == {"alpha", "n_significant", "tests"} and t1["alpha"] == 0.05
    assert set(t1["tests"]) == set(pp["tests"])
    assert all(set(v) == {"chi2", "p"} for v in t1["tests"].values())
    assert t1["n_significant"] == sum(v["p"] < 0.05 for v in t1["tests"].values())
    rep = s["replication"]
    assert {"source", "paper_n", "this_n", "claims", "summary", "verdict_rule", "power"} <= set(rep)
    assert rep["this_n"]["participants"] == 60 and len(rep["claims"]) > 40
    assert set(s["likert"]) == {"identity", "expected", "like"}
    for v in s["likert"].values():
        assert set(v) == {"mean", "anova", "posthoc"}
        assert set(v["anova"]) == {"F", "df1", "df2", "p", "eps_gg", "p_gg", "eta2_g"}
        assert (v["anova"]["df1"], v["anova"]["df2"]) == (4, 4 * 59)
        assert len(v["posthoc"]) == 10


def test_planted_preference_comes_out_first_and_significant(planted):
    s = planted["stats"]
    means = s["average_rank"]["mean"]
    assert min(means, key=means.get) == "geo2"
    assert s["average_rank"]["friedman"]["p"] < 0.001
    for r in s["average_rank"]["posthoc"]:
        if "geo2" in (r["a"], r["b"]):
            assert r["p_holm"] < 0.05, r
            # W is V of a - b: geo2 ranks lower (better), so geo2 - other is mostly negative.
            n = 60
            assert (r["W"] < n * (n + 1) / 4) == (r["a"] == "geo2")
    top1 = s["top_k"]["1"]
    assert top1["friedman"]["p"] < 0.001
    pl = s["extras"]["plackett_luce"]
    assert max(pl["worth"], key=pl["worth"].get) == "geo2"
    assert pl["ci95"]["geo2"][0] > 0.2  # above "no preference"
    for st_ in ("identity", "expected", "like"):  # the planted model rates geo2 3.8
        lk = s["likert"][st_]
        assert max(lk["mean"], key=lk["mean"].get) == "geo2"
        assert lk["anova"]["p_gg"] < 0.001


def test_report_is_self_contained_and_states_results(planted):
    html = (planted["out"] / "report.html").read_text()
    s = planted["stats"]
    f = s["average_rank"]["friedman"]
    assert f"Friedman \u03c7\u00b2(4) = {f['chi2']:.2f}, p &lt; .001" in html
    assert re.search(r"F\(4, 236\) = \d+\.\d\d, p", html)
    assert "Greenhouse-Geisser" in html and "generalized" in html
    # no external resource: every image is embedded
    assert not re.search(r"(src|href)=\"(https?:|//|file:)", html)
    imgs = re.findall(r'<img[^>]+src="([^"]+)"', html)
    assert len(imgs) >= 7 and all(i.startswith("data:image/png;base64,") for i in imgs)
    png = Image.open(io.BytesIO(base64.b64decode(imgs[0].split(",", 1)[1])))
    assert png.size[0] > 400
    assert "participants analysed" in planted["stdout"]


def test_figures_and_tables_are_written(planted):
    out = planted["out"]
    names = {p.name for p in (out / "figures").glob("*.png")}
    assert {"average_rank_box.png", "rank_distribution.png", "identity_heatmap.png",
            "plackett_luce.png", "likert_identity.png", "likert_expected.png",
            "likert_like.png"} <= names
    for p in (out / "figures").glob("*.png"):
        im = np.asarray(Image.open(p).convert("L"), dtype=float)
        assert im.shape[0] > 200 and im.std() > 10, p  # not blank
    avg = pd.read_csv(out / "tables" / "average_ranks.csv", dtype={"participant": str})
    assert list(avg.columns) == ["participant"] + METHODS and len(avg) == 60
    post = pd.read_csv(out / "tables" / "likert_posthoc.csv")
    assert len(post) == 30


def test_figures_drawn_in_two_processes_are_the_files_drawn_in_one(tmp_path):
    result = run_analysis(validate(simulate_tables(PreferenceModel.planted("sela", 2.0),
                                                   participants=30, seed=5)))
    one = make_figures(result, tmp_path / "one", processes=1)
    two = make_figures(result, tmp_path / "two", processes=2)
    assert list(one) == list(two) and len(one) == 8  # the report's order
    for name, path in one.items():
        assert path.read_bytes() == two[name].read_bytes(), name
    with pytest.raises(BadInput, match="processes"):
        make_figures(result, tmp_path / "none", processes=0)


def test_statistics_equal_the_libraries_one_test_at_a_time(planted):
    """The vectorised paths give what one pingouin/scipy call per test gives."""
    from analysis.data import load
    data = load(data_dir=planted["data"])
    s = planted["stats"]
    cube = rank_cube(data.rankings)
    # average ranks: pingouin's Friedman on the per-participant means
    avg = average_ranks(cube)
    ref = pg.friedman(data=avg, dv="avg_rank", within="method", subject="participant")
    assert s["average_rank"]["friedman"]["chi2"] == pytest.approx(float(ref["Q"].iloc[0]))
    assert s["average_rank"]["friedman"]["kendall_w"] == pytest.approx(float(ref["W"].iloc[0]))
    # per participant: scipy on that participant's 12 x 5 ranks (identities = blocks)
    rk = data.rankings
    for pid in ("P00001", "P00033"):
        wide = rk[rk["participant"] == pid].pivot(index="identity", columns="method",
                                                  values="rank")[METHODS]
        r = st.friedmanchisquare(*wide.to_numpy().T)
        assert s["per_participant"]["tests"][pid]["chi2"] == pytest.approx(r.statistic)
        assert s["per_participant"]["tests"][pid]["p"] == pytest.approx(r.pvalue)
    # per identity: pingouin on that identity's participants x methods ranks
    sub = rk[rk["identity"] == "id05"]
    ref = pg.friedman(data=sub, dv="rank", within="method", subject="participant")
    assert s["by_identity"]["id05"]["chi2"] == pytest.approx(float(ref["Q"].iloc[0]))
    # Top-2 counted by hand for one participant
    mine = rk[rk["participant"] == "P00007"]
    counts = mine[mine["rank"] <= 2].groupby("method").size().reindex(METHODS, fill_value=0)
    top2 = pd.read_csv(planted["out"] / "tables" / "top2_counts.csv", index_col=0)
    assert top2.loc["P00007"].tolist() == counts.tolist()


# --------------------------------------------------------------------------- null hypothesis

def test_no_preference_gives_the_nominal_rate_of_significant_average_rank_tests():
    # 3,000 simulated null studies of 30 participants through the vectorised Friedman
    # test on average ranks: the false-positive rate must be 5% (+- 3 binomial SDs).
    p = simulate_average_rank_p(PreferenceModel.uniform(), 30, 3000, np.random.default_rng(7))
    rate = float(np.mean(p < 0.05))
    sd = np.sqrt(0.05 * 0.95 / 3000)
    assert abs(rate - 0.05) < 3 * sd + 0.005, rate


def test_no_preference_nominal_rate_for_identities_and_participants():
    model = PreferenceModel(participant_sd=0.0)  # nobody has a taste: a true null for everyone
    rng = np.random.default_rng(8)
    ranks = model.sample_ranks(3000, 12, METHODS, rng)
    _, p_participant = friedman_batch(ranks)                  # identities as blocks
    # 1,200 identities seen by 30 participants each
    _, p_identity = friedman_batch(ranks.reshape(1200, 30, 5))
    assert 0.035 < np.mean(p_participant < 0.05) < 0.065
    assert 0.035 < np.mean(p_identity < 0.05) < 0.065


def test_no_preference_nominal_rate_for_wilcoxon_and_likert_anova():
    rng = np.random.default_rng(9)
    model = PreferenceModel.uniform()
    hits_w, hits_a, n_sets = 0, 0, 200
    for _ in range(n_sets):
        ranks = model.sample_ranks(25, 12, METHODS, rng).mean(axis=1)
        d = pd.DataFrame(ranks[:, :2], columns=["a", "b"]).reset_index().melt(
            id_vars="index", var_name="method", value_name="v")
        hits_w += pairwise_wilcoxon(d, "v", "method", "index")["p"].iloc[0] < 0.05
        scores = model.sample_likert(25, METHODS, ["like"], rng)[:, :, 0]
        lk = pd.DataFrame(scores, columns=METHODS).reset_index().melt(
            id_vars="index", var_name="method", value_name="score")
        hits_a += rm_anova(lk, "score", "method", "index")["p_gg"].iloc[0] < 0.05
    assert hits_w / n_sets < 0.1 and hits_a / n_sets < 0.1
    assert hits_w + hits_a > 0  # the tests can reject at all


def test_full_pipeline_on_null_studies_rarely_finds_an_effect():
    significant = 0
    for seed in range(12):
        data = validate(simulate_tables(PreferenceModel.uniform(), participants=15, seed=seed))
        s = run_analysis(data).stats
        significant += s["average_rank"]["friedman"]["p"] < 0.05
        assert s["n_participants"] == 15
    assert significant <= 3  # P(X >= 4 | 12 tests at 5%) = 0.002


def test_weak_preference_needs_more_participants():
    model = PreferenceModel.planted("edfm", 1.3)
    small = run_analysis(validate(simulate_tables(model, participants=300, seed=2))).stats
    assert small["average_rank"]["friedman"]["p"] < 0.01
    means = small["average_rank"]["mean"]
    assert min(means, key=means.get) == "edfm"
