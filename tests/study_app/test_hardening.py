"""Issue #20 ("Hardening"), the study app's items: each test here failed
before its fix.  Spreadsheet formulas in the CSVs, recruiter ids at the door,
malformed requests that gave 500s, and a property-based sweep of every route."""
from __future__ import annotations

import csv
import io
import json
import sqlite3
from urllib.parse import urlencode

import pandas as pd
import pytest
from werkzeug.security import generate_password_hash

from study_app import load_tables
from study_app.export import write_csvs
from tests.helpers import run_cli

from .helpers import Participant, table_counts
from .test_admin import PASSWORD, csrf_of, login

FORMULAS = ["=HYPERLINK(\"http://evil\",\"x\")", "+1+1", "-2+3", "@SUM(A1)", "\tx", "\rx"]


@pytest.fixture
def admin_app(study_file, db_path, make_app):
    return make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                     "ADMIN_PASSWORD_HASH": generate_password_hash(PASSWORD),
                     "SESSION_COOKIE_SECURE": False})


# ------------------------------------------------ spreadsheet formulas
def test_recruiter_ids_outside_their_alphabet_are_refused_and_store_nothing(client, db_path):
    before = table_counts(db_path)
    for value in FORMULAS + ["a b", "é", "x" * 101, "a;b", "a\nb"]:
        for param in ("PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "workerId", "assignmentId",
                      "hitId"):
            r = client.post("/s/pilot/api/participants",
                            json={"consent": True, "params": {param: value}})
            assert r.status_code == 400, (param, value, r.get_json())
            assert param in r.get_json()["error"]
            page = client.post("/s/pilot/consent", data={"choice": "agree", param: value})
            assert page.status_code == 400 and param.encode() in page.data
    assert table_counts(db_path) == before
    ok = Participant(client, params={"PROLIFIC_PID": "5f3c0a9b2e_x-1", "hitId": "3ABC"})
    assert ok.public_id


def test_every_csv_neutralises_formula_cells(admin_app, db_path, tmp_path):
    c = admin_app.test_client()
    people = [Participant(admin_app.test_client(), params={"PROLIFIC_PID": f"p{i}"})
              for i in range(len(FORMULAS))]
    for p in people:
        p.complete()
    # rows written before the door was closed, and the experimenter's free text
    con = sqlite3.connect(db_path)
    for p, formula in zip(people, FORMULAS):
        con.execute("UPDATE participants SET prolific_pid = ?, hit_id = ? WHERE public_id = ?",
                    (formula, formula, p.public_id))
    con.commit()
    con.close()
    assert login(c).status_code == 302
    page = c.get(f"/admin/pilot/participants/{people[0].public_id}")
    c.post(f"/admin/pilot/participants/{people[0].public_id}/status",
           data={"csrf": csrf_of(page), "status": "excluded", "reason": "=1+1"})

    downloaded = c.get("/admin/export/participants.csv?all=1").data
    written = write_csvs(load_tables(str(db_path), include_all=True), tmp_path / "out")
    r = run_cli("export", "--db", db_path, "--out", tmp_path / "cli", "--all")
    assert r.returncode == 0, r.stderr
    for data in (downloaded, written["participants"].read_bytes(),
                 (tmp_path / "cli" / "participants.csv").read_bytes()):
        rows = list(csv.DictReader(io.StringIO(data.decode(), newline="")))
        for row in rows:
            for column, cell in row.items():
                assert not cell.startswith(("=", "+", "@", "\t", "\r")), (column, cell)
                assert not (cell.startswith("-") and not _number(cell)), (column, cell)
        assert "'=1+1" in [row["excluded_reason"] for row in rows]
        want = {"'" + f.replace("\r", "\n") for f in FORMULAS}
        assert {row["prolific_pid"] for row in rows} == want
        assert {row["hit_id"] for row in rows} == want
    # numbers stay numbers
    rankings = pd.read_csv(io.BytesIO(c.get("/admin/export/rankings.csv").data))
    assert rankings["rank"].dtype.kind == "i"


def _number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


# ------------------------------------------------------------ 500s
def test_malformed_requests_get_a_4xx_naming_the_problem(client, db_path, admin_app):
    p = Participant(client)
    p.demographics()
    before = table_counts(db_path)
    st = p.state()
    headers = dict(p.headers, **{"Content-Type": "application/json"})
    deep = "[" * 8000 + "]" * 8000
    r = client.post("/s/pilot/api/answers", data=deep, headers=headers)
    assert r.status_code == 400 and "nested" in r.get_json()["error"]
    r = client.post("/s/pilot/api/participants", data='{"consent": true, "params": ' + deep + "}",
                    headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and "nested" in r.get_json()["error"]
    for value in (1, 2.5, True, ["a"], {"a": "b"}):
        r = client.post("/s/pilot/api/participants",
                        json={"consent": True, "params": {"PROLIFIC_PID": value}})
        assert r.status_code == 400 and "PROLIFIC_PID" in r.get_json()["error"], value
    body = p.answer_body(st)
    for sub in (body["submission_id"] + "\n", "abcdefgh\n", "\nabcdefgh"):
        r = p.post("answers", dict(body, submission_id=sub))
        assert r.status_code == 400 and "submission_id" in r.get_json()["error"]
    admin = admin_app.test_client()
    admin.get("/admin/login")
    for csrf in ("é", "\u202e" * 10, "a" * 5000):
        r = admin.post("/admin/login", data={"csrf": csrf, "password": PASSWORD})
        assert r.status_code == 400 and b"CSRF" in r.data
    assert table_counts(db_path) == before


# ------------------------------------------------ property-based sweep
hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=40),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner,
                                                                max_size=4),
    max_leaves=12)
