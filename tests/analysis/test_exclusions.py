"""Exclusion rules: applied before the statistics, listed with their reasons."""
import json

import pytest

from analysis.data import validate
from analysis.exclusions import ExclusionRules, apply_exclusions
from analysis.preference import PreferenceModel
from analysis.synthetic import simulate_tables, write_tables
from caristudy_common.errors import BadInput
from tests.analysis.conftest import run_cli


@pytest.fixture
def messy():
    """10 completed participants, plus: one in progress with 5 trials, one speeder,
    one who failed the attention check, one withdrawn."""
    t = simulate_tables(PreferenceModel.uniform(), participants=14, seed=21)
    rk, lk, pp = t["rankings"], t["likert"], t["participants"]
    pp["attention_passed"] = "true"
    # P00011: in progress, only trials 1-5 answered, no Likert
    pp.loc[pp["participant"] == "P00011", ["status", "completed_at"]] = ["in_progress", None]
    t["rankings"] = rk = rk[~((rk["participant"] == "P00011") & (rk["trial"] > 5))]
    t["likert"] = lk = lk[lk["participant"] != "P00011"]
    # P00012: a speeder (800 ms per ranking trial)
    rk.loc[rk["participant"] == "P00012", "rt_ms"] = 800
    # P00013: failed the attention check
    pp.loc[pp["participant"] == "P00013", "attention_passed"] = "false"
    # P00014: withdrawn (but with complete answers)
    pp.loc[pp["participant"] == "P00014", "status"] = "withdrawn"
    return t


def test_default_rules_keep_completed_with_complete_data(messy):
    kept, excluded, notes = apply_exclusions(validate(messy))
    reasons = dict(zip(excluded["participant"], excluded["reason"]))
    assert set(reasons) == {"P00011", "P00013", "P00014"}
    assert reasons["P00011"] == "status in_progress"
    assert reasons["P00013"] == "failed attention check attention_passed"
    assert reasons["P00014"] == "status withdrawn"
    assert kept.participants["participant"].nunique() == 11  # the speeder stays by default


def test_speeders_and_incomplete_with_configured_rules(messy):
    rules = ExclusionRules(statuses=("completed", "in_progress", "withdrawn"),
                           min_median_trial_ms=2000)
    kept, excluded, _ = apply_exclusions(validate(messy), rules)
    reasons = dict(zip(excluded["participant"], excluded["reason"]))
    assert reasons["P00011"].startswith("incomplete: 5 of 12 ranking trials, 0 of 15 Likert")
    assert reasons["P00012"] == "speeder: median trial time 800 ms < 2000 ms"
    assert "P00014" not in reasons
    assert set(kept.rankings["participant"]) == set(kept.participants["participant"])
    assert "P00012" not in set(kept.rankings["participant"])


def test_total_duration_and_retest_rules(messy):
    pp = messy["participants"]
    pp.loc[pp["participant"] == "P00003", "completed_at"] = pp.loc[
        pp["participant"] == "P00003", "started_at"]
    pp["retest_tau"] = 0.8
    pp.loc[pp["participant"] == "P00004", "retest_tau"] = -0.2
    rules = ExclusionRules(min_duration_s=60, min_retest_tau=0.0)
    _, excluded, _ = apply_exclusions(validate(messy), rules)
    reasons = dict(zip(excluded["participant"], excluded["reason"]))
    assert reasons["P00003"] == "speeder: total duration 0 s < 60 s"
    assert reasons["P00004"].startswith("failed retest: retest_tau -0.2")


def test_exclusions_reach_stats_and_report(messy, tmp_path):
    folder = tmp_path / "data"
    write_tables(messy, folder)
    cfg = tmp_path / "rules.toml"
    cfg.write_text('[exclusions]\nstatuses = ["completed"]\nmin_median_trial_ms = 2000\n')
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "out", "--no-figures",
                  "--exclusions", cfg)
    assert res.returncode == 0, res.stderr
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["n_participants"] == 10
    assert stats["exclusions"]["n_total"] == 14 and stats["exclusions"]["n_excluded"] == 4
    html = (tmp_path / "out" / "report.html").read_text()
    assert "4 of 14 excluded" in html
    assert "speeder: median trial time 800 ms" in html and "status withdrawn" in html
    assert "median ranking time at least 2000 ms" in html
    assert len(stats["per_participant"]["tests"]) == 10


def test_bad_rules_are_bad_input(tmp_path):
    with pytest.raises(BadInput, match="unknown setting"):
        ExclusionRules.from_mapping({"min_speed": 3})
    with pytest.raises(BadInput, match="statuses"):
        ExclusionRules(statuses=("finished",))
    with pytest.raises(BadInput, match="must be a number"):
        ExclusionRules.from_mapping({"min_duration_s": "fast"})
    bad = tmp_path / "x.toml"
    bad.write_text("statuses = [")
    with pytest.raises(BadInput, match="not valid TOML"):
        ExclusionRules.from_toml(bad)


def test_attention_column_with_other_values(messy):
    messy["participants"]["attention_score"] = "7"
    _, _, notes = apply_exclusions(validate(messy))
    assert any("attention_score" in n for n in notes)
    with pytest.raises(BadInput, match="not a pass/fail value"):
        apply_exclusions(validate(messy), ExclusionRules(attention_columns=("attention_score",)))
