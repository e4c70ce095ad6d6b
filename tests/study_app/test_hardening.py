"""Issue #20 ("Hardening"), the study app's items: each test here failed
before its fix.  Spreadsheet formulas in the CSVs, recruiter ids at the door,
malformed requests that gave 500s, and a property-based sweep of every route;
issue #30 adds a stateful sweep (two people, one recruiter id in several
browsers and in other sessions, replays, probes) at the end, and
tests/study_app/test_integrity.py the reproductions of its findings."""
from __future__ import annotations

import csv
import io
import json
import os
import sqlite3
import uuid
from pathlib import Path
from urllib.parse import urlencode

import pandas as pd
import pytest
from werkzeug.security import generate_password_hash

from study_app import load_tables
from study_app.constants import REFUSAL_LIMIT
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


# ---------------------------------------------- lock-out by a known id
def test_a_resume_elsewhere_never_locks_the_first_browser_out_and_is_shown(admin_app, db_path):
    first = Participant(admin_app.test_client(), params={"PROLIFIC_PID": "known1", "SESSION_ID": "sess-known1"})
    first.demographics()
    st = first.answer(first.state())
    # the same person on a phone enrols with the same id and session (#30: an
    # id alone no longer resumes, test_integrity.py)
    second_client = admin_app.test_client()
    r = second_client.post("/s/pilot/api/participants",
                           json={"consent": True, "params": {"PROLIFIC_PID": "known1", "SESSION_ID": "sess-known1"}},
                           headers={"User-Agent": "PhoneBrowser/1.0"})
    assert r.status_code == 201 and r.get_json()["resumed"] is True
    second_token = r.get_json()["token"]
    assert second_token != first.token
    # the first browser goes on where it was, and so does the second
    assert first.state() == st
    st = first.answer(st)
    again = second_client.get("/s/pilot/api/state", headers={"X-Participant-Token": second_token})
    assert again.status_code == 200 and again.get_json() == st
    # a third resume: all three tokens work
    third = admin_app.test_client().post(
        "/s/pilot/api/participants", json={"consent": True, "params": {"PROLIFIC_PID": "known1", "SESSION_ID": "sess-known1"}})
    assert third.status_code == 201
    for token in (first.token, second_token, third.get_json()["token"]):
        got = admin_app.test_client().get("/s/pilot/api/state",
                                          headers={"X-Participant-Token": token})
        assert got.status_code == 200 and got.get_json()["participant"] == first.public_id
    assert table_counts(db_path)["participants"] == 1
    # the admin sees the resumes
    c = admin_app.test_client()
    assert login(c).status_code == 302
    listing = c.get("/admin/pilot/participants").get_data(as_text=True)
    assert "resumed 2" in listing
    detail = c.get(f"/admin/pilot/participants/{first.public_id}").get_data(as_text=True)
    assert "Resumed from another client 2 times" in detail and "PhoneBrowser/1.0" in detail


# ------------------------------------------------ enrolment throttle
def test_enrolments_are_throttled_per_client_address(study_file, db_path, make_app):
    import time

    app = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                    "SESSION_COOKIE_SECURE": False, "ENROL_LIMIT": 3, "ENROL_WINDOW_S": 1.0})
    here = app.test_client()
    for _ in range(3):
        Participant(here)
    r = here.post("/s/pilot/api/participants", json={"consent": True})
    assert r.status_code == 429 and "too many enrolments" in r.get_json()["error"]
    page = here.post("/s/pilot/consent", data={"choice": "agree"})
    assert page.status_code == 429 and b"too many enrolments" in page.data
    elsewhere = app.test_client()
    r = elsewhere.post("/s/pilot/api/participants", json={"consent": True},
                       environ_base={"REMOTE_ADDR": "192.0.2.7"})
    assert r.status_code == 201
    assert table_counts(db_path)["participants"] == 4
    time.sleep(1.1)  # the window has passed: old rows are pruned and count no more
    Participant(here)
    with sqlite3.connect(db_path) as con:
        assert con.execute("SELECT count(*) FROM enrolments WHERE address = '127.0.0.1'"
                           ).fetchone()[0] == 1
    with pytest.raises(Exception, match="ENROL_LIMIT"):
        make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file], "ENROL_LIMIT": "x"})


