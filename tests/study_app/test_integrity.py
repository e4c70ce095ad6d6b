"""Issue #30: nobody can act as another participant, learn the blinding, or
lock the experimenter out.  Each test reproduces a finding of the review
(every one failed on the code before the fix) and runs on SQLite and on the
PostgreSQL server the test command starts."""
from __future__ import annotations

import re
import stat
import threading
import uuid

import pytest
from sqlalchemy import text
from werkzeug.security import generate_password_hash

from study_app import load_study, plan_participant
from study_app.blinding import KEY_FILE, load_key
from study_app.constants import LOGIN_GLOBAL_FAILURES, METHODS, REFUSAL_LIMIT

from .conftest import write_study
from .helpers import Participant, image_of
from .test_admin import PASSWORD, csrf_of, login

VICTIM = {"PROLIFIC_PID": "5f1c0ffee0000000000000a1", "SESSION_ID": "a1b2c3d4e5f6a7b8c9d0e1f2"}


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request, tmp_path):
    if request.param == "sqlite":
        return str(tmp_path / "study.db")
    return request.getfixturevalue("postgres_url")


def _config(db_url, study_file, tmp_path, **extra):
    return {"DATABASE_URL": db_url, "STUDIES": [study_file], "SESSION_COOKIE_SECURE": False,
            "INSTANCE_PATH": str(tmp_path / "instance"),
            "ADMIN_PASSWORD_HASH": generate_password_hash(PASSWORD), **extra}


@pytest.fixture
def app(db_url, study_file, tmp_path, make_app):
    return make_app(_config(db_url, study_file, tmp_path))


def scalar(app, query, **params):
    with app.extensions["caristudy"].db.engine.connect() as conn:
        return conn.execute(text(query), params).scalar()


def enrol(client, params):
    return client.post("/s/pilot/api/participants", json={"consent": True, "params": params})


# ------------------------------------------ a known recruiter id (high)
def test_a_known_recruiter_id_alone_gives_no_access(app):
    victim = Participant(app.test_client(), params=VICTIM)
    victim.demographics()
    st = victim.state()
    for _ in range(3):
        st = victim.answer(st)
    attacker = app.test_client()
    for params in ({"PROLIFIC_PID": VICTIM["PROLIFIC_PID"]},
                   {"PROLIFIC_PID": VICTIM["PROLIFIC_PID"], "SESSION_ID": "f" * 24}):
        r = enrol(attacker, params)
        assert r.status_code == 409, r.get_json()
        assert "already started this study in another browser" in r.get_json()["error"]
        assert "token" not in r.get_json() and "Set-Cookie" not in r.headers
        page = attacker.post("/s/pilot/consent", data={"choice": "agree", **params})
        assert page.status_code == 409 and b"another browser" in page.data
        assert "Set-Cookie" not in page.headers
    # no token: nothing to answer, withdraw or read the code with
    assert attacker.post("/s/pilot/api/withdraw").status_code == 401
    assert attacker.get("/s/pilot/api/completion").status_code == 401
    # the victim carries on untouched, completes, and keeps the code
    assert victim.state() == st
    final = victim.complete()
    assert final["phase"] == "done"
    code = victim.get("completion").get_json()["code"]
    r = enrol(attacker, {"PROLIFIC_PID": VICTIM["PROLIFIC_PID"]})
    assert r.status_code == 409 and code not in r.get_data(as_text=True)
    assert scalar(app, "select count(*) from participants") == 1
    assert scalar(app, "select count(*) from participant_tokens") == 0
    # the admin sees the refused attempts, with their session values
    admin = app.test_client()
    assert login(admin).status_code == 302
    assert "refused 5" in admin.get("/admin/pilot/participants").get_data(as_text=True)
    detail = admin.get(f"/admin/pilot/participants/{victim.public_id}").get_data(as_text=True)
    assert "Refused 5 enrolments" in detail and "f" * 24 in detail
    assert VICTIM["SESSION_ID"] in detail


