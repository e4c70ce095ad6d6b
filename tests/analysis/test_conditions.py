"""Between-subject conditions (issue 33): each condition's analysis and the conditions compared.

The fixed export ``data/conditions40`` (:func:`write_conditions40`; regenerate with
``python -m tests.analysis.test_conditions tests/analysis/data/conditions40``): 40
completed participants balanced over two conditions (20 and 20) plus one pilot walk
(condition ``shaded``, so that ``--include-pilot`` gives unequal groups of 21 and 20),
study version 1, statements ``identity`` and ``like`` on 5 points.  ``shaded`` shows
edfm, sela, geo1, geo2 with edfm preferred; ``sketch`` shows edfm, sela, geo1, deep with
sela preferred; they share edfm, sela and geo1.

The comparison is held to R (4.2.2, afex 1.2.1): ``data/conditions40/ref.R`` computes
``afex::aov_ez(between = "condition", within = "method")`` per statement and
``wilcox.test(a, b)`` per shared method; its output on the export is pinned in
``r_values.json`` (pilot left out) and ``r_values_with_pilot.json``
(``Rscript ref.R DIR false|true``), and the script runs live where Rscript with
afex is installed.
"""
from __future__ import annotations

import functools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.conditions import mann_whitney, mixed_anova
from analysis.data import load
from analysis.pipeline import run_analysis
from analysis.preference import PreferenceModel
from analysis.synthetic import datapackage, simulate_condition_tables, simulated_design
from caristudy_common.errors import BadInput
from caristudy_common.contract import (LIKERT_COLUMNS, PARTICIPANTS_COLUMNS,
                                       RANKINGS_COLUMNS)
from tests.analysis.conftest import run_cli, run_process

DATA = Path(__file__).parent / "data" / "conditions40"
SEED = 33
STATEMENTS = ["identity", "like"]
CONDITIONS = {"shaded": ["edfm", "sela", "geo1", "geo2"],
              "sketch": ["edfm", "sela", "geo1", "deep"]}
PREFERRED = {"shaded": "edfm", "sketch": "sela"}
ALL_METHODS = ["edfm", "sela", "geo1", "geo2", "deep"]
SHARED = ["edfm", "sela", "geo1"]
FILES = ("rankings.csv", "likert.csv", "participants.csv", "datapackage.json")
# Agreement with R: measured 8.0e-15 at worst (pilot left out) and 4.4e-15 (pilot
# included, groups of 21 and 20) over every value of r_values*.json.
R_TOL = 1e-6
#: stats.json's contract keys (DESIGN.md), which each condition's analysis has too.
CONTRACT_KEYS = ("n_participants", "methods", "average_rank", "by_identity", "top_k",
                 "per_participant", "per_participant_top1", "replication", "likert")


def conditions40_tables() -> dict:
    models = {name: (PreferenceModel.planted(PREFERRED[name], 1.6, methods=methods,
                                             statements=STATEMENTS), methods)
              for name, methods in CONDITIONS.items()}
    return simulate_condition_tables(models, participants=40, seed=SEED,
                                     statements=STATEMENTS, pilots=1)


def write_conditions40(folder) -> Path:
    """The export as ``caristudy export`` writes a two-condition study (the contract's
    columns, then ``study_version``, ``condition``; participants.csv then ``pilot``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tables = conditions40_tables()
    for key in ("rankings", "likert", "participants"):
        tables[key].to_csv(folder / f"{key}.csv", index=False)
    design = simulated_design(ALL_METHODS, STATEMENTS)
    doc = datapackage(tables, design)
    doc["versions"] = [{"version": 1, "digest": "0" * 64, "design": design,
                        "created_at": "2025-03-03T09:00:00Z"}]
    doc["conditions"] = [{"name": name, "methods": methods}
                         for name, methods in CONDITIONS.items()]
    (folder / "datapackage.json").write_text(json.dumps(doc, indent=1) + "\n",
                                             encoding="utf-8")
    return folder


def stats_of(folder, *args) -> dict:
    out = Path(str(folder) + "_out")
    res = run_cli("analyze", "--data", folder, "--out", out, "--no-figures", *args)
    assert res.returncode == 0, res.stderr
    return json.loads((out / "stats.json").read_text())


@pytest.fixture(scope="module")
def stats40(tmp_path_factory):
    folder = tmp_path_factory.mktemp("c40") / "conditions40"
    shutil.copytree(DATA, folder)
    return stats_of(folder)


def compare_with_r(stats: dict, r: dict) -> float:
    """The largest difference between the comparison in ``stats`` and R's values."""
    comp = stats["conditions"]["comparison"]
    assert stats["conditions"]["names"] == r["conditions"]
    assert comp["methods"] == r["shared"] == SHARED
    assert sorted(comp["likert"]) == sorted(r["likert"]) == sorted(STATEMENTS)
    worst = 0.0
    for s, rows in r["likert"].items():
        ours = {row["Source"]: row for row in comp["likert"][s]}
        assert list(ours) == ["condition", "method", "Interaction"]
        for source, values in rows.items():
            for key, theirs in values.items():
                if theirs is None:  # no epsilon for the between-subjects row
                    assert ours[source][key] is None, (s, source, key)
                    continue
                worst = max(worst, abs(ours[source][key] - theirs))
                assert ours[source][key] == pytest.approx(theirs, abs=R_TOL), (s, source, key)
    for m, values in r["rankings"].items():
        for key, theirs in values.items():
            worst = max(worst, abs(comp["rankings"][m][key] - theirs))
            assert comp["rankings"][m][key] == pytest.approx(theirs, abs=R_TOL), (m, key)
    return worst


