"""Plackett-Luce fit, the preference model, `caristudy simulate` and `caristudy power`."""
import json
import math

import numpy as np
import pandas as pd
import pytest

from analysis.constants import IDENTITY_NAMES, LIKERT_COLUMNS, PARTICIPANTS_COLUMNS, RANKINGS_COLUMNS
from analysis.data import load
from analysis.plackett_luce import fit_plackett_luce
from analysis.power import fit_model, power_curve, smallest_sufficient
from analysis.preference import PreferenceModel
from caristudy_common.errors import BadInput
from tests.analysis.conftest import run_cli, run_process

METHODS = ["edfm", "sela", "geo1", "geo2", "deep"]


# --------------------------------------------------------------------------- Plackett-Luce

def test_plackett_luce_with_two_items_is_the_binomial_closed_form():
    # With two items Plackett-Luce is Bradley-Terry: the MLE of log(w_a / w_b) is
    # log(n_a / n_b) with standard error sqrt(1/n_a + 1/n_b).
    n_a, n_b = 70, 30
    ranks = np.array([[1, 2]] * n_a + [[2, 1]] * n_b)
    fit = fit_plackett_luce(ranks, ["a", "b"])
    t = fit["table"].set_index("method")
    assert fit["converged"]
    assert t.loc["a", "log_worth"] - t.loc["b", "log_worth"] == pytest.approx(math.log(n_a / n_b))
    assert t.loc["a", "worth"] == pytest.approx(0.7)
    assert 2 * t.loc["a", "se"] == pytest.approx(math.sqrt(1 / n_a + 1 / n_b), rel=1e-6)
    # likelihood ratio against 50:50 = the binomial G statistic
    g = 2 * (n_a * math.log(n_a / 50) + n_b * math.log(n_b / 50))
    assert fit["lr_test"]["chi2"] == pytest.approx(g)


def test_plackett_luce_recovers_planted_worths():
    truth = {"edfm": 3.0, "sela": 1.0, "geo1": 1.5, "geo2": 0.5, "deep": 1.0}
    model = PreferenceModel(worth=truth, participant_sd=0.0)
    ranks = model.sample_ranks(2000, 12, METHODS, np.random.default_rng(3)).reshape(-1, 5)
    t = fit_plackett_luce(ranks, METHODS)["table"].set_index("method")
    w = np.array([truth[m] for m in METHODS])
    w = w / w.sum()
    inside = (t["ci_low"].to_numpy() <= w) & (w <= t["ci_high"].to_numpy())
    assert inside.sum() >= 4  # 95% intervals
    assert t["worth"].to_numpy() == pytest.approx(w, abs=0.01)


# --------------------------------------------------------------------------- preference model

def test_vectorised_sampling_matches_the_one_at_a_time_sampler():
    model = PreferenceModel.planted("geo1", 3.0)
    rng = np.random.default_rng(0)
    fast = model.sample_ranks(4000, 1, METHODS, rng)[:, 0]
    slow = np.array([[model.rank(METHODS, rng, model.participant_worths(METHODS, rng))[m]
                      for m in METHODS] for _ in range(4000)])
    first_fast = (fast == 1).mean(axis=0)
    first_slow = (slow == 1).mean(axis=0)
    assert first_fast == pytest.approx(first_slow, abs=0.03)
    assert first_fast[2] == pytest.approx(3 / 7, abs=0.03)  # 3 / (3 + 4 x 1), mildly noisy
    assert np.all(np.sort(fast, axis=1) == np.arange(1, 6))
    scores = model.sample_likert(3000, METHODS, ["like"], rng)
    assert scores.min() >= 1 and scores.max() <= 5
    assert scores[:, 2, 0].mean() > scores[:, 0, 0].mean() + 0.5


def test_model_file_round_trip_and_errors(tmp_path):
    f = tmp_path / "model.toml"
    f.write_text('participant_sd = 0.1\n[worth]\nsela = 2.5\n[likert_mean.like]\nsela = 4.2\n')
    m = PreferenceModel.from_toml(f)
    assert m.worth["sela"] == 2.5 and m.worth["edfm"] == 1.0 and m.participant_sd == 0.1
    assert PreferenceModel.from_mapping(m.to_mapping()) == m
    # a study's own method ids are free; names that are not ids are refused
    f.write_text('points = 7\n[worth]\npicasso = 2\n[likert_mean.realism]\npicasso = 6.5\n')
    m = PreferenceModel.from_toml(f)
    assert m.worth["picasso"] == 2 and m.points == 7 and PreferenceModel.from_mapping(
        m.to_mapping()) == m
    f.write_text('[worth]\nPicasso = 2\n')
    with pytest.raises(BadInput, match="method id in worth 'Picasso' must match"):
        PreferenceModel.from_toml(f)
    f.write_text('[likert_mean.realism]\nsela = 6.5\n')
    with pytest.raises(BadInput, match=r"must be in \[1, 5\], got 6.5"):
        PreferenceModel.from_toml(f)
    f.write_text('[worth]\nsela = -1\n')
    with pytest.raises(BadInput, match="positive"):
        PreferenceModel.from_toml(f)


# --------------------------------------------------------------------------- simulate