def test_the_same_session_resumes_elsewhere_and_shares_one_code(app):
    victim = Participant(app.test_client(), params=VICTIM)
    victim.demographics()
    phone = app.test_client()
    r = enrol(phone, VICTIM)
    assert r.status_code == 201 and r.get_json()["resumed"] is True
    other = Participant.__new__(Participant)
    other.client, other.slug, other.token = phone, "pilot", r.get_json()["token"]
    other.public_id, other.given = r.get_json()["participant"], []
    assert other.public_id == victim.public_id
    other.complete()
    assert victim.get("completion").get_json() == other.get("completion").get_json()


@pytest.mark.parametrize("mode", ["refuse", "resume"])
def test_a_second_session_is_refused_and_shown(db_url, study_file, tmp_path, make_app,
                                               stimulus_dir, mode):
    f = write_study(tmp_path, stimulus_dir, extra=f'repeat_visits = "{mode}"')
    app = make_app(_config(db_url, f, tmp_path))
    c = app.test_client()
    first = {"workerId": "A1B2C3", "assignmentId": "3XYZ0001"}
    assert enrol(c, first).status_code == 201
    r = enrol(c, {"workerId": "A1B2C3", "assignmentId": "3XYZ0002"})
    assert r.status_code == 409
    assert ("already taken part" if mode == "refuse" else "another browser") in r.get_json()["error"]
    # the same session is not a second one: it resumes (before #30 "refuse" refused it)
    r = enrol(c, first)
    assert r.status_code == 201 and r.get_json()["resumed"] is True
    assert scalar(app, "select count(*) from enrol_refusals") == 1
    assert scalar(app, "select reason from enrol_refusals") == (
        "second-session" if mode == "refuse" else "other-session")


def test_an_id_taken_first_by_someone_else_is_shown_and_can_be_released(app):
    """Enrolling first with someone's id still makes the real person's first
    enrolment a refused one (the server cannot tell who is real without a
    link the recruiter signs), but the admin page shows both session values,
    the export's prolific_session_id is the squatter's, which the recruiter's
    list of submissions does not have, and the experimenter can release the
    id so that the real person gets in."""
    squatter = Participant(app.test_client(), params={"PROLIFIC_PID": VICTIM["PROLIFIC_PID"],
                                                       "SESSION_ID": "0" * 24})
    r = enrol(app.test_client(), VICTIM)
    assert r.status_code == 409 and "token" not in r.get_json()
    admin = app.test_client()
    assert login(admin).status_code == 302
    detail = admin.get(f"/admin/pilot/participants/{squatter.public_id}").get_data(as_text=True)
    assert VICTIM["SESSION_ID"] in detail and "0" * 24 in detail
    exported = admin.get("/admin/export/participants.csv?all=1").get_data(as_text=True)
    assert "0" * 24 in exported
    # the experimenter, who finds the real session in the recruiter's list,
    # releases the id: the squatter's participation is excluded, the real
    # person enrols (before #30 the id stayed taken for good)
    r = admin.post(f"/admin/pilot/participants/{squatter.public_id}/release",
                   data={"csrf": csrf_of(admin.get(f"/admin/pilot/participants/"
                                                   f"{squatter.public_id}"))})
    assert r.status_code == 302
    r = enrol(app.test_client(), VICTIM)
    assert r.status_code == 201 and r.get_json()["resumed"] is False
    assert r.get_json()["participant"] != squatter.public_id
    assert squatter.state()["status"] == "excluded"
    assert squatter.post("answers", {"trial_id": 1, "submission_id": uuid.uuid4().hex,
                                     "rt_ms": 1, "ranks": [1]}).status_code in (404, 409)
    reason = scalar(app, "select excluded_reason from participants where public_id = :p",
                    p=squatter.public_id)
    assert "released by the experimenter" in reason