# --------------------------------------------------------------------------- the data

def test_the_export_is_reproducible(tmp_path):
    again = write_conditions40(tmp_path / "again")
    for name in FILES:
        assert (again / name).read_bytes() == (DATA / name).read_bytes(), name


def test_the_export_is_balanced_and_every_csv_carries_condition_and_version():
    for name, named in (("rankings.csv", RANKINGS_COLUMNS), ("likert.csv", LIKERT_COLUMNS),
                        ("participants.csv", PARTICIPANTS_COLUMNS)):
        df = pd.read_csv(DATA / name, dtype={"participant": str})
        assert list(df.columns[:len(named) + 2]) == [*named, "study_version", "condition"]
        assert set(df["condition"]) == set(CONDITIONS) and set(df["study_version"]) == {1}
    pp = pd.read_csv(DATA / "participants.csv", dtype={"pilot": str})
    counts = pp[pp["pilot"] == "false"]["condition"].value_counts()
    assert counts.to_dict() == {"shaded": 20, "sketch": 20}
    assert pp[pp["pilot"] == "true"]["condition"].tolist() == ["shaded"]


# --------------------------------------------------------------------------- against R

@pytest.mark.parametrize("pinned, args", [("r_values.json", ()),
                                          ("r_values_with_pilot.json", ("--include-pilot",))])
def test_the_comparison_equals_r_pinned(tmp_path, pinned, args):
    folder = tmp_path / "conditions40"
    shutil.copytree(DATA, folder)
    stats = stats_of(folder, *args)
    assert compare_with_r(stats, json.loads((DATA / pinned).read_text())) < R_TOL


@functools.lru_cache(maxsize=1)
def _r_with_afex() -> str | None:
    """Why R cannot be run here, or None when Rscript with afex and jsonlite is there."""
    if shutil.which("Rscript") is None:
        return "Rscript is not installed (Debian: r-base-core r-cran-afex)"
    probe = subprocess.run(["Rscript", "-e", "library(afex); library(jsonlite)"],
                           capture_output=True, text=True, timeout=120)
    return None if probe.returncode == 0 else "R has no afex or jsonlite (r-cran-afex)"


