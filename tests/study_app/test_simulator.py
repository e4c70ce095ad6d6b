"""The simulator against a live Granian server: every acknowledged answer is
in the database exactly once."""
from __future__ import annotations

import sqlite3

import pytest

from analysis.preference import PreferenceModel
from caristudy.errors import BadInput
from study_app import load_tables
from study_app.simulator import run

from .live import LiveServer


@pytest.fixture
def live(study_file, db_path):
    server = LiveServer(study_file, db_path, workers=2).start()
    yield server
    server.stop()


def stored(db_path):
    con = sqlite3.connect(db_path)
    rows = con.execute("select p.public_id, a.trial_id, a.submission_id from answers a "
                       "join participants p on p.id = a.participant_id").fetchall()
    con.close()
    return rows


def test_simulated_participants_are_stored_exactly_once(live, db_path, stimulus_dir):
    model = PreferenceModel.planted("geo2", strength=4.0)
    summary = run(live.url + "/s/pilot/", participants=8, concurrency=4, seed=3, model=model,
                  stimuli=stimulus_dir)
    assert summary["errors"] == []
    assert summary["completed"] == 8 and len(summary["codes"]) == 8
    assert summary["answers_acknowledged"] == 8 * 19
    rows = stored(db_path)
    assert sorted(rows) == sorted(summary["acknowledged"])  # each exactly once, nothing else
    assert len(set(r[2] for r in rows)) == len(rows)
    tables = load_tables(str(db_path))
    ranks = tables["rankings"].groupby("method")["rank"].mean()
    assert ranks.idxmin() == "geo2"  # the planted preference comes through
    assert summary["latency_ms"]["p99"] > 0


def test_base_url_and_bad_arguments(live, db_path):
    summary = run(live.url, participants=1, seed=1)
    assert summary["completed"] == 1
    with pytest.raises(BadInput, match="needs stimuli"):
        run(live.url, participants=1, model=PreferenceModel.planted("edfm"))
    with pytest.raises(BadInput, match="must be http"):
        run("ftp://x", participants=1)
