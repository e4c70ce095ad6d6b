"""The participant API with Flask's test client on a temporary SQLite file."""
from __future__ import annotations

import uuid

import numpy as np
import pandas as pd
import pytest

from study_app import load_tables
from study_app.constants import METHODS

from .conftest import write_study
from .helpers import Participant, image_of, table_counts
from .stimuli_factory import manifest_methods


def seeded_ranker(seed):
    rng = np.random.default_rng(seed)
    return lambda trial: [int(r) + 1 for r in rng.permutation(len(trial["items"]))]


def seeded_scorer(seed):
    rng = np.random.default_rng(seed)
    return lambda trial: {s["id"]: (2 if s["id"] == "attention" else int(rng.integers(1, 6)))
                          for s in trial["statements"]}


def expected_rows(p, stimulus_dir):
    """What the export must hold for the answers participant ``p`` gave."""
    lookup = manifest_methods(stimulus_dir)

    def image_id(url):
        return image_of(p.client, url)
    rankings, likert, seen = [], [], {}
    for st, body in p.given:
        t = st["trial"]
        if t["kind"] == "ranking" and t["part"] == 1:
            ident = lookup[image_id(t["reference"]["url"])][0]
            if ident in seen:  # the repeated trial is never exported
                continue
            seen[ident] = True
            for item, rank in zip(t["items"], body["ranks"]):
                rankings.append((p.public_id, ident, lookup[image_id(item["url"])][1],
                                 item["position"], rank, body["rt_ms"]))
        elif t["kind"] == "likert":
            methods = {lookup[image_id(i["url"])][1] for i in t["items"]}
            assert len(methods) == 1, "a Likert page shows one method"
            method = methods.pop()
            for sid, score in body["scores"].items():
                if sid != "attention":
                    likert.append((p.public_id, method, sid, score, body["rt_ms"]))
    return sorted(rankings), sorted(likert)


