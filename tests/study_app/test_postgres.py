"""Storage on a real PostgreSQL server (started by the fixture)."""
from __future__ import annotations

import threading
import uuid

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import text

from study_app import load_tables, make_engine
from study_app.models import Base
from caristudy.simulator import run

from .helpers import Participant
from .live import LiveServer

pytestmark = pytest.mark.postgres


@pytest.fixture
def pg_app(study_file, postgres_url, make_app):
    return make_app({"DATABASE_URL": postgres_url, "STUDIES": [study_file],
                     "SESSION_COOKIE_SECURE": False})


def test_schema_and_full_study(pg_app, postgres_url):
    engine = make_engine(postgres_url)
    with engine.connect() as conn:
        assert conn.execute(text("select version()")).scalar().startswith("PostgreSQL 15")
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
    c = pg_app.test_client()
    people = [Participant(c) for _ in range(2)]
    for p in people:
        assert p.complete()["phase"] == "done"
    tables = load_tables(postgres_url)
    assert len(tables["rankings"]) == 2 * 60 and len(tables["likert"]) == 2 * 15
    assert tables["participants"].status.tolist() == ["completed", "completed"]


def test_idempotency_and_refusals(pg_app, postgres_url):
    c = pg_app.test_client()
    p = Participant(c)
    p.demographics()
    st = p.state()
    body = p.answer_body(st, ranks=[5, 4, 3, 2, 1])
    assert p.post("answers", body).status_code == 201
    assert p.post("answers", body).get_json()["status"] == "duplicate"
    r = p.post("answers", dict(body, submission_id=uuid.uuid4().hex, ranks=[1, 2, 3, 4, 5]))
    assert r.status_code == 409
    # #30: the stored answer's submission id is a retry whatever the body says
    # (the values are never compared with the stored ones)
    retry = p.post("answers", dict(body, ranks=[1, 1, 2, 3, 4]))
    assert retry.status_code == 200 and retry.get_json()["status"] == "duplicate"
    engine = make_engine(postgres_url)
    with engine.connect() as conn:
        assert conn.execute(text("select count(*) from answers")).scalar() == 1
        ranks = conn.execute(text("select rank from rank_values order by position")).scalars().all()
    assert ranks == [5, 4, 3, 2, 1]


def test_ids_the_database_would_refuse_are_a_4xx_before_it(pg_app, postgres_url):
    """#20: a trailing newline passed the submission id regex (``$``), and an
    external id over 128 characters raised DataError: both were 500s."""
    c = pg_app.test_client()
    p = Participant(c)
    p.demographics()
    body = p.answer_body(p.state())
    r = p.post("answers", dict(body, submission_id=body["submission_id"] + "\n"))
    assert r.status_code == 400 and "submission_id" in r.get_json()["error"]
    for n in (101, 128, 129, 200):
        r = c.post("/s/pilot/api/participants",
                   json={"consent": True, "params": {"PROLIFIC_PID": "a" * n}})
        assert r.status_code == 400 and "PROLIFIC_PID" in r.get_json()["error"], n
    longest = Participant(c, params={"PROLIFIC_PID": "a" * 100, "workerId": "w" * 100})
    assert longest.public_id
    with make_engine(postgres_url).connect() as conn:
        assert conn.execute(text("select count(*) from answers")).scalar() == 0
        assert conn.execute(text("select count(*) from participants")).scalar() == 2


def test_concurrent_copies_of_one_answer_store_one_row(pg_app, postgres_url):
    p = Participant(pg_app.test_client())
    p.demographics()
    st = p.state()
    body = p.answer_body(st)
    codes = []

    def send():
        codes.append(pg_app.test_client().post("/s/pilot/api/answers", json=body,
                                               headers=p.headers).status_code)

    threads = [threading.Thread(target=send) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes) == [200] * 7 + [201]
    with make_engine(postgres_url).connect() as conn:
        assert conn.execute(text("select count(*) from answers")).scalar() == 1
        assert conn.execute(text("select progress from participants")).scalar() == 1


def test_live_server_on_postgres(study_file, postgres_url):
    server = LiveServer(study_file, postgres_url, workers=2).start()
    try:
        summary = run(server.url + "/s/pilot/", participants=4, concurrency=4, seed=5)
    finally:
        server.stop()
    assert summary["errors"] == [] and summary["completed"] == 4
    with make_engine(postgres_url).connect() as conn:
        rows = conn.execute(text("select p.public_id, a.trial_id, a.submission_id from answers a "
                                 "join participants p on p.id = a.participant_id")).all()
    assert sorted(map(tuple, rows)) == sorted(summary["acknowledged"])