@pytest.mark.skipif(_r_with_afex() is not None, reason=str(_r_with_afex()))
@pytest.mark.parametrize("pilot", ["false", "true"])
def test_the_comparison_equals_r_live(tmp_path, pilot):
    res = subprocess.run(["Rscript", str(DATA / "ref.R"), str(DATA), pilot],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    live = json.loads(res.stdout)
    folder = tmp_path / "conditions40"
    shutil.copytree(DATA, folder)
    stats = stats_of(folder, *(["--include-pilot"] if pilot == "true" else []))
    assert compare_with_r(stats, live) < R_TOL
    pinned = "r_values_with_pilot.json" if pilot == "true" else "r_values.json"
    assert compare_with_r(stats, json.loads((DATA / pinned).read_text())) < R_TOL


def test_mixed_anova_equals_pingouin_for_equal_groups():
    """For equal group sizes Type III equals pingouin.mixed_anova's sums of squares."""
    pg = pytest.importorskip("pingouin")
    data = load(data_dir=DATA)  # pilot left out: 20 and 20
    rows = []
    for name, d in data.by_condition.items():
        lk = d.likert[(d.likert["statement"] == "like") & d.likert["method"].isin(SHARED)]
        rows.append(lk.assign(condition=name))
    lk = pd.concat(rows, ignore_index=True).astype({"score": float})
    ours = mixed_anova(lk, dv="score", within="method", between="condition",
                       subject="participant").set_index("Source")
    theirs = pg.mixed_anova(lk, dv="score", within="method", between="condition",
                            subject="participant", correction=False).set_index("Source")
    assert list(ours.index) == list(theirs.index) == ["condition", "method", "Interaction"]
    for ours_key, their_key in (("SS", "SS"), ("df1", "DF1"), ("df2", "DF2"), ("F", "F"),
                                ("p", "p_unc"), ("np2", "np2")):
        # measured: equal to 1e-15
        np.testing.assert_allclose(ours[ours_key].to_numpy(dtype=float),
                                   theirs[their_key].to_numpy(dtype=float), rtol=1e-9,
                                   err_msg=ours_key)


@pytest.mark.parametrize("a, b, U, p, exact", [
    # R: wilcox.test(c(1.2,3.4,2.2,5.1,0.3), c(4.4,6.1,2.9,7.7,5.5,3.3))  (exact)
    ([1.2, 3.4, 2.2, 5.1, 0.3], [4.4, 6.1, 2.9, 7.7, 5.5, 3.3], 5.0, 0.0822510822510823, True),
    # R: wilcox.test(c(1,2,2,3,4), c(2,3,5,5,6,7))  (ties: normal approximation, corrected)
    ([1, 2, 2, 3, 4], [2, 3, 5, 5, 6, 7], 4.5, 0.0641466187344044, False),
])
def test_mann_whitney_equals_r(a, b, U, p, exact):
    res = mann_whitney(a, b)
    assert res["U"] == U and res["exact"] is exact
    assert res["p"] == pytest.approx(p, abs=1e-12)  # measured: equal to 1e-16


def test_mann_whitney_of_large_samples_is_the_normal_approximation():
    # R: set.seed(1); a <- round(rnorm(55), 3); b <- round(rnorm(52) + 0.4, 3);
    # wilcox.test(a, b): W = 1133.5, p-value = 0.0650417431119789
    a = [-0.626, 0.184, -0.836, 1.595, 0.33, -0.82, 0.487, 0.738, 0.576, -0.305, 1.512, 0.39,
         -0.621, -2.215, 1.125, -0.045, -0.016, 0.944, 0.821, 0.594, 0.919, 0.782, 0.075,
         -1.989, 0.62, -0.056, -0.156, -1.471, -0.478, 0.418, 1.359, -0.103, 0.388, -0.054,
         -1.377, -0.415, -0.394, -0.059, 1.1, 0.763, -0.165, -0.253, 0.697, 0.557, -0.689,
         -0.707, 0.365, 0.769, -0.112, 0.881, 0.398, -0.612, 0.341, -1.129, 1.433]
    b = [2.38, 0.033, -0.644, 0.97, 0.265, 2.802, 0.361, 1.09, 0.428, -0.343, 0.589, -1.405,
         1.866, 0.553, 2.573, 0.876, -0.31, 1.011, -0.534, -0.854, 0.691, -0.043, 0.401,
         0.474, -0.19, -0.169, 0.265, 1.578, -1.124, 0.994, 0.733, 1.463, 0.096, 0.77, 0.667,
         -0.143, 1.608, 1.56, 1.1, 1.987, 0.958, -0.877, -0.173, -0.825, -0.073, -0.22,
         0.442, -0.511, 0.558, -0.255, 2.167, 1.117]
    res = mann_whitney(a, b)
    assert res["U"] == 1133.5 and not res["exact"]
    assert res["p"] == pytest.approx(0.0650417431119789, abs=1e-12)


# --------------------------------------------------------------------------- stats.json

def test_each_condition_is_analysed_with_the_top_level_keys(stats40):
    c = stats40["conditions"]
    assert c["names"] == ["shaded", "sketch"] and c["n"] == {"shaded": 20, "sketch": 20}
    for name, methods in CONDITIONS.items():
        s = c["by_condition"][name]
        assert all(key in s for key in CONTRACT_KEYS), name
        assert s["n_participants"] == 20 and s["methods"] == methods
        assert list(s["likert"]) == STATEMENTS
        assert "conditions" not in s
    assert set(c["comparison"]) >= {"likert", "rankings"}
    assert list(c["comparison"]["rankings"]) == SHARED


def test_the_top_level_pools_the_conditions_on_their_shared_methods(stats40):
    assert stats40["n_participants"] == 40 and stats40["methods"] == SHARED
    assert all(key in stats40 for key in CONTRACT_KEYS)
    assert stats40["pilots"] == {"n": 1, "included": False}
    assert stats40["versions"] == {"present": [1], "analysed": [1]}
    assert any("1 pilot participant(s) left out" in n for n in stats40["notes"])
    assert any("different sets of methods" in n for n in stats40["notes"])


def test_the_pooled_ranks_are_the_order_among_the_shared_methods():
    data = load(data_dir=DATA)
    raw = pd.read_csv(DATA / "rankings.csv", dtype={"participant": str})
    one = raw[(raw["participant"] == "P00002") & (raw["trial"] == 1)]
    kept = one[one["method"].isin(SHARED)].sort_values("rank")["method"].tolist()
    pooled = data.rankings[(data.rankings["participant"] == "P00002")
                           & (data.rankings["trial"] == 1)].set_index("method")["rank"]
    assert {m: int(pooled[m]) for m in kept} == {m: i + 1 for i, m in enumerate(kept)}
    assert one["method"].nunique() == 4 and len(pooled) == 3


def test_one_condition_gives_the_analysis_without_conditions(tmp_path):
    """A condition column with one value: no comparison, the same numbers as without it."""
    folder = tmp_path / "one"
    shutil.copytree(DATA, folder)
    (folder / "datapackage.json").unlink()
    for name in ("rankings.csv", "likert.csv", "participants.csv"):
        df = pd.read_csv(folder / name, dtype=str, keep_default_na=False)
        df = df[df["participant"].isin(
            pd.read_csv(DATA / "participants.csv", dtype=str).query(
                "condition == 'shaded'")["participant"])]
        df.to_csv(folder / name, index=False)
        df.drop(columns=["condition"]).to_csv(tmp_path / name, index=False)
    with_column = stats_of(folder, "--include-pilot")
    without = stats_of(tmp_path, "--include-pilot")
    assert "conditions" not in with_column and with_column["n_participants"] == 21
    for stats in (with_column, without):
        stats["design"].pop("where")  # the folder's name
    assert with_column == without


def test_the_cli_and_the_report_state_the_comparison(tmp_path):
    folder = tmp_path / "conditions40"
    shutil.copytree(DATA, folder)
    res = run_process("analyze", "--data", folder, "--out", tmp_path / "out", "--no-figures")
    assert res.returncode == 0, res.stderr
    assert "2 conditions (shaded 20, sketch 20) compared on 3 shared method(s)" in res.stdout
    html = (tmp_path / "out" / "report.html").read_text()
    assert "<h2>Conditions</h2>" in html
    assert "A mixed ANOVA (condition between, method within participants): condition F(1, 38)" \
        in html
    assert "Mann-Whitney tests of the participants' average rank" in html
    tables = tmp_path / "out" / "tables"
    anova = pd.read_csv(tables / "conditions_likert_anova.csv")
    assert len(anova) == 6 and set(anova["Source"]) == {"condition", "method", "Interaction"}
    assert pd.read_csv(tables / "conditions_rankings.csv")["method"].tolist() == SHARED


def test_a_participant_without_a_condition_is_an_error(tmp_path):
    folder = tmp_path / "bad"
    shutil.copytree(DATA, folder)
    pp = pd.read_csv(folder / "participants.csv", dtype=str, keep_default_na=False)
    pp.loc[3, "condition"] = ""
    pp.to_csv(folder / "participants.csv", index=False)
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "out", "--no-figures")
    assert res.returncode == 2
    assert "participants.csv line 5: condition is empty" in res.stderr