_known_keys = st.sampled_from(["consent", "params", "trial_id", "submission_id", "rt_ms",
                               "ranks", "scores", "age", "gender", "PROLIFIC_PID", "csrf",
                               "password", "status", "reason", "choice"])
_recruiter = st.sampled_from(["PROLIFIC_PID", "STUDY_ID", "SESSION_ID", "workerId",
                              "assignmentId", "hitId", "other"])
_JSON, _FORM = "application/json", "application/x-www-form-urlencoded"
# (Content-Type, body): JSON of any shape, the fields the routes read, deep
# nesting, form posts (CSRF, login, consent) and raw bytes
_bodies = st.one_of(
    st.tuples(st.just(_JSON), _json.map(lambda v: json.dumps(v).encode())),
    st.tuples(st.just(_JSON), st.dictionaries(_known_keys, _json, max_size=5)
              .map(lambda v: json.dumps(v).encode())),
    st.tuples(st.just(_JSON), st.dictionaries(_recruiter, _json, max_size=3)
              .map(lambda v: json.dumps({"consent": True, "params": v}).encode())),
    st.tuples(st.just(_JSON), st.integers(1, 5000).map(lambda n: b"[" * n + b"]" * n)),
    st.tuples(st.just(_FORM), st.dictionaries(
        st.sampled_from(["csrf", "password", "status", "reason", "choice", "PROLIFIC_PID"]),
        st.text(max_size=40), max_size=4).map(lambda v: urlencode(v).encode())),
    st.tuples(st.sampled_from([_JSON, _FORM, "text/plain", "multipart/form-data; boundary=x"]),
              st.binary(max_size=300)),
)
_header_text = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=60)
_headers = st.dictionaries(
    st.sampled_from(["X-Participant-Token", "Cookie", "X-Forwarded-For",
                     "Accept", "If-None-Match", "If-Modified-Since", "Range", "User-Agent"]),
    _header_text, max_size=3)
_ids = st.one_of(st.text(max_size=30), st.sampled_from(["pilot", "pilot-0001", "..", "%00",
                                                         "a" * 300]))


def _routes(app):
    out = []
    for rule in app.url_map.iter_rules():
        if rule.endpoint == "static":
            continue
        methods = sorted(rule.methods - {"HEAD", "OPTIONS"})
        out.append((rule, methods))
    return out


def _path(rule, ids) -> str:
    from urllib.parse import quote

    path = rule.rule
    for arg in sorted(rule.arguments):
        value = ids.get(arg, "pilot")
        path = path.replace(f"<{arg}>", quote(value, safe="") or "x")
    return path


@settings(max_examples=600, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_random_requests_to_every_route_never_give_a_5xx_nor_change_a_row(
        admin_app, db_path, data):
    if not hasattr(admin_app, "_sweep"):  # one participant and one admin, for all examples
        p = Participant(admin_app.test_client())
        p.demographics()
        admin = admin_app.test_client()
        assert login(admin).status_code == 302
        admin_app._sweep = (p, admin, _routes(admin_app))
    p, admin, routes = admin_app._sweep
    rule, methods = data.draw(st.sampled_from(routes))
    method = data.draw(st.sampled_from(methods))
    ids = {arg: data.draw(_ids if data.draw(st.booleans()) else st.just(
        {"slug": "pilot", "public_id": p.public_id, "name": "participants"}.get(arg, "x")))
        for arg in rule.arguments}
    path = _path(rule, ids)
    if data.draw(st.booleans()):
        path += "?" + data.draw(st.sampled_from(["all=1", "study=%00", "next=//evil",
                                                 "PROLIFIC_PID=%3D1", "study=nope"]))
    headers = data.draw(_headers)
    if data.draw(st.booleans()):
        headers["X-Participant-Token"] = p.token
    client = admin if data.draw(st.booleans()) else admin_app.test_client()
    before = table_counts(db_path)
    body = None
    if method == "POST":
        content_type, body = data.draw(_bodies)
        headers.setdefault("Content-Type", content_type)
    r = client.open(path, method=method, data=body, headers=headers)
    assert r.status_code < 500, (method, path, headers, body, r.status_code, r.data[:300])
    if r.status_code >= 400:
        assert table_counts(db_path) == before, (method, path, body, r.status_code)
