"""Study versions and pilots in the analysis (issue 33).

A study whose design changed while it ran (``caristudy serve --new-version``)
exports every row with ``study_version`` and records each version's design in
``datapackage.json``'s ``versions``; ``analyze`` analyses one version (the latest
by default, ``--version N``) and refuses to pool versions whose designs differ.
Pilot walks (participants.csv ``pilot`` true) are left out unless
``--include-pilot``.  The exports here are written in the contract's format from
simulated participants: version 1 is the paper's design (5 methods, 12
identities, 3 statements) with 10 participants, version 2 ranks 3 methods on 6
identities and asks 2 statements, with 8.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest

from analysis.preference import PreferenceModel
from analysis.synthetic import datapackage, simulate_tables, simulated_design
from caristudy_common.contract import METHODS, STATEMENTS
from tests.analysis.conftest import run_cli

V2_METHODS = ["edfm", "sela", "geo1"]
V2_STATEMENTS = ["identity", "like"]
V2_IDENTITIES = ["id01", "id02", "id03", "id04", "id05", "id06"]


def _version(n, participants, seed, first, methods=METHODS, statements=STATEMENTS,
             identities=None, pilots=()):
    kw = {} if identities is None else {"identities": identities}
    t = simulate_tables(PreferenceModel.planted(methods[0], 1.5, methods=methods,
                                                statements=statements),
                        participants=participants, seed=seed, methods=methods,
                        statements=statements, **kw)
    ids = {f"P{i:05d}": f"P{first + i - 1:05d}" for i in range(1, participants + 1)}
    out = {}
    for key, df in t.items():
        df = df.assign(participant=df["participant"].map(ids), study_version=n)
        if key == "participants":
            df["pilot"] = ["true" if i in pilots else "false" for i in range(len(df))]
        out[key] = df
    return out


def _write(folder, parts, designs=None, latest=None) -> Path:
    """CSV files of the versions ``parts``; datapackage.json when ``designs`` are given."""
    folder = Path(folder)
    folder.mkdir(parents=True)
    tables = {k: pd.concat([p[k] for p in parts], ignore_index=True) for k in parts[0]}
    for key, df in tables.items():
        df.to_csv(folder / f"{key}.csv", index=False)
    if designs is not None:
        doc = datapackage(tables, designs[-1] if latest is None else latest)
        doc["versions"] = [{"version": i + 1, "digest": f"{i + 1:064x}", "design": d,
                            "created_at": "2026-12-0%dT09:00:00Z" % (i + 1)}
                           for i, d in enumerate(designs)]
        doc["conditions"] = []
        (folder / "datapackage.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return folder


V1_DESIGN = simulated_design(METHODS, STATEMENTS)
V2_DESIGN = simulated_design(V2_METHODS, V2_STATEMENTS, trials=len(V2_IDENTITIES))


def two_versions(folder, datapackage=True, pilots=()) -> Path:
    v1 = _version(1, 10, seed=1, first=1)
    v2 = _version(2, 8, seed=2, first=11, methods=V2_METHODS, statements=V2_STATEMENTS,
                  identities=V2_IDENTITIES, pilots=pilots)
    return _write(folder, [v1, v2], [V1_DESIGN, V2_DESIGN] if datapackage else None)


def analyze(folder, *args):
    out = Path(str(folder) + "_out")
    res = run_cli("analyze", "--data", folder, "--out", out, "--no-figures", *args)
    stats = json.loads((out / "stats.json").read_text()) if res.returncode == 0 else None
    return res, stats


def _without_selection(stats):
    """stats.json less what says which version and which pilots (and where the data are)."""
    s = {k: v for k, v in stats.items() if k not in ("versions", "pilots", "notes")}
    if "design" in s:
        s["design"] = {k: v for k, v in s["design"].items() if k != "where"}
    return s


# --------------------------------------------------------------------------- versions

@pytest.mark.parametrize("datapackage", [True, False])
def test_the_latest_version_is_analysed_by_default(tmp_path, datapackage):
    """Today's code drops version 2's participants as incomplete (a note blaming flagged
    images), or refuses its methods; each version is now analysed on its own."""
    res, stats = analyze(two_versions(tmp_path / "d", datapackage=datapackage))
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 8 and stats["methods"] == V2_METHODS
    assert stats["exclusions"]["n_excluded"] == 0 and stats["partial_trials"] == 0
    assert list(stats["likert"]) == V2_STATEMENTS and len(stats["by_identity"]) == 6
    assert stats["versions"] == {"present": [1, 2], "analysed": [2]}
    assert any("study version 2 analysed; version 1 left out" in n for n in stats["notes"])
    assert not any("flagged" in n for n in stats["notes"])


def test_an_older_version_gives_the_numbers_of_its_own_export(tmp_path):
    res, stats = analyze(two_versions(tmp_path / "d"), "--version", "1")
    assert res.returncode == 0, res.stderr
    alone = _write(tmp_path / "v1", [_version(1, 10, seed=1, first=1)], [V1_DESIGN])
    _, stats_alone = analyze(alone)
    assert stats["n_participants"] == 10 and stats["methods"] == list(METHODS)
    assert "skipped" not in stats["replication"]  # version 1 is the paper's design
    assert _without_selection(stats) == _without_selection(stats_alone)


@pytest.mark.parametrize("datapackage, what", [
    (True, "their designs differ in methods (edfm, sela, geo1, geo2, deep in 1, edfm, sela, "
           "geo1 in 2); statements (identity, expected, like in 1, identity, like in 2); "
           "trials (12 in 1, 6 in 2)"),
    (False, "their answers (no recorded design) differ in methods (deep, edfm, geo1, geo2, "
            "sela in 1, edfm, geo1, sela in 2); statements (expected, identity, like in 1, "
            "identity, like in 2); trials (12 in 1, 6 in 2)")])
def test_versions_whose_designs_differ_are_not_pooled(tmp_path, datapackage, what):
    folder = two_versions(tmp_path / "d", datapackage=datapackage)
    for option in ("all", "1,2"):
        res, _ = analyze(folder, "--version", option)
        assert res.returncode == 2
        assert f"versions 1 and 2 cannot be pooled: {what}" in res.stderr, res.stderr
        assert "--version N" in res.stderr


def test_versions_differing_in_texts_only_are_pooled(tmp_path):
    v1 = _version(1, 10, seed=1, first=1)
    v2 = _version(2, 8, seed=2, first=11)
    retitled = json.loads(json.dumps(V1_DESIGN))
    retitled["statements"][0]["text"] = "They look like the person (typo fixed)"
    retitled["methods"][0]["label"] = "EDFM (ours)"
    folder = _write(tmp_path / "d", [v1, v2], [V1_DESIGN, retitled])
    res, stats = analyze(folder, "--version", "all")
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 18 and stats["versions"]["analysed"] == [1, 2]
    assert any("versions 1 and 2 differ in their texts only; pooled" in n
               for n in stats["notes"])
    res, latest = analyze(folder)
    assert latest["n_participants"] == 8


@pytest.mark.parametrize("option, message", [
    ("3", "--version 3: not in"),
    ("0", "--version must name versions 1, 2, ..."),
    ("two", "--version must be a version number"),
])
def test_a_bad_version_is_refused(tmp_path, option, message):
    res, _ = analyze(two_versions(tmp_path / "d"), "--version", option)
    assert res.returncode == 2 and message in res.stderr, res.stderr
    if option == "3":
        assert "(versions present: 1, 2)" in res.stderr


def test_an_export_without_versions_is_one_version(study_dir):
    """CSVs exported before versions existed: analysed as they are; --version N refused."""
    res, stats = analyze(study_dir)
    assert res.returncode == 0 and "versions" not in stats and "pilots" not in stats
    res, _ = analyze(study_dir, "--version", "2")
    assert res.returncode == 2 and "no study_version column" in res.stderr


def test_a_bad_version_cell_names_the_line(tmp_path):
    folder = two_versions(tmp_path / "d")
    pp = pd.read_csv(folder / "participants.csv", dtype=str)
    pp.loc[4, "study_version"] = "beta"
    pp.to_csv(folder / "participants.csv", index=False)
    res, _ = analyze(folder)
    assert res.returncode == 2
    assert "participants.csv line 6: study_version is 'beta', not a version number" in res.stderr


# --------------------------------------------------------------------------- pilots

def test_pilots_are_left_out_unless_asked_for(tmp_path):
    folder = two_versions(tmp_path / "d", pilots=(0, 3, 5))
    res, stats = analyze(folder)
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 5 and stats["pilots"] == {"n": 3, "included": False}
    assert "3 pilot participant(s) left out (--include-pilot keeps them)" in stats["notes"]
    assert "P00011" not in stats["per_participant"]["tests"]
    res, stats = analyze(folder, "--include-pilot")
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 8 and stats["pilots"] == {"n": 3, "included": True}
    assert "3 pilot participant(s) included (--include-pilot)" in stats["notes"]
    html = (Path(str(folder) + "_out") / "report.html").read_text()
    assert "Study version 2 analysed (version 1 left out" in html
    assert "3 pilot participant(s) included (--include-pilot)." in html


def test_a_bad_pilot_cell_names_the_line(tmp_path):
    folder = two_versions(tmp_path / "d")
    pp = pd.read_csv(folder / "participants.csv", dtype=str)
    pp.loc[12, "pilot"] = "maybe"
    pp.to_csv(folder / "participants.csv", index=False)
    res, _ = analyze(folder)
    assert res.returncode == 2
    assert "participants.csv line 14: pilot is 'maybe', not true or false" in res.stderr


def test_analyze_db_takes_the_version_and_pilot_options(tmp_path):
    """``--db`` reads the pilots too and leaves them out unless --include-pilot (saying how
    many); --version chooses among the database's versions."""
    import sqlite3

    from tests.caristudy.test_wiring import _fill
    db = _fill(tmp_path / "db")
    con = sqlite3.connect(db)
    try:
        with con:
            con.execute("update participants set pilot = 1 where seq = 0")
    finally:
        con.close()
    res = run_cli("analyze", "--db", db, "--out", tmp_path / "a", "--no-figures")
    assert res.returncode == 0, res.stderr
    stats = json.loads((tmp_path / "a" / "stats.json").read_text())
    assert stats["n_participants"] == 4 and stats["pilots"] == {"n": 1, "included": False}
    assert stats["versions"] == {"present": [1], "analysed": [1]}
    res = run_cli("analyze", "--db", db, "--out", tmp_path / "b", "--no-figures",
                  "--include-pilot")
    assert res.returncode == 0, res.stderr
    stats = json.loads((tmp_path / "b" / "stats.json").read_text())
    assert stats["n_participants"] == 5 and stats["pilots"] == {"n": 1, "included": True}
    res = run_cli("analyze", "--db", db, "--out", tmp_path / "c", "--no-figures",
                  "--version", "2")
    assert res.returncode == 2 and "(versions present: 1)" in res.stderr


