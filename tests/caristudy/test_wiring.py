"""`caristudy analyze --db`: a real SQLite study database filled through the study app.

Participants go through the study app's HTTP API (Flask test client) and
their answers land in a real SQLite file; `analyze --db` must give the same
statistics as exporting that database to CSV and analysing the folder.
"""
import json

import numpy as np
import pytest

from tests.analysis.conftest import run_cli

from study_app import create_app
from study_app.export import export
from tests.study_app.conftest import write_study
from tests.study_app.helpers import Participant
from tests.study_app.stimuli_factory import build_set


def _fill(root, flagged=()):
    """A study database of 5 completed participants (and one who stopped), answered
    through the study app's API, on a stimulus set with ``flagged`` (identity, method) cells."""
    stimuli = build_set(root / "stimuli", flagged=list(flagged))
    study = write_study(root, stimuli, attention=False)
    db = root / "study.db"
    app = create_app({"DATABASE_URL": str(db), "STUDIES": [study], "TESTING": True,
                      "SECRET_KEY": "test"})
    client = app.test_client()
    rng = np.random.default_rng(0)
    for _ in range(5):
        Participant(client).complete(ranker=lambda t: [int(v) for v in rng.permutation(len(t["items"])) + 1],
                                     scorer=lambda t: {s["id"]: int(rng.integers(1, 6))
                                                       for s in t["statements"]})
    Participant(client)  # one who consented and stopped: not completed
    app.extensions["caristudy"].close()
    return db


@pytest.fixture(scope="module")
def study_db(tmp_path_factory):
    return _fill(tmp_path_factory.mktemp("db"))


def test_a_study_with_a_flagged_image_left_out_is_analysed(tmp_path):
    """flagged = "omit" (the default): that identity's trials rank 4 methods; the
    analysis sets them aside and says so."""
    db = _fill(tmp_path / "flagged", flagged=[("id03", "sela")])
    res = run_cli("analyze", "--db", db, "--out", tmp_path / "report", "--no-figures")
    assert res.returncode == 0, res.stderr
    stats = json.loads((tmp_path / "report" / "stats.json").read_text())
    assert stats["n_participants"] == 5 and stats["partial_trials"] == 5
    assert "id03" not in stats["by_identity"] and len(stats["by_identity"]) == 11


def test_analyze_db_equals_analyze_of_the_export(study_db, tmp_path):
    res = run_cli("analyze", "--db", study_db, "--out", tmp_path / "from_db", "--no-figures")
    assert res.returncode == 0, res.stderr
    from_db = json.loads((tmp_path / "from_db" / "stats.json").read_text())
    assert from_db["n_participants"] == 5  # only the completed ones

    export(str(study_db), tmp_path / "csv")
    res = run_cli("analyze", "--data", tmp_path / "csv", "--out", tmp_path / "from_csv",
                  "--no-figures")
    assert res.returncode == 0, res.stderr
    from_csv = json.loads((tmp_path / "from_csv" / "stats.json").read_text())
    for key in ("n_participants", "methods", "average_rank", "by_identity", "top_k",
                "per_participant", "likert"):
        assert from_db[key] == from_csv[key], key
    assert len(from_db["by_identity"]) == 12


def test_missing_database_is_bad_input(tmp_path):
    res = run_cli("analyze", "--db", tmp_path / "none.db", "--out", tmp_path / "o")
    assert res.returncode == 2 and "does not exist" in res.stderr


def test_simulate_url_through_a_live_server_then_analyze_db(tmp_path):
    """`caristudy simulate --url` against a real server, then `analyze --db` on its database."""
    import threading

    from werkzeug.serving import make_server

    stimuli = build_set(tmp_path / "stimuli")
    study = write_study(tmp_path, stimuli, attention=False)
    db = tmp_path / "live.db"
    app = create_app({"DATABASE_URL": str(db), "STUDIES": [study], "SECRET_KEY": "test"})
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/s/pilot/"
        res = run_cli("simulate", "--url", url, "--participants", 4, "--concurrency", 2,
                      "--seed", 3, "--prefer", "sela", "--strength", 4, "--stimuli", stimuli)
        assert res.returncode == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["completed"] == 4
    finally:
        server.shutdown()
        thread.join(5)
        app.extensions["caristudy"].engine.dispose()
    res = run_cli("analyze", "--db", db, "--out", tmp_path / "out", "--no-figures")
    assert res.returncode == 0, res.stderr
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["n_participants"] == 4
    means = stats["average_rank"]["mean"]
    assert min(means, key=means.get) == "sela"  # worth 4 against 1: clear even with 4 people
