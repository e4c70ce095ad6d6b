"""Admin pages: password, rate limit, CSRF, cookies, views and downloads."""
from __future__ import annotations

import io
import re

import pandas as pd
import pytest
from werkzeug.security import generate_password_hash

from study_app import load_tables
from tests.helpers import run_cli

from .helpers import Participant

PASSWORD = "s3cret-enough"


@pytest.fixture
def admin_app(study_file, db_path, make_app):
    return make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file],
                     "ADMIN_PASSWORD_HASH": generate_password_hash(PASSWORD)})


def csrf_of(response):
    return re.search(r'name="csrf" value="([^"]+)"', response.get_data(as_text=True)).group(1)


def login(client, password=PASSWORD):
    page = client.get("/admin/login")
    return client.post("/admin/login", data={"csrf": csrf_of(page), "password": password})


def test_pages_need_a_login(admin_app):
    c = admin_app.test_client()
    for path in ("/admin/", "/admin/pilot/participants", "/admin/pilot/stimuli",
                 "/admin/export/rankings.csv"):
        r = c.get(path)
        assert r.status_code == 302 and "/admin/login" in r.headers["Location"], path


def test_no_default_password(client):
    page = client.get("/admin/login")
    assert b"No admin password is set" in page.data
    r = client.post("/admin/login", data={"csrf": csrf_of(page), "password": ""})
    assert r.status_code == 401
    assert client.get("/admin/").status_code == 302


def test_login_is_rate_limited_and_csrf_checked(admin_app):
    c = admin_app.test_client()
    assert c.post("/admin/login", data={"password": PASSWORD}).status_code == 400  # no CSRF token
    for _ in range(5):
        assert login(c, "wrong").status_code == 401
    r = login(c)
    assert r.status_code == 429 and b"Too many failed logins" in r.data
    assert c.get("/admin/").status_code == 302


def test_session_cookie_is_secure(admin_app):
    c = admin_app.test_client()
    r = login(c)
    assert r.status_code == 302
    cookie = r.headers["Set-Cookie"]
    assert "Secure" in cookie and "HttpOnly" in cookie and "SameSite=Strict" in cookie


def test_dashboard_participant_view_and_downloads(admin_app, db_path):
    c = admin_app.test_client()
    p = Participant(admin_app.test_client())
    p.complete()
    q = Participant(admin_app.test_client())
    q.demographics()
    assert login(c).status_code == 302
    dash = c.get("/admin/").get_data(as_text=True)
    assert "Caricature pilot" in dash and "median minutes" in dash
    detail = c.get(f"/admin/pilot/participants/{p.public_id}").get_data(as_text=True)
    for m in ("edfm", "sela", "geo1", "geo2", "deep", "repeat", "attention item"):
        assert m in detail
    stim = c.get("/admin/pilot/stimuli").get_data(as_text=True)
    assert stim.count("<img") == 72 and "geo2" in stim
    got = pd.read_csv(io.BytesIO(c.get("/admin/export/rankings.csv").data))
    want = load_tables(str(db_path))["rankings"]
    assert got[want.columns[:7]].equals(want[want.columns[:7]])
    everyone = pd.read_csv(io.BytesIO(c.get("/admin/export/participants.csv?all=1").data))
    assert len(everyone) == 2
    # exclude, with CSRF, then reinstate
    page = c.get(f"/admin/pilot/participants/{p.public_id}")
    url = f"/admin/pilot/participants/{p.public_id}/status"
    assert c.post(url, data={"status": "excluded"}).status_code == 400  # CSRF missing
    r = c.post(url, data={"csrf": csrf_of(page), "status": "excluded", "reason": "test"})
    assert r.status_code == 302
    assert load_tables(str(db_path), include_all=True)["participants"].set_index(
        "participant").loc[p.public_id, "status"] == "excluded"
    assert load_tables(str(db_path))["rankings"].empty
    r = c.post(url, data={"csrf": csrf_of(page), "status": "completed"})
    assert len(load_tables(str(db_path))["rankings"]) == 60


def test_set_password_command(study_file, db_path, make_app):
    r = run_cli("admin", "set-password", "--db", db_path, "--password-stdin",
                input="another-password\n")
    assert r.returncode == 0, r.stderr
    app = make_app({"DATABASE_URL": str(db_path), "STUDIES": [study_file]})
    c = app.test_client()
    assert login(c, "another-password").status_code == 302
    assert c.get("/admin/").status_code == 200
