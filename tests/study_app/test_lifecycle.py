"""A study's life on one database (issue 33): design versions, pilots, caps
and time-outs, between-subject conditions.  Each of the issue's four
findings is a test here that fails on the code before it (the study file
refused max_participants and conditions, a changed design was accepted
silently, every walk through the study was counted)."""
from __future__ import annotations

import json
import re
from datetime import datetime, timedelta

import pandas as pd
import pytest
from werkzeug.security import generate_password_hash

from caristudy_common.errors import BadInput
from study_app import load_tables
from study_app.export import export
from study_app.study import load_study

from .conftest import write_study
from .helpers import Participant, table_counts

PASSWORD = "s3cret-enough"
T0 = datetime(2026, 12, 23, 12, 0, 0)


class Clock:
    """The app's clock (the ``NOW`` setting): time moves only when a test says so."""

    def __init__(self, start=T0):
        self.t = start

    def __call__(self):
        return self.t

    def advance(self, **kw):
        self.t += timedelta(**kw)


def _app(make_app, study, db_path, **extra):
    return make_app({"DATABASE_URL": str(db_path), "STUDIES": [study], "TESTING": True,
                     "SESSION_COOKIE_SECURE": False, **extra})


def _login(client):
    page = client.get("/admin/login")
    csrf = re.search(r'name="csrf" value="([^"]+)"', page.get_data(as_text=True)).group(1)
    assert client.post("/admin/login", data={"csrf": csrf, "password": PASSWORD}).status_code == 302


# ------------------------------------------------------------- versions
def test_a_changed_design_on_the_same_database_is_refused_naming_what_changed(
        tmp_path, stimulus_dir, db_path, make_app):
    first = write_study(tmp_path, stimulus_dir)
    _app(make_app, first, db_path)
    (tmp_path / "v2").mkdir()
    changed = write_study(tmp_path / "v2", stimulus_dir,
                          extra='trials = 6\nmethods = ["edfm", "geo1", "deep"]')
    with pytest.raises(BadInput, match=r"design differs from version 1 recorded in the database "
                                       r"\(changed: methods, trials\); restart with --new-version"):
        _app(make_app, changed, db_path)


def test_texts_only_changes_stay_in_the_version(tmp_path, stimulus_dir, db_path, make_app):
    _app(make_app, write_study(tmp_path, stimulus_dir), db_path)
    (tmp_path / "b").mkdir()
    typo = write_study(tmp_path / "b", stimulus_dir, extra='debrief = "Thank you, and sorry for the typo."')
    app = _app(make_app, typo, db_path)
    assert app.extensions["caristudy"].versions == {"pilot": 1}


def test_a_new_version_keeps_both_versions_answers_apart(tmp_path, stimulus_dir, db_path,
                                                         make_app):
    app = _app(make_app, write_study(tmp_path, stimulus_dir), db_path)
    Participant(app.test_client()).complete()
    (tmp_path / "v2").mkdir()
    changed = write_study(tmp_path / "v2", stimulus_dir,
                          extra='trials = 6\nmethods = ["edfm", "geo1", "deep"]')
    app2 = _app(make_app, changed, db_path, NEW_VERSION=True)
    assert app2.extensions["caristudy"].versions == {"pilot": 2}
    Participant(app2.test_client()).complete()
    # a restart of version 2 without the flag is accepted: its design is recorded
    assert _app(make_app, changed, db_path).extensions["caristudy"].versions == {"pilot": 2}
    tables = load_tables(str(db_path))
    for name in ("rankings", "likert", "participants"):
        assert sorted(set(tables[name]["study_version"])) == [1, 2], name
    rk = tables["rankings"]
    assert set(rk[rk.study_version == 2]["method"]) == {"edfm", "geo1", "deep"}
    assert rk[rk.study_version == 1]["method"].nunique() == 5
    paths = export(str(db_path), tmp_path / "out")
    package = json.loads(paths["datapackage"].read_text())
    versions = package["versions"]
    assert [v["version"] for v in versions] == [1, 2]
    assert [len(v["design"]["methods"]) for v in versions] == [5, 3]
    assert all(len(v["digest"]) == 64 and v["created_at"].endswith("Z") for v in versions)
    assert package["design"]["trials"] == 6 and package["conditions"] == []
    header = paths["rankings"].read_text().splitlines()[0].split(",")
    assert header[:8] == ["participant", "trial", "identity", "method", "position", "rank",
                          "rt_ms", "study_version"]


# --------------------------------------------------------------- pilots
@pytest.fixture
def admin_app(study_file, db_path, make_app):
    return _app(make_app, study_file, db_path,
                ADMIN_PASSWORD_HASH=generate_password_hash(PASSWORD))