def test_a_study_file_names_the_session_parameter_of_another_recruiter(
        db_url, tmp_path, make_app, stimulus_dir):
    f = write_study(tmp_path, stimulus_dir, extra='session_param = "sona_session"')
    app = make_app(_config(db_url, f, tmp_path))
    c = app.test_client()
    first = {"PROLIFIC_PID": "person1", "sona_session": "s-1"}
    assert enrol(c, first).status_code == 201
    # the default parameter no longer counts: only the one the file names
    assert enrol(c, {"PROLIFIC_PID": "person1", "SESSION_ID": "s-1"}).status_code == 409
    assert enrol(c, first).status_code == 201
    # the consent form carries it over from the link
    page = app.test_client().get("/s/pilot/?PROLIFIC_PID=person1&sona_session=s-1")
    page = page.get_data(as_text=True)
    assert 'name="sona_session"' in page
    for bad in ("1x", "a b", "x" * 41):
        with pytest.raises(Exception, match="session_param"):
            make_app(_config(db_url, write_study(tmp_path, stimulus_dir, slug="other",
                                                 extra=f'session_param = "{bad}"'), tmp_path))


# ----------------------------------------- the duplicate check (medium)
def test_answers_are_duplicates_by_submission_id_only(app):
    p = Participant(app.test_client())
    p.demographics(37, "female")
    st = p.state()
    body = p.answer_body(st, ranks=[5, 1, 3, 2, 4])
    first = p.post("answers", body)
    assert first.status_code == 201
    # a retry: the same submission id, the same reply (status aside)
    again = p.post("answers", body)
    assert again.status_code == 200 and again.get_json()["status"] == "duplicate"
    assert again.get_json()["trial_id"] == first.get_json()["trial_id"]
    assert again.get_json()["next"] == first.get_json()["next"]
    # a probe with the stored values under a new submission id: the same 409 as any other
    replies = set()
    for ranks in ([5, 1, 3, 2, 4], [1, 2, 3, 4, 5], [4, 1, 3, 2, 5]):
        r = p.post("answers", dict(body, submission_id=uuid.uuid4().hex, ranks=ranks))
        assert r.status_code == 409
        replies.add(r.get_data())
    assert len(replies) == 1
    # demographics: a second answer is 409 whatever its values (the stored ones too)
    for age, gender in ((37, "female"), (38, "female"), (None, None)):
        r = p.demographics(age, gender)
        assert r.status_code == 409 and "already answered" in r.get_json()["error"]
    assert scalar(app, "select count(*) from answers") == 1
    assert scalar(app, "select age from participants") == 37


def test_refused_answers_count_towards_a_per_token_limit(app):
    p = Participant(app.test_client())
    bystander = Participant(app.test_client())
    p.demographics()
    st = p.state()
    body = p.answer_body(st)
    assert p.post("answers", body).status_code == 201
    probes = [dict(body, submission_id=uuid.uuid4().hex, ranks=r)
              for r in ([1, 2, 3, 4, 5], [2, 1, 3, 4, 5])]
    codes = []
    for i in range(REFUSAL_LIMIT + 5):
        if i % 3 == 2:  # and trial ids that are not this participant's
            r = p.post("answers", dict(body, submission_id=uuid.uuid4().hex,
                                       trial_id=body["trial_id"] + 1000 + i))
        else:
            r = p.post("answers", probes[i % 2])
        codes.append(r.status_code)
    assert set(codes[:REFUSAL_LIMIT]) <= {404, 409}
    assert codes[REFUSAL_LIMIT:] == [429] * 5
    r = p.post("answers", probes[0])
    assert r.status_code == 429 and "too many refused" in r.get_json()["error"]
    assert p.demographics().status_code == 429
    # another participant is not affected, and the state still reads
    bystander.demographics()
    bystander.answer(bystander.state())
    assert p.state()["answered"] == 1


# -------------------------------------------------- the blinding (medium)
def test_public_ids_are_random_and_say_nothing_of_the_order(app):
    people = [Participant(app.test_client()) for _ in range(6)]
    ids = [p.public_id for p in people]
    assert all(re.fullmatch(r"pilot-[0-9a-f]{10}", i) for i in ids), ids
    assert len(set(ids)) == 6
    assert not any(re.fullmatch(r"pilot-\d{4}", i) for i in ids)
    assert ids != sorted(ids)  # 1 chance in 720 of failing


