"""Caps and conditions on PostgreSQL, where concurrent enrolments are not
queued by a write lock: the count of places and the insert must still be
one step (issue 33)."""
from __future__ import annotations

import threading

import pytest

from study_app import load_tables

from .conftest import write_study
from .test_lifecycle import CONDITIONS

pytestmark = pytest.mark.postgres



def test_concurrent_arrivals_never_exceed_the_cap_and_stay_balanced(
        tmp_path, stimulus_dir, postgres_url, make_app):
    study = write_study(tmp_path, stimulus_dir, extra="max_participants = 6")
    study.write_text(study.read_text() + CONDITIONS)
    app = make_app({"DATABASE_URL": postgres_url, "STUDIES": [study],
                    "SESSION_COOKIE_SECURE": False, "ENROL_LIMIT": 0})
    replies, start = [], threading.Barrier(16)

    def arrive():
        c = app.test_client()
        start.wait()
        r = c.post("/s/pilot/api/participants", json={"consent": True, "params": {}})
        replies.append((r.status_code, r.get_json().get("full")))

    threads = [threading.Thread(target=arrive) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(replies) == [(201, None)] * 6 + [(409, True)] * 10
    people = load_tables(postgres_url, include_all=True)["participants"]
    assert len(people) == 6
    assert people["condition"].value_counts().to_dict() == {"classic": 3, "newer": 3}