def test_an_admins_pilot_is_stored_apart_and_left_out_of_exports(admin_app, db_path, tmp_path):
    c = admin_app.test_client()
    # a participant's ?pilot=1 is ignored: no banner, counted as anybody
    assert b"pilot-banner" not in c.get("/s/pilot/?pilot=1").data
    _login(c)
    page = c.get("/s/pilot/?pilot=1")
    assert b"pilot-banner" in page.data and b'name="pilot" value="1"' in page.data
    r = c.post("/s/pilot/consent", data={"choice": "agree", "pilot": "1"})
    assert r.status_code == 302
    pilot = Participant.__new__(Participant)
    pilot.client, pilot.slug, pilot.given = c, "pilot", []
    pilot.token = r.headers["Set-Cookie"].split("caristudy_pilot=", 1)[1].split(";", 1)[0]
    pilot.complete()
    Participant(admin_app.test_client()).complete()
    tables = load_tables(str(db_path))
    assert len(tables["participants"]) == 1 and set(tables["participants"]["pilot"]) == {"false"}
    both = load_tables(str(db_path), include_pilot=True)
    assert sorted(both["participants"]["pilot"]) == ["false", "true"]
    assert both["rankings"]["participant"].nunique() == 2
    assert "<b>1</b>pilot<" in c.get("/admin/").get_data(as_text=True)
    listing = c.get("/admin/pilot/participants").get_data(as_text=True)
    assert listing.count(">pilot<") == 1


def test_a_preview_of_one_page_stores_nothing(admin_app, db_path):
    c = admin_app.test_client()
    _login(c)
    before = table_counts(db_path)
    page = c.get("/admin/pilot/preview?participant=3&page=5")
    assert page.status_code == 200
    text = page.get_data(as_text=True)
    assert "Part 1" in text and text.count("/admin/pilot/img/") >= 5
    assert c.get("/admin/pilot/preview?participant=3&page=99").status_code == 404
    assert table_counts(db_path) == before


# ------------------------------------------------------ caps, time-outs
def test_a_capped_study_turns_arrivals_away_and_a_time_out_frees_a_place(
        tmp_path, stimulus_dir, db_path, make_app):
    study = write_study(tmp_path, stimulus_dir, extra=(
        'max_participants = 2\nsession_timeout_min = 30\n'
        'full_redirect_url = "https://app.prolific.com/submissions/complete?cc=FULL"'))
    clock = Clock()
    app = _app(make_app, study, db_path, NOW=clock)
    c = app.test_client()
    done = Participant(c)
    done.complete()
    idle = Participant(app.test_client())
    before = _counts(db_path)
    r = c.post("/s/pilot/api/participants", json={"consent": True, "params": {}})
    assert r.status_code == 409 and r.get_json()["full"] is True
    assert r.get_json()["redirect_url"].endswith("cc=FULL")
    page = app.test_client().get("/s/pilot/")
    assert page.status_code == 409 and b"This study is full" in page.data
    assert b"cc=FULL" in page.data
    # nothing stored for who is turned away (the per-address rate limit counts the try)
    assert _counts(db_path) == before
    clock.advance(minutes=29)
    assert app.test_client().get("/s/pilot/").status_code == 409
    clock.advance(minutes=2)  # the idle session is now 31 minutes old
    # the export sees the time-out before any enrolment marks the row
    shown = load_tables(str(db_path), include_all=True, now=clock())["participants"]
    assert sorted(shown["status"]) == ["completed", "timed_out"]
    assert len(load_tables(str(db_path), include_all=True,
                           now=clock() - timedelta(minutes=2))["participants"]
               .query("status == 'in_progress'")) == 1
    assert idle.state()["phase"] == "timed_out"
    assert app.test_client().get("/s/pilot/").status_code == 200
    late = Participant(app.test_client())
    r = idle.post("answers", idle.answer_body(idle.first_state) if idle.first_state.get("trial")
                  else None)
    assert r.status_code in (400, 409)
    assert idle.demographics(30, None).status_code == 409
    late.complete()
    everyone = load_tables(str(db_path), include_all=True)["participants"]
    assert sorted(everyone["status"]) == ["completed", "completed", "timed_out"]
    assert len(load_tables(str(db_path))["participants"]) == 2
    assert "places left" in _admin_dashboard(make_app, study, db_path, clock)


def _counts(db_path):
    return {k: v for k, v in table_counts(db_path).items() if k != "enrolments"}


def _admin_dashboard(make_app, study, db_path, clock):
    app = _app(make_app, study, db_path, NOW=clock,
               ADMIN_PASSWORD_HASH=generate_password_hash(PASSWORD))
    c = app.test_client()
    _login(c)
    return c.get("/admin/").get_data(as_text=True)