def test_simulate_writes_the_export_contract(tmp_path):
    res = run_process("simulate", "--out", tmp_path / "s", "--participants", 6, "--seed", 5,
                      "--prefer", "deep", "--strength", 3)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["participants"] == 6 and summary["model"]["worth"]["deep"] == 3
    rk = pd.read_csv(tmp_path / "s" / "rankings.csv")
    lk = pd.read_csv(tmp_path / "s" / "likert.csv")
    pp = pd.read_csv(tmp_path / "s" / "participants.csv")
    assert tuple(rk.columns) == RANKINGS_COLUMNS
    assert tuple(lk.columns) == LIKERT_COLUMNS
    assert tuple(pp.columns) == PARTICIPANTS_COLUMNS
    assert len(rk) == 6 * 12 * 5 and len(lk) == 6 * 5 * 3 and len(pp) == 6
    assert sorted(rk["identity"].unique()) == list(IDENTITY_NAMES)
    for _, trial in rk.groupby(["participant", "trial"]):
        assert sorted(trial["position"]) == [1, 2, 3, 4, 5]
        assert sorted(trial["rank"]) == [1, 2, 3, 4, 5]
        assert trial["identity"].nunique() == 1
    # positions and identity order are randomized per participant
    first = rk[rk["trial"] == 1].groupby("participant")["identity"].first()
    assert first.nunique() > 1
    assert rk.groupby(["method"])["position"].nunique().min() == 5
    assert (pp["status"] == "completed").all()
    assert pd.to_datetime(pp["completed_at"]).gt(pd.to_datetime(pp["started_at"])).all()
    load(data_dir=tmp_path / "s")  # valid for the analysis


def test_simulate_is_seeded(tmp_path):
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        assert run_cli("simulate", "--out", tmp_path / name, "--participants", 3,
                       "--seed", seed).returncode == 0
    a, b, c = (tmp_path / n / "rankings.csv" for n in "abc")
    assert a.read_text() == b.read_text() != c.read_text()


def test_simulate_bad_options(tmp_path):
    res = run_cli("simulate", "--participants", 3)
    assert res.returncode == 2 and "exactly one of --url URL or --out DIR" in res.stderr
    res = run_cli("simulate", "--out", tmp_path, "--participants", 3, "--prefer", "picasso")
    assert res.returncode == 2 and "unknown method 'picasso'" in res.stderr
    res = run_cli("simulate", "--out", tmp_path, "--participants", 0)
    assert res.returncode == 2 and "at least 1" in res.stderr


# --------------------------------------------------------------------------- power

def test_power_is_alpha_without_effect_and_grows_with_participants():
    null = power_curve(PreferenceModel.uniform(), [20, 60], n_sims=800, seed=1)
    assert (null["power"] < 0.09).all() and (null["power"] > 0.02).all()
    eff = power_curve(PreferenceModel.planted("edfm", 1.3), [10, 40, 160], n_sims=400, seed=1)
    assert eff["power"].is_monotonic_increasing
    assert eff["power"].iloc[-1] > 0.95 and eff["power"].iloc[0] < 0.6
    assert smallest_sufficient(eff, 0.8) in (40, 160)
    assert (eff["ci_low"] <= eff["power"]).all() and (eff["power"] <= eff["ci_high"]).all()


def test_fit_model_recovers_worths_and_taste_spread(tmp_path):
    from analysis.synthetic import simulate_tables
    from analysis.data import validate
    truth = PreferenceModel(worth={"edfm": 2.0, "sela": 1.0, "geo1": 1.0, "geo2": 1.0,
                                   "deep": 0.5}, participant_sd=0.6)
    data = validate(simulate_tables(truth, participants=400, seed=3))
    m = fit_model(data)
    ratio = m.worth["edfm"] / m.worth["deep"]
    assert ratio == pytest.approx(4.0, rel=0.25)
    assert 0.3 <= m.participant_sd <= 0.9


def test_power_cli_reports_the_needed_size(tmp_path):
    res = run_process("power", "--effect", "edfm=1.5", "--participants", "10,40,120",
                      "--sims", 300, "--seed", 2, "--out", tmp_path / "p.json")
    assert res.returncode == 0, res.stderr
    assert "smallest size with power >= 0.8:" in res.stdout
    summary = json.loads((tmp_path / "p.json").read_text())
    assert [r["participants"] for r in summary["power"]] == [10, 40, 120]
    assert summary["smallest_sufficient"] in (40, 120)


def test_power_from_data_and_bad_options(tmp_path):
    assert run_cli("simulate", "--out", tmp_path / "pilot", "--participants", 20, "--seed", 1,
                   "--prefer", "sela", "--strength", 1.5).returncode == 0
    res = run_cli("power", "--from-data", tmp_path / "pilot", "--participants", "20,80",
                  "--sims", 200, "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["source"].startswith("fitted to")
    assert max(out["model"]["worth"], key=out["model"]["worth"].get) == "sela"
    res = run_cli("power", "--effect", "edfm=1.5", "--from-data", tmp_path / "pilot")
    assert res.returncode == 2 and "exactly one of" in res.stderr
    res = run_cli("power", "--effect", "edfm:1.5")
    assert res.returncode == 2 and "METHOD=WORTH" in res.stderr
    res = run_cli("power", "--effect", "edfm=2", "--participants", "ten")
    assert res.returncode == 2 and "comma-separated list of integers" in res.stderr