# ------------------------------------------------------ behind a TLS proxy
def test_secure_by_default_csp_hsts_and_no_store(study_file, db_path, make_app):
    app = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                    "ADMIN_PASSWORD_HASH": generate_password_hash(PASSWORD)})
    c = app.test_client()
    r = c.post("/s/pilot/api/participants", json={"consent": True})
    assert "Secure" in r.headers["Set-Cookie"]
    for path in ("/s/pilot/", "/s/pilot/api/state", "/admin/login", "/api/studies"):
        got = c.get(path)
        csp = got.headers["Content-Security-Policy"]
        assert "script-src 'self'" in csp and "'unsafe-inline'" not in csp.split("script-src")[1].split(";")[0]
        assert got.headers["Strict-Transport-Security"].startswith("max-age=")
    for path in ("/s/pilot/api/state", "/api/studies", "/admin/login", "/admin/"):
        assert c.get(path).headers["Cache-Control"] == "no-store", path
    assert login(c).status_code == 302
    for path in ("/admin/", "/admin/export/participants.csv", "/admin/pilot/participants"):
        got = c.get(path)
        assert got.status_code == 200 and got.headers.getlist("Cache-Control") == ["no-store"], path
    assert "no-store" not in c.get("/s/pilot/").headers.get("Cache-Control", "")
    plain = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                      "SESSION_COOKIE_SECURE": False})
    r = plain.test_client().post("/s/pilot/api/participants", json={"consent": True})
    assert "Secure" not in r.headers["Set-Cookie"]
    assert "Strict-Transport-Security" not in r.headers


def test_no_inline_scripts_or_event_handlers_in_the_templates():
    """What lets the CSP say script-src 'self' (a guard: it held before too)."""
    import re

    folder = Path(__file__).resolve().parents[2] / "study_app" / "templates"
    for path in folder.rglob("*.html"):
        text = path.read_text()
        for tag in re.findall(r"<script\b[^>]*>", text):
            assert "src=" in tag, (path, tag)
        assert not re.search(r"<script\b[^>]*>\s*[^<\s]", text), path
        assert not re.search(r"\son[a-z]+\s*=", text), path
        assert "javascript:" not in text, path


def test_forwarded_headers_count_only_behind_a_configured_proxy(study_file, db_path, make_app):
    def enrol_from(app, forwarded, n):
        c = app.test_client()
        return [c.post("/s/pilot/api/participants", json={"consent": True},
                       headers={"X-Forwarded-For": forwarded, "X-Forwarded-Proto": "https"},
                       environ_base={"REMOTE_ADDR": "10.0.0.1"}).status_code for _ in range(n)]

    direct = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                       "ENROL_LIMIT": 2})
    # not trusted: a forged X-Forwarded-For does not get around the limit
    assert enrol_from(direct, "198.51.100.1", 1) + enrol_from(direct, "198.51.100.2", 2) == \
        [201, 201, 429]
    proxied = make_app({"DATABASE_URL": str(db_path.with_name("proxied.db")), "STUDIES": [study_file],
                        "ENROL_LIMIT": 2, "TRUSTED_PROXIES": 1})
    # behind one proxy: the client address it forwards is the one counted
    assert enrol_from(proxied, "198.51.100.1", 3) == [201, 201, 429]
    assert enrol_from(proxied, "198.51.100.2", 1) == [201]
    seen = proxied.test_client().get("/s/pilot/", headers={"X-Forwarded-Proto": "https"},
                                     base_url="http://study.example")
    assert seen.status_code == 200