def test_conditions_sharing_one_method_are_analysed_one_at_a_time(tmp_path):
    models = {"a": (None, ["edfm", "sela"]), "b": (None, ["edfm", "geo1"])}
    tables = simulate_condition_tables(models, participants=6, seed=1, statements=[])
    with pytest.raises(BadInput, match="share 1 method.*one condition at a time with "
                                       "--condition NAME"):
        load(tables=tables)
    data = load(tables=tables, condition="b")
    assert data.methods == ("edfm", "geo1") and data.participants["condition"].eq("b").all()
    assert not data.by_condition


def test_one_condition_is_analysed_on_its_own_with_its_methods(tmp_path):
    folder = tmp_path / "conditions40"
    shutil.copytree(DATA, folder)
    stats = stats_of(folder, "--condition", "sketch")
    assert stats["condition"] == "sketch" and "conditions" not in stats
    assert stats["n_participants"] == 20 and stats["methods"] == CONDITIONS["sketch"]
    whole = stats_of(tmp_path / "conditions40")
    assert stats["average_rank"] == whole["conditions"]["by_condition"]["sketch"]["average_rank"]
    res = run_cli("analyze", "--data", folder, "--out", tmp_path / "x", "--condition", "flat")
    assert res.returncode == 2
    assert "--condition flat: not in" in res.stderr and "(conditions: shaded, sketch)" in res.stderr


if __name__ == "__main__":
    write_conditions40(sys.argv[1])