def test_the_study_file_does_not_give_a_participants_plan(app, study_file, tmp_path):
    """Before #30 both routes of the review predicted a fresh participant's
    trial 1 and Part 2 order exactly: the study file's seed and the number
    read from the public id.  Now the number is not in the id, and even the
    true number with the study file gives another plan; the experimenter
    reproduces it from the database and the key."""
    study = load_study(study_file)
    key = load_key(tmp_path / "instance", create=False)
    hits = 0
    for _ in range(4):
        p = Participant(app.test_client())
        p.demographics()
        seq = scalar(app, "select seq from participants where public_id = :p", p=p.public_id)
        served = [image_of(app, it["url"]) for it in p.state()["trial"]["items"]]
        guess = plan_participant(study, seq)  # what the study file alone gives
        keyed = plan_participant(study, seq, key)  # what the experimenter computes
        ranking = [t for t in keyed.trials if t.kind == "practice"][0]
        assert served == [img.image_id for _, img in ranking.items[1:]]
        guessed = [img.image_id for _, img in
                   [t for t in guess.trials if t.kind == "practice"][0].items[1:]]
        hits += served == guessed
        likert = [t.method for t in keyed.trials if t.kind == "likert"]
        assert likert == [t.method for t in plan_participant(study, seq, key).trials
                          if t.kind == "likert"]
    assert hits <= 1  # a trial-1 match by chance: 1 in 5! per participant


def test_image_urls_are_per_participant_and_carry_no_image_id(app, stimulus_dir):
    from study_app.stimulus_set import load_stimulus_set

    images = load_stimulus_set(stimulus_dir).images
    a, b = Participant(app.test_client()), Participant(app.test_client())
    urls = {}
    for p in (a, b):
        p.demographics()
        st = p.complete()
        assert st["phase"] == "done"
        urls[p.public_id] = {it["url"] for st, _ in p.given for it in st["trial"]["items"]}
    assert not urls[a.public_id] & urls[b.public_id]  # nothing to pool
    for u in urls[a.public_id] | urls[b.public_id]:
        assert not any(i in u for i in images), u
        assert u.startswith(f"/s/pilot/img/{a.public_id}/") or u.startswith(
            f"/s/pilot/img/{b.public_id}/")
    # another participant's name for an image is refused under one's own id
    one = sorted(urls[a.public_id])[0]
    tag = one.rsplit("/", 1)[1]
    assert app.test_client().get(f"/s/pilot/img/{b.public_id}/{tag}").status_code == 404
    assert app.test_client().get(one).status_code == 200


def test_the_blinding_key_lives_in_the_instance_folder(db_url, study_file, tmp_path, make_app):
    first = make_app(_config(db_url, study_file, tmp_path))
    path = tmp_path / "instance" / KEY_FILE
    assert path.exists() and stat.S_IMODE(path.stat().st_mode) == 0o600
    key = first.extensions["caristudy"].blinding_key
    # not in the database
    with first.extensions["caristudy"].db.engine.connect() as conn:
        values = [r[0] for r in conn.execute(text("select value from settings"))]
    assert key.hex() not in values
    # the next start reads it; another folder has another
    again = make_app(_config(db_url, study_file, tmp_path))
    assert again.extensions["caristudy"].blinding_key == key
    other = make_app(dict(_config(db_url, study_file, tmp_path),
                          INSTANCE_PATH=str(tmp_path / "elsewhere")))
    assert other.extensions["caristudy"].blinding_key != key
    path.write_text("not hex\n")
    with pytest.raises(Exception, match="blinding.key must hold 32 bytes"):
        make_app(_config(db_url, study_file, tmp_path))