def test_serve_options_reach_the_workers(tmp_path, study_file):
    """`caristudy serve` hands its settings to the workers through the environment."""
    import os

    from study_app.app import close_app, config_environment, create_app

    env = config_environment(f"sqlite:///{tmp_path / 'w.db'}", [study_file],
                             SESSION_COOKIE_SECURE=True, TRUSTED_PROXIES=2, ENROL_LIMIT=7,
                             SQLITE_SYNCHRONOUS="FULL")
    old = dict(os.environ)
    os.environ.update(env)
    try:
        app = create_app()
    finally:
        os.environ.clear()
        os.environ.update(old)
    try:
        state = app.extensions["caristudy"]
        assert state.enrol_limit == 7 and app.config["SESSION_COOKIE_SECURE"] is True
        assert type(app.wsgi_app).__name__ == "ProxyFix" and app.wsgi_app.x_for == 2
        with state.db.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    finally:
        close_app(app)
    r = run_cli("serve", "--help")
    for option in ("--insecure-cookies", "--trusted-proxies", "--enrol-limit",
                   "--sqlite-synchronous"):
        assert option in r.stdout


# --------------------------------------------------------- admin logins
def test_failed_logins_are_counted_atomically_pruned_and_never_lock_out_another_address(
        admin_app, db_path, monkeypatch):
    import threading
    from datetime import datetime, timedelta

    from study_app import admin as admin_module

    # a back-off far longer than this test, so that its timing cannot matter
    monkeypatch.setattr(admin_module, "LOGIN_BACKOFF_BASE_S", 20.0)

    def age_failures(seconds):
        with sqlite3.connect(db_path) as con:
            for rowid, at in con.execute("SELECT id, at FROM login_failures").fetchall():
                then = datetime.fromisoformat(at) - timedelta(seconds=seconds)
                con.execute("UPDATE login_failures SET at = ? WHERE id = ?",
                            (then.isoformat(" "), rowid))

    attacker = admin_app.test_client()
    attacker.get("/admin/login")
    csrf = csrf_of(attacker.get("/admin/login"))
    codes = []

    def guess():
        codes.append(attacker.post("/admin/login", data={"csrf": csrf, "password": "wrong"},
                                   environ_base={"REMOTE_ADDR": "203.0.113.9"}).status_code)

    threads = [threading.Thread(target=guess) for _ in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes.count(401) == 5 and codes.count(429) == 7  # no more than 5 guesses got through
    with sqlite3.connect(db_path) as con:
        assert con.execute("SELECT count(*) FROM login_failures").fetchone()[0] == 5
    r = attacker.post("/admin/login", data={"csrf": csrf, "password": PASSWORD},
                      environ_base={"REMOTE_ADDR": "203.0.113.9"})
    assert r.status_code == 429 and 15 <= int(r.headers["Retry-After"]) <= 20
    # the real admin elsewhere is not affected
    admin = admin_app.test_client()
    assert login(admin).status_code == 302
    # after the back-off the attacker's address may try again (one guess), then waits longer
    age_failures(21)
    assert attacker.post("/admin/login", data={"csrf": csrf, "password": "wrong"},
                         environ_base={"REMOTE_ADDR": "203.0.113.9"}).status_code == 401
    r = attacker.post("/admin/login", data={"csrf": csrf, "password": "wrong"},
                      environ_base={"REMOTE_ADDR": "203.0.113.9"})
    assert r.status_code == 429 and 35 <= int(r.headers["Retry-After"]) <= 40
    # rows older than the window are pruned
    age_failures(2 * 3600)
    assert attacker.post("/admin/login", data={"csrf": csrf, "password": "wrong"},
                         environ_base={"REMOTE_ADDR": "203.0.113.9"}).status_code == 401
    with sqlite3.connect(db_path) as con:
        assert con.execute("SELECT count(*) FROM login_failures").fetchone()[0] == 1


def test_admin_sessions_end_at_logout_and_password_change(study_file, db_path, make_app):
    app = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                    "SESSION_COOKIE_SECURE": False})
    r = run_cli("admin", "set-password", "--db", db_path, "--password-stdin",
                input=PASSWORD + "\n")
    assert r.returncode == 0, r.stderr
    c = app.test_client()
    assert login(c).status_code == 302
    stolen = c.get_cookie("caristudy_admin").value  # a copy of the session cookie
    other = app.test_client()
    other.set_cookie("caristudy_admin", stolen)
    assert other.get("/admin/").status_code == 200
    page = c.get("/admin/")
    assert c.post("/admin/logout", data={"csrf": csrf_of(page)}).status_code == 302
    assert other.get("/admin/").status_code == 302  # the copy died with the logout
    # a new password ends the sessions of the old one
    assert login(c).status_code == 302
    assert c.get("/admin/").status_code == 200
    r = run_cli("admin", "set-password", "--db", db_path, "--password-stdin",
                input="a-new-password\n")
    assert r.returncode == 0, r.stderr
    assert c.get("/admin/").status_code == 302
    assert login(c, "a-new-password").status_code == 302


