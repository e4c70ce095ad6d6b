"""`caristudy analyze` with pairwise trials (issue #34): the stats.json key
``pairwise``, the report section and the scale figure, a pairwise-only study
and a study with both tasks (Kendall's tau of the two orders)."""
from __future__ import annotations

import json

import pandas as pd
import pytest

from analysis.pairwise_sim import simulate_pairwise, write_pairwise_tables
from analysis.preference import PreferenceModel
from analysis.synthetic import simulate_tables, write_tables

from .conftest import run_cli

HAND = [  # 2 methods, 4 answers, 3 for "a": Phi(d / 1.4826) = 3/4 -> d = 1 JOD (docs/pairwise.md)
    ("P00001", 1, "id01", "a", "b", "a", 900), ("P00001", 2, "id01", "b", "a", "a", 800),
    ("P00002", 1, "id01", "a", "b", "a", 700), ("P00002", 2, "id01", "b", "a", "b", 600),
    ("P00002", 3, "id01", "a", "b", "", 500),  # "no difference": left out of the scaling
]


def test_pairwise_only_study_hand_check(tmp_path):
    data = tmp_path / "data"
    tables = simulate_pairwise({"a": 0.0, "b": 0.0}, participants=2, identities=1, seed=1)
    tables["pairwise"] = pd.DataFrame(HAND, columns=tables["pairwise"].columns)
    write_pairwise_tables(tables, data)
    out = tmp_path / "out"
    r = run_cli("analyze", "--data", data, "--out", out, "--pairwise-bootstrap", 20)
    assert r.returncode == 0, r.stderr + r.stdout
    st = json.loads((out / "stats.json").read_text())["pairwise"]
    assert st["jod"]["a"] == pytest.approx(0.5, abs=1e-4)
    assert st["jod"]["b"] == pytest.approx(-0.5, abs=1e-4)
    assert st["n_answers"] == 4 and st["n_no_difference"] == 1 and st["n_participants"] == 2
    report = (out / "report.html").read_text()
    assert "Pairwise comparisons" in report and "a (0.50 JOD)" in report
    assert (out / "figures" / "pairwise_scale.png").stat().st_size > 1000
    assert len(pd.read_csv(out / "tables" / "pairwise_scale.csv"))


def test_both_tasks_agreement(tmp_path):
    data = tmp_path / "data"
    worth = {"edfm": 0.5, "sela": 0.7, "geo1": 1.6, "geo2": 1.2, "deep": 2.2}
    write_tables(simulate_tables(PreferenceModel(worth), participants=12, seed=5), data)
    pw = simulate_pairwise({m: 1.5 * __import__("math").log(w) for m, w in worth.items()},
                           participants=10, identities=3, seed=2)["pairwise"]
    pw["participant"] = pw["participant"].str.replace("P", "Q")  # between-subject
    people = pd.read_csv(data / "participants.csv")
    extra = pd.DataFrame({"participant": pw["participant"].unique(), "status": "completed",
                          "started_at": "2026-01-05T09:00:00Z",
                          "completed_at": "2026-01-05T09:10:00Z", "age": 30, "gender": ""})
    pd.concat([people, extra]).to_csv(data / "participants.csv", index=False)
    pw.to_csv(data / "pairwise.csv", index=False)
    out = tmp_path / "out"
    r = run_cli("analyze", "--data", data, "--out", out, "--pairwise-bootstrap", 20)
    assert r.returncode == 0, r.stderr + r.stdout
    stats = json.loads((out / "stats.json").read_text())
    assert "average_rank" in stats and "pairwise" in stats
    ag = stats["pairwise"]["ranking_agreement"]
    # both orders follow the same worths: measured tau 1.0 (seeded); bound 0.6 for noise
    assert ag["kendall_tau"] >= 0.6 and ag["ci_low"] <= ag["kendall_tau"] <= ag["ci_high"]
    assert ag["n_ranking_participants"] == 12
    assert "Ranking and pairwise orders" in (out / "report.html").read_text()


def test_simulate_and_power_for_pairwise(tmp_path):
    data, out = tmp_path / "sim", tmp_path / "out"
    r = run_cli("simulate", "--out", data, "--participants", 4, "--task", "pairwise",
                "--pairs", 20, "--prefer", "deep", "--strength", 3, "--identities", 4)
    assert r.returncode == 0, r.stderr
    pw = pd.read_csv(data / "pairwise.csv")
    assert len(pw) == 80 and list(pw.columns) == ["participant", "trial", "identity", "left",
                                                  "right", "chosen", "rt_ms"]
    assert len(pd.read_csv(data / "rankings.csv")) == 0
    r = run_cli("analyze", "--data", data, "--out", out, "--pairwise-bootstrap", 10,
                "--no-figures")
    assert r.returncode == 0, r.stderr
    jod = json.loads((out / "stats.json").read_text())["pairwise"]["jod"]
    assert max(jod, key=jod.get) == "deep"  # worth 3 = 1 JOD above the others
    r = run_cli("power", "--task", "pairwise", "--effect", "deep=3", "--participants", "3",
                "--sims", 5, "--pairs", 20, "--identities", 4, "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["power"]
    assert {row["method"] for row in rows} == {"edfm", "sela", "geo1", "geo2", "deep"}
    bad = run_cli("simulate", "--out", data, "--participants", 2, "--pairs", 5)
    assert bad.returncode == 2 and "--pairs goes with --task pairwise" in bad.stderr
    bad = run_cli("power", "--task", "pairwise", "--participants", "3")
    assert bad.returncode == 2 and "--effect" in bad.stderr