def test_an_error_in_a_later_version_names_its_line_in_the_file(tmp_path):
    folder = two_versions(tmp_path / "d")
    rk = pd.read_csv(folder / "rankings.csv", dtype=str)
    i = int(rk.index[rk["study_version"] == "2"][4])
    rk.loc[i, "rank"] = "9"
    rk.to_csv(folder / "rankings.csv", index=False)
    res, _ = analyze(folder)
    assert res.returncode == 2
    assert f"rankings.csv line {i + 2}: rank 9 is outside 1..3" in res.stderr, res.stderr


def test_timed_out_participants_of_an_all_export_are_excluded_by_status(tmp_path):
    folder = two_versions(tmp_path / "d")
    pp = pd.read_csv(folder / "participants.csv", dtype=str, keep_default_na=False)
    pp.loc[pp["participant"] == "P00012", ["status", "completed_at"]] = ["timed_out", ""]
    pp.to_csv(folder / "participants.csv", index=False)
    res, stats = analyze(folder)
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 7
    assert stats["exclusions"]["excluded"] == [{"participant": "P00012",
                                                "reason": "status timed_out"}]
    res, stats = analyze(folder, "--keep-status", "completed", "--keep-status", "timed_out")
    assert res.returncode == 0 and stats["n_participants"] == 8