# ------------------------------------------------ uniform image metadata
def _pixels(data: bytes):
    from PIL import Image

    with Image.open(io.BytesIO(data)) as img:
        img.load()
        return img.mode, img.size, img.tobytes()


def test_served_images_all_have_one_length_and_the_same_pixels(client, stimulus_dir):
    """#30: file sizes separated the methods (a nearest-centroid guess from the
    size alone was right for 43% of the test set's caricatures, chance 20%:
    benchmarks/blinding_attack.py); every image is now served at the study's
    largest length, padded with a chunk viewers ignore."""
    from study_app.stimulus_set import load_stimulus_set

    from .helpers import image_of

    images = load_stimulus_set(stimulus_dir).images
    sizes = {Path(img.path).stat().st_size for img in images.values()}
    assert len(sizes) > 1  # the files differ
    p = Participant(client)
    p.demographics()
    lengths, seen = set(), set()
    st = p.state()
    while st["phase"] in ("practice", "ranking", "likert") and len(seen) < 30:
        t = st["trial"]
        for url in [it["url"] for it in t["items"]] + ([t["reference"]["url"]]
                                                        if t.get("reference") else []):
            r = client.get(url)
            assert r.status_code == 200
            lengths.add(len(r.data))
            assert int(r.headers["Content-Length"]) == len(r.data)
            image_id = image_of(client, url)
            assert _pixels(r.data) == _pixels(Path(images[image_id].path).read_bytes())
            seen.add(images[image_id].method)
            part = client.get(url, headers={"Range": "bytes=0-99"})
            assert part.status_code == 206 and part.data == r.data[:100]
        st = p.answer(st)
    assert len(seen) == 6 and lengths == {max(sizes) + 12}


def test_image_metadata_does_not_depend_on_the_method(client, stimulus_dir, tmp_path):
    """Files of one method written later must not show it: no Last-Modified,
    the same header names on every image; the ETag (#30) changes with the
    bytes and differs between participants, like the URL."""
    import os

    from study_app.stimulus_set import load_stimulus_set

    from .helpers import image_of

    images = load_stimulus_set(stimulus_dir).images
    # one method's files as if rendered a day later
    later = [img.path for img in images.values() if img.method == "geo2"]
    for path in later:
        st = os.stat(path)
        os.utime(path, (st.st_atime, st.st_mtime + 86400))
    people = [Participant(client), Participant(client)]
    etags = []
    names = set()
    for p in people:
        p.demographics()
        trial = p.state()["trial"]
        urls = [trial["reference"]["url"]] + [it["url"] for it in trial["items"]]
        assert {images[image_of(client, u)].method for u in urls} == \
            {"original", "edfm", "sela", "deep", "geo1", "geo2"}
        by_image = {}
        for url in urls:
            r = client.get(url)
            assert r.status_code == 200
            assert "Last-Modified" not in r.headers
            assert "Content-Disposition" not in r.headers
            assert "private" in r.headers["Cache-Control"]
            names.add(tuple(sorted(k for k in r.headers.keys() if k != "Content-Length")))
            again = client.get(url, headers={"If-None-Match": r.headers["ETag"]})
            assert again.status_code == 304 and not again.data
            by_image[image_of(client, url)] = r.headers["ETag"]
        etags.append(by_image)
    assert len(names) == 1
    # the same image under the second participant's name for it (made with the
    # key, as only the server can): the same bytes, another ETag
    from study_app.blinding import image_tag

    key = client.application.extensions["caristudy"].blinding_key
    for image_id, etag in etags[0].items():
        url = f"/s/pilot/img/{people[1].public_id}/" + image_tag(key, "pilot", people[1].public_id,
                                                                image_id)
        r = client.get(url)
        assert r.status_code == 200 and r.headers["ETag"] != etag
        assert _pixels(r.data) == _pixels(Path(images[image_id].path).read_bytes())