def test_cap_keys_are_checked(tmp_path, stimulus_dir):
    for extra, words in (("max_participants = 0", r"'max_participants' must be >= 1, got 0"),
                         ("session_timeout_min = 'long'", r"'session_timeout_min' must be float"),
                         ("full_redirect_url = 'prolific'", "full_redirect_url 'prolific' must "
                                                            "start with https://"),
                         ("version = 0", r"'version' must be >= 1")):
        with pytest.raises(BadInput, match=words):
            load_study(write_study(tmp_path, stimulus_dir, extra=extra))
    study = load_study(write_study(tmp_path, stimulus_dir, extra="max_participants = 10\n"
                                                                  "session_timeout_min = 45"))
    assert (study.max_participants, study.session_timeout_min) == (10, 45.0)


# ------------------------------------------------------------ conditions
CONDITIONS = """
[[conditions]]
name = "classic"
methods = ["edfm", "sela", "geo1"]
[[conditions]]
name = "newer"
methods = ["geo1", "geo2", "deep"]
"""


def _conditions_study(tmp_path, stimulus_dir, extra=""):
    path = write_study(tmp_path, stimulus_dir, extra=extra)
    path.write_text(path.read_text() + CONDITIONS)
    return path


def test_conditions_are_assigned_balanced_and_exported(tmp_path, stimulus_dir, db_path,
                                                       make_app):
    app = _app(make_app, _conditions_study(tmp_path, stimulus_dir), db_path)
    seen = {}
    for i in range(10):
        p = Participant(app.test_client())
        st = p.complete()
        assert st["phase"] == "done"
        con = load_tables(str(db_path), include_all=True)
        seen[p.public_id] = con["participants"].set_index("participant")["condition"][p.public_id]
    counts = pd.Series(seen).value_counts()
    assert counts.to_dict() == {"classic": 5, "newer": 5}
    tables = load_tables(str(db_path))
    for name in ("rankings", "likert", "participants"):
        assert "condition" in tables[name].columns, name
        assert list(tables[name].columns).index("condition") == list(
            tables[name].columns).index("study_version") + 1
    rk = tables["rankings"]
    assert set(rk[rk.condition == "classic"]["method"]) == {"edfm", "sela", "geo1"}
    assert set(rk[rk.condition == "newer"]["method"]) == {"geo1", "geo2", "deep"}
    by_person = rk.groupby("participant")["condition"].nunique()
    assert (by_person == 1).all()
    package = json.loads(export(str(db_path), tmp_path / "out")["datapackage"].read_text())
    assert [c["name"] for c in package["conditions"]] == ["classic", "newer"]
    assert package["conditions"][1]["methods"] == ["geo1", "geo2", "deep"]


def test_assignment_is_least_filled_first_with_a_seeded_tie_break(tmp_path, stimulus_dir,
                                                                  make_app):
    firsts = []
    for run in range(2):
        db = tmp_path / f"s{run}.db"
        (tmp_path / f"r{run}").mkdir()
        app = _app(make_app, _conditions_study(tmp_path / f"r{run}", stimulus_dir), db)
        order = []
        for _ in range(6):  # nobody finishes: in-progress sessions hold places too
            Participant(app.test_client())
        con = load_tables(str(db), include_all=True)["participants"]
        order = list(con["condition"])
        firsts.append(order)
        for k in range(0, 6, 2):
            assert sorted(order[k:k + 2]) == ["classic", "newer"]
    assert firsts[0] == firsts[1]  # the same seed and state: the same assignment


def test_condition_entries_are_checked(tmp_path, stimulus_dir):
    def bad(body, words):
        path = write_study(tmp_path, stimulus_dir)
        path.write_text(path.read_text() + body)
        with pytest.raises(BadInput, match=words):
            load_study(path)

    bad('[[conditions]]\nname = "a"\n', r"needs at least 2 conditions, got 1")
    bad('[[conditions]]\nname = "a"\n[[conditions]]\nname = "a"\n', r"#2: condition name 'a' repeats")
    bad('[[conditions]]\nname = "A b"\n[[conditions]]\nname = "c"\n', r"condition name 'A b' must match")
    bad('[[conditions]]\nname = "a"\nstyle = "sketch"\n[[conditions]]\nname = "c"\n',
        r"\[\[conditions\]\] #1: unknown key\(s\) 'style'")
    bad('[[conditions]]\nname = "a"\nmethods = ["edfm", "cubism"]\n[[conditions]]\nname = "c"\n',
        r"\[\[conditions\]\] 'a': 'methods' 'cubism' have no images")
    bad('[[conditions]]\nmethods = ["edfm", "sela"]\n[[conditions]]\nname = "c"\n',
        r"#1: 'name' is required")