def test_a_study_showing_each_participant_some_identities_is_analysed(tmp_path):
    """`trials = 6` of 12 identities: each participant's 6 trials are complete (today's
    code took every identity as expected and excluded everyone as incomplete)."""
    t = simulate_tables(participants=12, seed=4)
    rk = t["rankings"]
    keep = (rk["trial"] <= 6)
    t["rankings"] = rk[keep]
    folder = tmp_path / "subset"
    folder.mkdir()
    for key, df in t.items():
        df.to_csv(folder / f"{key}.csv", index=False)
    res, stats = analyze(folder)
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 12 and stats["exclusions"]["n_excluded"] == 0
    assert len(stats["by_identity"]) == 12
    # one participant with 5 of the 6 trials is incomplete
    rk = t["rankings"]
    rk[~((rk["participant"] == "P00003") & (rk["trial"] == 6))].to_csv(
        folder / "rankings.csv", index=False)
    res, stats = analyze(folder)
    assert stats["exclusions"]["excluded"] == [
        {"participant": "P00003", "reason": "incomplete: 5 of 6 ranking trials, 15 of 15 "
                                            "Likert answers"}]


def test_the_issues_case_fewer_methods_and_trials_is_not_blamed_on_flagged_images(tmp_path):
    """The finding of issue 33: a restart with fewer methods and trials (same statements);
    today's analysis took every participant of version 2 as "incomplete" and blamed
    flagged images for their short trials."""
    v1 = _version(1, 10, seed=1, first=1)
    v2 = _version(2, 8, seed=2, first=11, methods=V2_METHODS, identities=V2_IDENTITIES)
    res, stats = analyze(_write(tmp_path / "d", [v1, v2]))
    assert res.returncode == 0, res.stderr
    assert stats["n_participants"] == 8 and stats["exclusions"]["n_excluded"] == 0
    assert stats["partial_trials"] == 0 and stats["methods"] == V2_METHODS
    assert not any("flagged" in n or "incomplete" in n for n in stats["notes"])


def test_an_export_without_participants_or_versions_keeps_the_recorded_design():
    """No participant and no recorded version yet (a study just started): the
    data package's design is the one analysed, no IndexError."""
    from analysis.versions import select

    empty = {"participants": pd.DataFrame({"participant": [], "study_version": []}),
             "rankings": pd.DataFrame({"participant": [], "trial": [], "identity": [],
                                       "method": [], "rank": []}),
             "likert": pd.DataFrame({"participant": [], "statement": [], "method": [],
                                     "score": []})}
    design = {"methods": list(METHODS), "statements": list(STATEMENTS)}
    tables, sel = select(empty, latest_design=design)
    assert sel.design == design and sel.analysed == [] and len(tables["participants"]) == 0