# ------------------------------------------- serve stops on every signal
@pytest.mark.parametrize("signame,dev", [("SIGINT", False), ("SIGTERM", False),
                                         ("SIGHUP", False), ("SIGTERM", True), ("SIGHUP", True)])
def test_serve_stops_with_its_workers_on_every_stop_signal(study_file, tmp_path, signame, dev):
    import signal
    import subprocess
    import time

    from tests.helpers import CLI, alive, descendants, free_port, ignore_sigint, port_open, wait_for_port

    port = free_port()
    proc = subprocess.Popen(CLI + ["serve", "--study", str(study_file), "--db",
                                   str(tmp_path / "s.db"), "--port", str(port),
                                   "--insecure-cookies"] + (["--dev"] if dev else []),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True, preexec_fn=ignore_sigint)
    try:
        wait_for_port(proc, port, 60, "serve")
        below = descendants(proc.pid) | {proc.pid}
        proc.send_signal(getattr(signal, signame))
        assert proc.wait(timeout=20) == 0
        deadline = time.monotonic() + 5
        while any(alive(pid) for pid in below) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in below if alive(pid)]
        assert not port_open(port)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# ------------------------------------- #30: a stateful sweep of the protocol
from hypothesis.stateful import (Bundle, RuleBasedStateMachine, invariant,  # noqa: E402
                                 precondition, rule)