def test_full_study_is_exported_exactly(client, db_path, stimulus_dir):
    people = []
    for k in range(3):
        p = Participant(client, params={"PROLIFIC_PID": f"pp{k}", "STUDY_ID": "s1",
                                        "SESSION_ID": f"x{k}"})
        done = p.complete(ranker=seeded_ranker(k), scorer=seeded_scorer(k))
        assert done["phase"] == "done"
        people.append(p)
    tables = load_tables(str(db_path))
    assert list(tables["rankings"].columns[:7]) == [
        "participant", "trial", "identity", "method", "position", "rank", "rt_ms"]
    assert list(tables["likert"].columns[:5]) == ["participant", "method", "statement", "score", "rt_ms"]
    assert list(tables["participants"].columns[:6]) == [
        "participant", "status", "started_at", "completed_at", "age", "gender"]
    r, lk = tables["rankings"], tables["likert"]
    assert len(r) == 3 * 12 * 5 and len(lk) == 3 * 5 * 3
    for p in people:
        want_r, want_l = expected_rows(p, stimulus_dir)
        got_r = sorted(r[r.participant == p.public_id][
            ["participant", "identity", "method", "position", "rank", "rt_ms"]].itertuples(index=False, name=None))
        got_l = sorted(lk[lk.participant == p.public_id][
            ["participant", "method", "statement", "score", "rt_ms"]].itertuples(index=False, name=None))
        assert got_r == want_r
        assert got_l == want_l
        mine = r[r.participant == p.public_id]
        # one row per trial and method; trial numbers 1..12, each identity once
        assert sorted(mine.trial.unique()) == list(range(1, 13))
        assert all(sorted(g) == sorted(METHODS) for _, g in mine.groupby("trial").method)
        assert mine.groupby("identity").trial.nunique().eq(1).all()
    parts = tables["participants"]
    assert set(parts.status) == {"completed"}
    assert parts.prolific_pid.tolist() == ["pp0", "pp1", "pp2"]
    assert parts.prolific_session_id.tolist() == ["x0", "x1", "x2"]
    assert parts.attention_passed.all() and parts.retest_tau.notna().all()
    assert parts.started_at.str.match(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ$").all()


def test_retry_is_acknowledged_once_and_a_different_answer_refused(client, db_path):
    p = Participant(client)
    p.demographics()
    st = p.state()
    body = p.answer_body(st, ranks=[2, 1, 3, 5, 4])
    first = p.post("answers", body)
    assert first.status_code == 201 and first.get_json()["status"] == "stored"
    before = table_counts(db_path)
    again = p.post("answers", body)
    assert again.status_code == 200 and again.get_json()["status"] == "duplicate"
    other = dict(body, submission_id=uuid.uuid4().hex, ranks=[1, 2, 3, 4, 5])
    refused = p.post("answers", other)
    assert refused.status_code == 409 and "already answered" in refused.get_json()["error"]
    assert table_counts(db_path) == before
    con_ranks = load_tables(str(db_path), include_all=True)  # practice is not exported
    assert con_ranks["rankings"].empty
    # the first answer is what is stored
    import sqlite3
    con = sqlite3.connect(db_path)
    stored = [r for (r,) in con.execute(
        "select rank from rank_values join answers on answers.id = answer_id "
        "where trial_id = ? order by position", (body["trial_id"],))]
    con.close()
    assert stored == [2, 1, 3, 5, 4]


@pytest.fixture
def started(client):
    p = Participant(client)
    assert p.demographics(25, "male").status_code == 201
    return p


def bad_requests(p, other, third):
    st = p.state()
    good = p.answer_body(st)
    trial_id = st["trial"]["id"]
    third_st = third.state()
    yield "malformed JSON", p.client.post(
        "/s/pilot/api/answers", data="{not json", headers=dict(p.headers, **{"Content-Type": "application/json"})), 400, "JSON"
    yield "not an object", p.post("answers", [1, 2]), 400, "object"
    yield "missing field", p.post("answers", {k: v for k, v in good.items() if k != "rt_ms"}), 400, "rt_ms"
    yield "unknown field", p.post("answers", dict(good, extra=1)), 400, "extra"
    yield "bad submission id", p.post("answers", dict(good, submission_id="x")), 400, "submission_id"
    yield "ranks not a permutation", p.post("answers", dict(good, ranks=[1, 1, 2, 3, 4])), 422, "permutation"
    yield "ranks too short", p.post("answers", dict(good, ranks=[1, 2, 3, 4])), 422, "permutation"
    yield "ranks not integers", p.post("answers", dict(good, ranks=["1", 2, 3, 4, 5])), 400, "integers"
    yield "ranks and scores", p.post("answers", dict(good, scores={"like": 3})), 400, "either"
    yield "scores on a ranking trial", p.post("answers", {k: v for k, v in dict(good, scores={"like": 3}).items() if k != "ranks"}), 422, "ranking trial"
    yield "negative rt", p.post("answers", dict(good, rt_ms=-5)), 422, "rt_ms"
    yield "unknown trial", p.post("answers", dict(good, trial_id=10**9)), 404, "unknown trial"
    # #30: the same 404 as a trial that does not exist (existence is not told)
    yield "another participant's trial", p.post("answers", dict(good, trial_id=third_st["trial"]["id"])), 404, "unknown trial"
    fresh = p.client.application.test_client()  # no participant cookie
    yield "no token", fresh.post("/s/pilot/api/answers", json=good), 401, "token"
    yield "forged token", fresh.post("/s/pilot/api/answers", json=good, headers={"X-Participant-Token": "nope"}), 401, "unknown participant token"
    yield "oversized body", p.post("answers", dict(good, submission_id="a" * 20000)), 413, "larger than"
    yield "out of order", p.post("answers", dict(good, trial_id=trial_id + 1)), 409, "not the current trial"
    yield "completion too early", p.get("completion"), 409, "not finished"
    yield "demographics twice, different", p.post("demographics", {"age": 40, "gender": None}), 409, "already answered"
    yield "bad age", other.post("demographics", {"age": 7}), 422, "age"
    yield "bad gender", other.post("demographics", {"gender": "robot"}), 422, "gender"
    yield "answer before demographics", other.post("answers", dict(third.answer_body(third_st), trial_id=third_st["trial"]["id"] - third_st["total"])), 409, "demographics"
    yield "unknown study", p.client.get("/s/nostudy/api/state", headers=p.headers), 404, "no study"
    yield "consent not given", p.client.post("/s/pilot/api/participants", json={"consent": False}), 400, "consent"


def test_bad_requests_get_4xx_json_and_change_nothing(client, db_path, started):
    other, third = Participant(client), Participant(client)
    third.demographics()
    before = table_counts(db_path)
    seen = set()
    for name, response, status, words in bad_requests(started, other, third):
        body = response.get_json()
        assert response.status_code == status, (name, response.status_code, body)
        assert body and words.lower() in body["error"].lower(), (name, body)
        seen.add(name)
        assert table_counts(db_path) == before, name
    assert len(seen) == 24


def test_likert_validation(client, db_path):
    p = Participant(client)
    p.demographics()
    st = p.state()
    while st["phase"] != "likert":
        st = p.answer(st)
    good = p.answer_body(st)
    before = table_counts(db_path)
    for scores, words in [({"identity": 4}, "exactly"),
                          (dict(good["scores"], identity=6), "1..5"),
                          (dict(good["scores"], identity=0), "1..5"),
                          (dict(good["scores"], bogus=3), "unknown")]:
        r = p.post("answers", dict(good, scores=scores))
        assert r.status_code == 422 and words in r.get_json()["error"], r.get_json()
    r = p.post("answers", {k: v for k, v in dict(good, ranks=[1, 2, 3, 4, 5]).items() if k != "scores"})
    assert r.status_code == 422 and "Likert" in r.get_json()["error"]
    assert table_counts(db_path) == before


def test_resume_after_reload_starts_at_first_unanswered(client):
    p = Participant(client)
    p.demographics()
    st = p.state()
    for _ in range(5):
        st = p.answer(st)
    again = p.state()  # what a reloaded page gets
    assert again["trial"]["id"] == st["trial"]["id"]
    assert again["answered"] == 5
    answered = {body["trial_id"] for _, body in p.given}
    assert again["trial"]["id"] not in answered


def test_enrolment_answers_with_the_state_get_state_gives(client):
    p = Participant(client, params={"PROLIFIC_PID": "again", "SESSION_ID": "sess-again"})
    assert p.first_state == p.state()
    assert p.first_state["phase"] == "demographics"
    p.demographics()
    st = p.answer(p.state())
    # a second visit resumes: its enrolment reply is the resumed participant's state
    r = client.post("/s/pilot/api/participants",
                    json={"consent": True, "params": {"PROLIFIC_PID": "again",
                                                      "SESSION_ID": "sess-again"}})
    assert r.status_code == 201 and r.get_json()["resumed"] is True
    assert r.get_json()["next"] == st
    assert r.get_json()["next"]["answered"] == 1


def _wsgi_call(app, path, method="GET"):
    from werkzeug.test import EnvironBuilder

    env = EnvironBuilder(path=path, method=method).get_environ()
    got = {}
    body = app(env, lambda status, headers, exc_info=None: got.update(status=status,
                                                                     headers=headers))
    return body, got["status"], got["headers"]


def test_every_reply_carries_the_security_headers_once_and_memory_bodies_go_as_one_chunk(
        client, app):
    p = Participant(client)
    p.demographics()
    image = p.state()["trial"]["items"][0]["url"]
    for path in ("/s/pilot/", "/api/studies", "/s/pilot/api/state", "/s/pilot/api/nothing",
                 "/nowhere", image):
        body, status, headers = _wsgi_call(app, path)
        names = [name.lower() for name, _ in headers]
        for name in ("x-content-type-options", "referrer-policy", "x-frame-options"):
            assert names.count(name) == 1, (path, headers)
        if path == image:  # a file is streamed, not read into memory
            assert not isinstance(body, list)
            assert b"".join(body).startswith(b"\x89PNG")
            body.close()
        else:  # JSON and pages: one chunk, which Granian sends without calling back
            assert isinstance(body, list) and len(body) == 1 and body[0], path
    body, status, _ = _wsgi_call(app, "/s/pilot/", method="HEAD")
    assert status.startswith("200") and body == []


def test_decline_stores_nothing(client, db_path):
    before = table_counts(db_path)
    r = client.post("/s/pilot/consent", data={"choice": "decline", "PROLIFIC_PID": "zz"})
    assert r.status_code == 200 and b"Nothing about you has been stored" in r.data
    assert table_counts(db_path) == before
    assert "caristudy_pilot" not in (r.headers.get("Set-Cookie") or "")


def test_consent_form_sets_cookie_and_second_visit_resumes(client, db_path):
    r = client.post("/s/pilot/consent", data={"choice": "agree", "PROLIFIC_PID": "abc123",
                                              "STUDY_ID": "st", "SESSION_ID": "se"})
    assert r.status_code == 302 and r.headers["Location"].endswith("/s/pilot/run")
    st = client.get("/s/pilot/api/state").get_json()  # the cookie is the credential
    assert st["phase"] == "demographics"
    # a second visit (another browser) with the same PROLIFIC_PID and SESSION_ID
    # resumes the same participant (#30: the id alone does not)
    other = client.application.test_client()
    r2 = other.post("/s/pilot/consent", data={"choice": "agree", "PROLIFIC_PID": "abc123",
                                              "SESSION_ID": "se"})
    assert r2.status_code == 302
    assert other.get("/s/pilot/api/state").get_json()["participant"] == st["participant"]
    assert table_counts(db_path)["participants"] == 1


def test_second_visit_refused_when_configured(tmp_path, stimulus_dir, make_app):
    f = write_study(tmp_path, stimulus_dir, extra='repeat_visits = "refuse"')
    app = make_app({"DATABASE_URL": str(tmp_path / "r.db"), "STUDIES": [f],
                    "SESSION_COOKIE_SECURE": False})
    c = app.test_client()
    first = {"workerId": "W1", "assignmentId": "A1"}
    assert c.post("/s/pilot/api/participants", json={"consent": True, "params": first}).status_code == 201
    # a second session (another assignment, or none) is refused ...
    for params in ({"workerId": "W1"}, {"workerId": "W1", "assignmentId": "A2"}):
        r = c.post("/s/pilot/api/participants", json={"consent": True, "params": params})
        assert r.status_code == 409 and "already taken part" in r.get_json()["error"]
    page = c.post("/s/pilot/consent", data={"choice": "agree", "workerId": "W1"})
    assert page.status_code == 409 and b"already taken part" in page.data
    # ... the same session from another browser is not a second session (#30)
    r = c.post("/s/pilot/api/participants", json={"consent": True, "params": first})
    assert r.status_code == 201 and r.get_json()["resumed"] is True


def test_failed_attention_check_excludes(client, db_path):
    p = Participant(client)
    p.complete(scorer=lambda t: {s["id"]: (5 if s["id"] == "attention" else 3) for s in t["statements"]})
    parts = load_tables(str(db_path), include_all=True)["participants"]
    row = parts.iloc[0]
    assert row.status == "excluded" and not row.attention_passed
    assert "instructed-response" in row.excluded_reason
    assert load_tables(str(db_path))["rankings"].empty  # not exported by default
    code = p.get("completion").get_json()
    assert code["code"]  # an excluded participant still gets a completion code


def test_withdraw(client, db_path):
    p = Participant(client)
    p.demographics()
    st = p.answer(p.state())
    assert p.post("withdraw", {}).get_json()["status"] == "withdrawn"
    assert p.state()["phase"] == "withdrawn"
    r = p.post("answers", p.answer_body(st))
    assert r.status_code == 409
    tables = load_tables(str(db_path), include_all=True)
    assert tables["participants"].status.tolist() == ["withdrawn"]
    assert load_tables(str(db_path))["participants"].empty


def test_images_are_blinded(client, stimulus_dir):
    p = Participant(client)
    p.demographics()
    st = p.state()
    text = str(st)
    for m in METHODS + ("original",):
        assert m not in text.replace("participant", "")
    r = client.get(st["trial"]["items"][0]["url"])
    assert r.status_code == 200 and r.mimetype == "image/png"
    assert "Content-Disposition" not in r.headers
    assert client.get("/s/pilot/img/doesnotexist").status_code == 404
    assert client.get(f"/s/pilot/img/{p.public_id}/doesnotexist").status_code == 404


def test_completion_code_and_redirect(tmp_path, stimulus_dir, make_app):
    f = write_study(tmp_path, stimulus_dir, attention=False, extra=(
        'completion_code = "C0DE42"\n'
        'redirect_url = "https://app.prolific.com/submissions/complete?cc={code}"'))
    app = make_app({"DATABASE_URL": str(tmp_path / "c.db"), "STUDIES": [f],
                    "SESSION_COOKIE_SECURE": False})
    c = app.test_client()
    p = Participant(c)
    p.complete()
    info = p.get("completion").get_json()
    assert info["code"] == "C0DE42"
    assert info["redirect_url"] == "https://app.prolific.com/submissions/complete?cc=C0DE42"
    c.set_cookie("caristudy_pilot", p.token, path="/s/pilot")
    page = c.get("/s/pilot/done")
    assert b"C0DE42" in page.data and b"complete?cc=C0DE42" in page.data


def test_export_all_and_participant_columns(client, db_path, tmp_path):
    a, b = Participant(client), Participant(client)
    a.complete()
    b.demographics()
    b.answer(b.state())
    done = load_tables(str(db_path))
    everyone = load_tables(str(db_path), include_all=True)
    assert done["participants"].participant.tolist() == [a.public_id]
    assert set(everyone["participants"].status) == {"completed", "in_progress"}
    row = everyone["participants"].set_index("participant").loc[b.public_id]
    assert row.completed_at == "" and pd.isna(row.age)


def test_concurrent_copies_of_one_answer_store_one_row(app, db_path):
    import threading

    p = Participant(app.test_client())
    p.demographics()
    body = p.answer_body(p.state())
    codes = []

    def send():
        codes.append(app.test_client().post("/s/pilot/api/answers", json=body,
                                            headers=p.headers).status_code)

    threads = [threading.Thread(target=send) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes) == [200] * 7 + [201]
    assert table_counts(db_path)["answers"] == 1


def test_two_studies_side_by_side(tmp_path, stimulus_dir, make_app):
    a = write_study(tmp_path, stimulus_dir, slug="pilot")
    b = write_study(tmp_path, stimulus_dir, slug="second", attention=False)
    db = tmp_path / "two.db"
    app = make_app({"DATABASE_URL": str(db), "STUDIES": [a, b], "SESSION_COOKIE_SECURE": False})
    c = app.test_client()
    assert c.get("/api/studies").get_json() == {"studies": ["pilot", "second"]}
    p = Participant(app.test_client(), slug="pilot")
    q = Participant(app.test_client(), slug="second")
    assert q.state()["total"] == 18  # no repeated trial in the second study
    r = app.test_client().get("/s/second/api/state", headers=p.headers)
    assert r.status_code == 403 and "another study" in r.get_json()["error"]
    p.complete()
    q.complete()
    both = load_tables(str(db))
    assert set(both["participants"].study) == {"pilot", "second"}
    only = load_tables(str(db), study="second")
    assert only["participants"].participant.tolist() == [q.public_id]
    assert set(only["rankings"].participant) == {q.public_id}


def test_random_junk_never_gives_a_500(client, db_path):
    """Seeded junk in every field of every endpoint: always a 4xx JSON error, never a 500."""
    rng = np.random.default_rng(11)
    p = Participant(client)
    p.demographics()
    st = p.state()
    junk = [None, True, -1, 0, 2**70, 3.5, "", "x" * 300, [], [1, 2], {}, {"a": 1},
            [1, 2, 3, 4, 5], {"identity": 9}, "../../etc/passwd", "\u0000\u202e"]
    fields = ["trial_id", "submission_id", "rt_ms", "ranks", "scores", "age", "gender",
              "consent", "params", "extra"]
    before = table_counts(db_path)
    for _ in range(300):
        body = {f: junk[rng.integers(len(junk))] for f in fields if rng.random() < 0.5}
        if rng.random() < 0.5:
            body.setdefault("trial_id", st["trial"]["id"])
        path = ["answers", "demographics", "withdraw"][rng.integers(3)] if rng.random() < 0.9 else "participants"
        if path in ("withdraw", "participants"):
            body.pop("consent", None)  # a real withdrawal or enrolment is not junk
            path = "answers"
        r = p.post(path, body)
        if r.status_code < 400:  # only a harmless repeat of what is stored may pass
            assert r.get_json()["status"] == "duplicate", (path, body)
            continue
        assert r.status_code < 500, (path, body, r.status_code, r.get_json())
        assert "error" in r.get_json()
    for raw in (b"", b"[", b"\xff\xfe", b"null", b"1e999999"):
        r = client.post("/s/pilot/api/answers", data=raw, headers=dict(p.headers, **{"Content-Type": "application/json"}))
        assert 400 <= r.status_code < 500, (raw, r.status_code)
    assert table_counts(db_path) == before