def test_workers_starting_at_once_agree_on_one_key(tmp_path):
    got = []
    threads = [threading.Thread(target=lambda: got.append(load_key(tmp_path / "inst")))
               for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(got) == 8 and len(set(got)) == 1
    assert sorted(p.name for p in (tmp_path / "inst").iterdir()) == [KEY_FILE]


# ------------------------------------------------ admin logins (low-medium)
def _post_login(client, password, address):
    csrf = csrf_of(client.get("/admin/login", environ_base={"REMOTE_ADDR": address}))
    return client.post("/admin/login", data={"csrf": csrf, "password": password},
                       environ_base={"REMOTE_ADDR": address})


def test_guessing_from_the_admins_address_never_delays_the_admins_browser(app, monkeypatch):
    from study_app import admin as admin_module

    # a back-off far longer than this test, so that its timing cannot matter
    monkeypatch.setattr(admin_module, "LOGIN_BACKOFF_BASE_S", 20.0)
    admin = app.test_client()
    assert _post_login(admin, PASSWORD, "198.51.100.5").status_code == 302
    assert admin.get_cookie("caristudy_admin_device", path="/admin") is not None
    page = admin.get("/admin/")
    assert admin.post("/admin/logout", data={"csrf": csrf_of(page)}).status_code == 302
    attacker = app.test_client()
    codes = [_post_login(attacker, "wrong", "198.51.100.5").status_code for _ in range(12)]
    assert codes.count(401) == 5 and codes.count(429) == 7  # the attacker is slowed
    for _ in range(3):  # the admin, on the same address, is not (429 before #30)
        assert _post_login(admin, PASSWORD, "198.51.100.5").status_code == 302
    # a fresh browser on that address is (it never logged in here)
    assert _post_login(app.test_client(), PASSWORD, "198.51.100.5").status_code == 429
    # the device cookie's own failures are counted on their own
    codes = [_post_login(admin, "wrong", "198.51.100.5").status_code for _ in range(7)]
    assert codes.count(401) == 5 and codes.count(429) == 2
    assert "browser" in _post_login(admin, "wrong", "198.51.100.5").get_data(as_text=True)
    forged = app.test_client()
    forged.set_cookie("caristudy_admin_device", "forged.value.x", path="/admin")
    assert _post_login(forged, PASSWORD, "198.51.100.5").status_code == 429


def test_a_global_failure_budget_stops_guessing_from_many_addresses(app):
    admin = app.test_client()
    assert _post_login(admin, PASSWORD, "192.0.2.1").status_code == 302
    codes = []
    for i in range(LOGIN_GLOBAL_FAILURES + 20):  # 4 guesses each from 18 addresses
        r = _post_login(app.test_client(), "wrong", f"203.0.113.{i // 4}")
        codes.append(r.status_code)
    assert codes.count(401) == LOGIN_GLOBAL_FAILURES and codes.count(429) == 20
    r = _post_login(app.test_client(), PASSWORD, "203.0.113.200")
    assert r.status_code == 429 and int(r.headers["Retry-After"]) > 0
    body = r.get_data(as_text=True)
    assert "Too many failed admin logins on this server" in body and "logged in before" in body
    assert _post_login(admin, PASSWORD, "192.0.2.1").status_code == 302  # never locked out
    assert scalar(app, "select count(*) from login_failures") == LOGIN_GLOBAL_FAILURES


# ---------------------------------------------------------------- low
def test_another_participants_trial_is_the_same_404_as_a_missing_one(app):
    p, other = Participant(app.test_client()), Participant(app.test_client())
    p.demographics()
    other.demographics()
    body = p.answer_body(p.state())
    theirs = other.state()["trial"]["id"]
    missing = max(theirs, body["trial_id"]) + 10**6
    r1 = p.post("answers", dict(body, trial_id=theirs))
    r2 = p.post("answers", dict(body, trial_id=missing))
    assert r1.status_code == r2.status_code == 404
    assert r1.get_json()["error"].replace(str(theirs), "N") == \
        r2.get_json()["error"].replace(str(missing), "N")


def test_ids_past_the_integer_column_never_reach_the_database(app):
    """trial_id 2147483648 was a 500 (NumericValueOutOfRange) on PostgreSQL."""
    p = Participant(app.test_client())
    p.demographics()
    body = p.answer_body(p.state())
    for trial_id in (2**31 - 1, 2**31, 2**62, 2**63):
        r = p.post("answers", dict(body, trial_id=trial_id))
        assert r.status_code in (404, 422), (trial_id, r.status_code, r.get_json())
        if trial_id >= 2**31:
            assert r.status_code == 422 and "2147483647" in r.get_json()["error"]


def test_pages_with_a_participants_state_are_not_cached(app):
    p = Participant(app.test_client())
    p.complete()
    c = p.client  # its cookie
    for path in ("/s/pilot/run", "/s/pilot/done"):
        r = c.get(path)
        assert r.status_code == 200, path
        assert r.headers.getlist("Cache-Control") == ["no-store"], path
    assert p.get("completion").get_json()["code"] in c.get("/s/pilot/done").get_data(as_text=True)


# ------------------------------------- the admin password of the environment
def test_serve_hashes_the_environment_password_once_for_every_worker(db_url, study_file,
                                                                     tmp_path):
    """With CARISTUDY_ADMIN_PASSWORD each worker hashed the password with its
    own salt, and the session (bound to the hash) held in one worker only:
    one admin cookie over 20 fresh connections got 200 x9 and 302 x11."""
    import http.client
    from urllib.parse import urlencode

    from .live import LiveServer

    server = LiveServer(study_file, db_url, workers=2,
                        env={"CARISTUDY_ADMIN_PASSWORD": PASSWORD,
                             "CARISTUDY_INSTANCE": str(tmp_path / "instance")}).start()
    try:
        def request(method, path, body=None, cookies=""):
            conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
            headers = {"Cookie": cookies}
            if body is not None:
                headers["Content-Type"] = "application/x-www-form-urlencoded"
            conn.request(method, path, body, headers)
            r = conn.getresponse()
            data = r.read()
            conn.close()
            return r.status, r.headers.get_all("Set-Cookie") or [], data

        status, cookies, page = request("GET", "/admin/login")
        jar = "; ".join(c.split(";")[0] for c in cookies)
        csrf = re.search(rb'name="csrf" value="([^"]+)"', page).group(1).decode()
        status, cookies, _ = request("POST", "/admin/login",
                                     urlencode({"csrf": csrf, "password": PASSWORD}), jar)
        assert status == 302
        jar = "; ".join(c.split(";")[0] for c in cookies if c.startswith("caristudy_admin="))
        codes = [request("GET", "/admin/", cookies=jar)[0] for _ in range(20)]
        assert codes == [200] * 20
    finally:
        server.stop()


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_padding_keeps_the_pixels_and_reaches_the_length(tmp_path, fmt):
    import io

    from PIL import Image

    from study_app.blinding import pad_image

    img = Image.new("RGB", (40, 30), (10, 200, 30))
    buf = io.BytesIO()
    img.save(buf, fmt)
    data = buf.getvalue()
    mimetype = f"image/{fmt.lower()}"
    # JPEG: more than one comment segment's worth (65,533 bytes) too
    for extra in (12, 13, 100, 5000, 70000, 131071):
        padded = pad_image(data, mimetype, len(data) + extra)
        assert len(padded) == len(data) + extra
        with Image.open(io.BytesIO(padded)) as back, Image.open(io.BytesIO(data)) as orig:
            assert back.format == fmt and back.tobytes() == orig.tobytes()
    with pytest.raises(ValueError, match="cannot pad"):
        pad_image(data, mimetype, len(data) + 2)


def test_an_image_that_cannot_be_padded_is_named_at_start(tmp_path, make_app):
    from .stimuli_factory import build_set

    folder = build_set(tmp_path / "set", n_identities=13)
    victim = sorted((folder / "images").iterdir())[3]
    victim.write_bytes(victim.read_bytes()[:-12])  # no IEND chunk
    study = write_study(tmp_path, folder)
    with pytest.raises(Exception, match=f"{victim.name}: not a complete image/png file"):
        make_app(_config(str(tmp_path / "s.db"), study, tmp_path))