class _Protocol(RuleBasedStateMachine):
    """Two people; one of them opens the study in several browsers (the same
    recruiter id and session) while someone else tries the same recruiter id
    with other sessions; answers, replays of stored answers, probes of them
    with new submission ids and other values, other people's and made-up
    trial ids.  After every step: exactly the acknowledged answers are
    stored, every token of a person sees the same state, a refused
    enrolment got no token, and nothing was a 5xx."""

    app = None  # set by the test
    runs = 0

    def __init__(self):
        super().__init__()
        type(self).runs += 1
        self.pid = f"hyp{type(self).runs:05d}"
        self.session = f"sess{type(self).runs:05d}"
        self.client = self.app.test_client()
        first = Participant(self.client, params={"PROLIFIC_PID": self.pid,
                                                 "SESSION_ID": self.session})
        self.public_id = first.public_id
        self.tokens = [first.token]
        self.other = Participant(self.client)  # another person
        self.other.demographics()
        self.stored = {}  # trial id -> body acknowledged first
        self.refused = 0

    def _post(self, token, path, body):
        r = self.client.post(f"/s/pilot/api/{path}", json=body,
                             headers={"X-Participant-Token": token})
        assert r.status_code < 500, (path, body, r.status_code, r.data[:300])
        return r

    def _state(self, token):
        r = self.client.get("/s/pilot/api/state", headers={"X-Participant-Token": token})
        assert r.status_code == 200
        return r.get_json()

    def _limited(self, r):
        if self.refused >= REFUSAL_LIMIT:
            assert r.status_code == 429
            return True
        return False

    @rule(same_session=st.booleans(), session=st.text("abcdef0123456789", min_size=1,
                                                       max_size=12))
    def enrol_again(self, same_session, session):
        params = {"PROLIFIC_PID": self.pid}
        if same_session:
            params["SESSION_ID"] = self.session
        elif session != self.session:
            params["SESSION_ID"] = session
        else:
            return
        r = self.client.post("/s/pilot/api/participants",
                             json={"consent": True, "params": params})
        body = r.get_json()
        if same_session:
            assert r.status_code == 201 and body["resumed"] and body["participant"] == self.public_id
            self.tokens.append(body["token"])
        else:
            assert r.status_code == 409 and "token" not in body, body
            assert "Set-Cookie" not in r.headers

    @rule(which=st.integers(0, 10), data=st.data())
    def answer(self, which, data):
        token = self.tokens[which % len(self.tokens)]
        st_ = self._state(token)
        if st_["phase"] == "demographics":
            r = self._post(token, "demographics", {"age": None, "gender": None})
            if not self._limited(r):
                assert r.status_code == 201
            return
        if st_["phase"] not in ("practice", "ranking", "likert"):
            return
        t = st_["trial"]
        body = {"trial_id": t["id"], "submission_id": uuid.uuid4().hex, "rt_ms": 1000}
        if t["kind"] == "likert":
            body["scores"] = {s["id"]: data.draw(st.integers(1, 5)) for s in t["statements"]}
        else:
            body["ranks"] = data.draw(st.permutations(range(1, len(t["items"]) + 1)))
        r = self._post(token, "answers", body)
        if not self._limited(r):
            assert r.status_code == 201, r.get_json()
            self.stored[t["id"]] = body

    @precondition(lambda self: self.stored)
    @rule(which=st.integers(0, 10), data=st.data())
    def replay(self, which, data):
        trial_id = data.draw(st.sampled_from(sorted(self.stored)))
        r = self._post(self.tokens[which % len(self.tokens)], "answers", self.stored[trial_id])
        if not self._limited(r):
            assert r.status_code == 200 and r.get_json()["status"] == "duplicate"
            assert r.get_json()["trial_id"] == trial_id

    @precondition(lambda self: self.stored)
    @rule(which=st.integers(0, 10), data=st.data())
    def probe(self, which, data):
        """A stored answer's values (or others) under a new submission id: one 409."""
        trial_id = data.draw(st.sampled_from(sorted(self.stored)))
        body = dict(self.stored[trial_id], submission_id=uuid.uuid4().hex)
        if "ranks" in body and data.draw(st.booleans()):
            body["ranks"] = data.draw(st.permutations(body["ranks"]))
        r = self._post(self.tokens[which % len(self.tokens)], "answers", body)
        if not self._limited(r):
            assert r.status_code == 409 and "already answered" in r.get_json()["error"]
            self.refused += 1

    @rule(which=st.integers(0, 10), foreign=st.booleans(), offset=st.integers(1, 2**31 - 1))
    def other_trial(self, which, foreign, offset):
        trial_id = self.other.state()["trial"]["id"] if foreign else offset
        if trial_id in self._my_trials():
            return
        body = {"trial_id": trial_id, "submission_id": uuid.uuid4().hex, "rt_ms": 5,
                "ranks": [1, 2, 3, 4, 5]}
        r = self._post(self.tokens[which % len(self.tokens)], "answers", body)
        if not self._limited(r):
            assert r.status_code == 404 and "unknown trial" in r.get_json()["error"]
            self.refused += 1

    def _my_trials(self):
        with self.app.extensions["caristudy"].db.engine.connect() as conn:
            return {r[0] for r in conn.exec_driver_sql(
                "select t.id from trials t join participants p on p.id = t.participant_id "
                "where p.public_id = ?", (self.public_id,))}

    @invariant()
    def stored_is_acknowledged_and_tokens_agree(self):
        with self.app.extensions["caristudy"].db.engine.connect() as conn:
            rows = conn.exec_driver_sql(
                "select a.trial_id, a.submission_id from answers a join participants p "
                "on p.id = a.participant_id where p.public_id = ?", (self.public_id,)).all()
            people = conn.exec_driver_sql(
                "select count(*) from participants where prolific_pid = ?", (self.pid,)).scalar()
        assert dict(rows) == {t: b["submission_id"] for t, b in self.stored.items()}
        assert people == 1
        states = [self._state(t) for t in self.tokens]
        assert all(s == states[0] for s in states)


def test_stateful_sweep_of_resumes_replays_and_probes(study_file, db_path, make_app):
    from hypothesis.stateful import run_state_machine_as_test

    # many people from one address: no enrolment limit
    _Protocol.app = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                              "SESSION_COOKIE_SECURE": False, "ENROL_LIMIT": 0})
    run_state_machine_as_test(_Protocol, settings=settings(
        max_examples=30, stateful_step_count=25, deadline=None,
        suppress_health_check=[HealthCheck.too_slow]))
