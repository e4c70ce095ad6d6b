"""A study's life through the commands (issue 33): `caristudy serve` refuses a
changed design on the same database (exit 2, naming what changed) unless
--new-version; `caristudy simulate --url` against a capped study turns the
late arrivals away without losing anything; `caristudy export
--include-pilot`."""
from __future__ import annotations

import json
import sqlite3

import pandas as pd
import pytest

from caristudy.simulator import run
from study_app import load_tables
from tests.helpers import run_cli
from tests.study_app.conftest import write_study
from tests.study_app.live import LiveServer
from tests.study_app.stimuli_factory import build_set


@pytest.fixture(scope="module")
def stimuli(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("stimuli"))


def test_a_restart_with_a_changed_design_exits_2_naming_what_changed(tmp_path, stimuli):
    db = tmp_path / "study.db"
    first = write_study(tmp_path, stimuli, attention=False)
    server = LiveServer(first, db, workers=1).start()
    try:
        assert run(server.url + "/s/pilot/", participants=2, seed=1)["completed"] == 2
    finally:
        server.stop()
    (tmp_path / "v2").mkdir()
    changed = write_study(tmp_path / "v2", stimuli, attention=False,
                          extra='trials = 4\nmethods = ["edfm", "geo2", "deep"]')
    r = run_cli("serve", "--study", changed, "--db", db, "--port", "9", "--insecure-cookies",
                timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "changed: methods, trials" in lines[0], r.stderr
    assert "--new-version" in lines[0]
    server = LiveServer(changed, db, workers=1, args=("--new-version",)).start()
    try:
        assert run(server.url + "/s/pilot/", participants=3, seed=2)["completed"] == 3
    finally:
        server.stop()
    out = tmp_path / "out"
    r = run_cli("export", "--db", db, "--out", out)
    assert r.returncode == 0, r.stderr
    people = pd.read_csv(out / "participants.csv")
    assert sorted(people["study_version"]) == [1, 1, 2, 2, 2]
    ranks = pd.read_csv(out / "rankings.csv")
    assert set(ranks[ranks.study_version == 2]["method"]) == {"edfm", "geo2", "deep"}
    package = json.loads((out / "datapackage.json").read_text())
    assert [v["version"] for v in package["versions"]] == [1, 2]


def test_a_capped_study_completes_exactly_its_places_and_loses_nothing(tmp_path, stimuli):
    db = tmp_path / "study.db"
    study = write_study(tmp_path, stimuli, attention=False, extra=(
        "trials = 3\npractice = false\nmax_participants = 10\nsession_timeout_min = 60\n"
        'full_redirect_url = "https://app.prolific.com/submissions/complete?cc=FULL"'))
    server = LiveServer(study, db, workers=2).start()
    try:
        summary = run(server.url + "/s/pilot/", participants=25, concurrency=25, seed=4)
    finally:
        server.stop()
    assert summary["errors"] == []
    assert summary["completed"] == 10 and summary["full"] == 15
    con = sqlite3.connect(db)
    try:
        statuses = [r[0] for r in con.execute("select status from participants")]
        stored = con.execute("select p.public_id, a.trial_id, a.submission_id from answers a "
                             "join participants p on p.id = a.participant_id").fetchall()
    finally:
        con.close()
    assert statuses == ["completed"] * 10  # the 15 turned away left no row
    assert sorted(stored) == sorted(summary["acknowledged"])  # every acknowledged answer, once


def test_export_include_pilot_and_conditions_through_the_command(tmp_path, stimuli):
    from study_app import create_app
    from study_app.app import close_app
    from tests.study_app.helpers import Participant

    db = tmp_path / "study.db"
    study = write_study(tmp_path, stimuli, attention=False, extra="trials = 3")
    study.write_text(study.read_text() + '[[conditions]]\nname = "a"\nmethods = ["edfm", "sela"]\n'
                     '[[conditions]]\nname = "b"\nmethods = ["geo1", "geo2", "deep"]\n')
    app = create_app({"DATABASE_URL": str(db), "STUDIES": [study], "TESTING": True,
                      "SESSION_COOKIE_SECURE": False})
    try:
        for _ in range(4):
            Participant(app.test_client()).complete()
        from study_app.db import write_transaction
        from sqlalchemy import text
        with write_transaction(app.extensions["caristudy"].db) as conn:  # one pilot walk
            conn.execute(text("update participants set pilot = 1 where seq = 0"))
    finally:
        close_app(app)
    out, with_pilot = tmp_path / "out", tmp_path / "with-pilot"
    assert run_cli("export", "--db", db, "--out", out).returncode == 0
    assert run_cli("export", "--db", db, "--out", with_pilot, "--include-pilot").returncode == 0
    people = pd.read_csv(out / "participants.csv", dtype=str)
    assert len(people) == 3 and set(people["pilot"]) == {"false"}
    everyone = pd.read_csv(with_pilot / "participants.csv", dtype=str)
    assert sorted(everyone["pilot"]) == ["false", "false", "false", "true"]
    for name in ("rankings", "likert", "participants"):
        header = (out / f"{name}.csv").read_text().splitlines()[0].split(",")
        assert header[header.index("study_version") + 1] == "condition", name
    assert sorted(everyone["condition"]) == ["a", "a", "b", "b"]
    tables = load_tables(str(db), include_pilot=True)
    assert set(tables["rankings"].groupby("condition")["method"].nunique()) == {2, 3}
