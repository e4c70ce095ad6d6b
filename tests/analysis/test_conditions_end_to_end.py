"""A study's life end to end (issue 33), through the real commands: `caristudy serve`
(a live server), `caristudy simulate --url`-style participants (caristudy.simulator),
`caristudy export`, `caristudy analyze` on the export and on the database.

* two between-subject conditions with 40 simulated participants: balanced, each
  condition analysed, the conditions compared, equal to R (afex, wilcox.test) where
  Rscript with afex is installed;
* a changed design served as a new version: each version analysed on its own, the two
  not pooled.
"""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pandas as pd
import pytest

from caristudy.simulator import run
from tests.analysis.conftest import run_cli
from tests.analysis.test_conditions import _r_with_afex
from tests.study_app.conftest import write_study
from tests.study_app.live import LiveServer
from tests.study_app.stimuli_factory import build_set

DATA_R = Path(__file__).parent / "data" / "conditions40" / "ref.R"


@pytest.fixture(scope="module")
def stimuli(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("stimuli"))


def _stats(res, out):
    assert res.returncode == 0, res.stderr
    return json.loads((out / "stats.json").read_text())


def _same(a: dict, b: dict):
    """stats.json of the export and of the database: the same but for where they came from."""
    for s in (a, b):
        s.get("design", {}).pop("where", None)
        for c in s.get("conditions", {}).get("by_condition", {}).values():
            c.get("design", {}).pop("where", None)
    assert a == b


def test_two_conditions_served_simulated_exported_and_analysed(tmp_path, stimuli):
    """One live run of a two-condition study (40 participants, two app workers) serves
    the export checks (balance, each row's condition) and the analysis checks."""
    db = tmp_path / "study.db"
    study = write_study(tmp_path, stimuli, attention=False, extra="trials = 6\npractice = false")
    study.write_text(study.read_text() + '[[conditions]]\nname = "shaded"\n'
                     'methods = ["edfm", "sela", "geo1", "geo2", "deep"]\n'
                     '[[conditions]]\nname = "sketch"\nmethods = ["edfm", "geo2", "deep"]\n')
    server = LiveServer(study, db, workers=2).start()
    try:
        summary = run(server.url + "/s/pilot/", participants=40, concurrency=8, seed=5)
    finally:
        server.stop()
    assert summary["errors"] == [] and summary["completed"] == 40
    export = tmp_path / "export"
    assert run_cli("export", "--db", db, "--out", export).returncode == 0
    # the export: balanced conditions, each row carrying its participant's condition
    people = pd.read_csv(export / "participants.csv")
    counts = people["condition"].value_counts().to_dict()
    assert counts == {"shaded": 20, "sketch": 20}  # balanced within one participant: here 0
    for name in ("rankings", "likert"):
        table = pd.read_csv(export / f"{name}.csv")
        assert table["condition"].notna().all() and set(table["condition"]) == set(counts)
        merged = table.merge(people[["participant", "condition"]], on="participant")
        assert (merged["condition_x"] == merged["condition_y"]).all()
    ranks = pd.read_csv(export / "rankings.csv")
    assert ranks.groupby("condition")["method"].nunique().to_dict() == {"shaded": 5, "sketch": 3}

    from_csv = _stats(run_cli("analyze", "--data", export, "--out", tmp_path / "a",
                              "--no-figures"), tmp_path / "a")
    c = from_csv["conditions"]
    assert c["n"] == {"shaded": 20, "sketch": 20}
    assert c["methods"] == {"shaded": ["edfm", "sela", "geo1", "geo2", "deep"],
                            "sketch": ["edfm", "geo2", "deep"]}
    assert from_csv["n_participants"] == 40 and from_csv["methods"] == ["edfm", "geo2", "deep"]
    assert c["comparison"]["methods"] == ["edfm", "geo2", "deep"]
    assert list(c["comparison"]["rankings"]) == ["edfm", "geo2", "deep"]
    assert list(c["comparison"]["likert"]) == ["identity", "expected", "like"]
    assert from_csv["versions"] == {"present": [1], "analysed": [1]}
    assert from_csv["pilots"] == {"n": 0, "included": False}

    from_db = _stats(run_cli("analyze", "--db", db, "--out", tmp_path / "b", "--no-figures"),
                     tmp_path / "b")
    _same(from_csv, from_db)

    if _r_with_afex() is None:
        res = subprocess.run(["Rscript", str(DATA_R), str(export), "false"],
                             capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr
        r = json.loads(res.stdout)
        r_shared = r["shared"]
        assert sorted(r_shared) == sorted(c["comparison"]["methods"])
        comp = c["comparison"]
        for s, rows in r["likert"].items():
            ours = {row["Source"]: row for row in comp["likert"][s]}
            for source, values in rows.items():
                for key, theirs in values.items():
                    if theirs is not None:
                        assert ours[source][key] == pytest.approx(theirs, abs=1e-6)
        for m, values in r["rankings"].items():
            for key, theirs in values.items():
                assert comp["rankings"][m][key] == pytest.approx(theirs, abs=1e-6)


def test_a_new_version_is_analysed_on_its_own(tmp_path, stimuli):
    db = tmp_path / "study.db"
    first = write_study(tmp_path, stimuli, attention=False, extra="trials = 4")
    server = LiveServer(first, db, workers=1).start()
    try:
        assert run(server.url + "/s/pilot/", participants=3, seed=1)["completed"] == 3
    finally:
        server.stop()
    (tmp_path / "v2").mkdir()
    changed = write_study(tmp_path / "v2", stimuli, attention=False,
                          extra='trials = 3\nmethods = ["edfm", "geo2", "deep"]')
    server = LiveServer(changed, db, workers=1, args=("--new-version",)).start()
    try:
        assert run(server.url + "/s/pilot/", participants=4, seed=2)["completed"] == 4
    finally:
        server.stop()
    export = tmp_path / "export"
    assert run_cli("export", "--db", db, "--out", export).returncode == 0
    for source in (("--data", export), ("--db", db)):
        latest = _stats(run_cli("analyze", *source, "--out", tmp_path / "l", "--no-figures"),
                        tmp_path / "l")
        assert latest["n_participants"] == 4 and latest["methods"] == ["edfm", "geo2", "deep"]
        assert latest["exclusions"]["n_excluded"] == 0 and latest["partial_trials"] == 0
        assert latest["versions"] == {"present": [1, 2], "analysed": [2]}
        older = _stats(run_cli("analyze", *source, "--out", tmp_path / "o", "--no-figures",
                               "--version", "1"), tmp_path / "o")
        assert older["n_participants"] == 3 and len(older["methods"]) == 5
        res = run_cli("analyze", *source, "--out", tmp_path / "p", "--version", "all")
        assert res.returncode == 2
        assert "versions 1 and 2 cannot be pooled" in res.stderr and "methods" in res.stderr
