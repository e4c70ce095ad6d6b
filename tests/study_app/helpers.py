"""Driving the participant API from tests (Flask test client)."""
from __future__ import annotations

import sqlite3
import uuid


class Participant:
    """One participant going through the API with a test client."""

    def __init__(self, client, slug="pilot", params=None):
        self.client = client
        self.slug = slug
        r = client.post(f"/s/{slug}/api/participants", json={"consent": True, "params": params or {}})
        assert r.status_code == 201, r.get_json()
        self.token = r.get_json()["token"]
        self.public_id = r.get_json()["participant"]
        self.first_state = r.get_json()["next"]  # enrolment answers with the first page
        self.given = []  # (trial state, body) of every stored answer

    @property
    def headers(self):
        return {"X-Participant-Token": self.token}

    def get(self, path):
        return self.client.get(f"/s/{self.slug}/api/{path}", headers=self.headers)

    def post(self, path, body=None, **kw):
        return self.client.post(f"/s/{self.slug}/api/{path}", headers=self.headers,
                                json=body, **kw)

    def state(self):
        r = self.get("state")
        assert r.status_code == 200, r.get_json()
        return r.get_json()

    def demographics(self, age=None, gender=None):
        return self.post("demographics", {"age": age, "gender": gender})

    def answer_body(self, st, ranks=None, scores=None, rt_ms=1234):
        t = st["trial"]
        body = {"trial_id": t["id"], "submission_id": uuid.uuid4().hex, "rt_ms": rt_ms}
        if t["kind"] == "likert":
            body["scores"] = scores or {s["id"]: (2 if s["id"] == "attention" else 4)
                                        for s in t["statements"]}
        else:
            body["ranks"] = ranks or list(range(1, len(t["items"]) + 1))
        return body

    def answer(self, st, **kw):
        body = self.answer_body(st, **kw)
        r = self.post("answers", body)
        assert r.status_code == 201, r.get_json()
        self.given.append((st, body))
        return r.get_json()["next"]

    def complete(self, ranker=None, scorer=None):
        st = self.state()
        if st["phase"] == "demographics":
            assert self.demographics(30, "female").status_code == 201
            st = self.state()
        while st["phase"] in ("practice", "ranking", "likert"):
            t = st["trial"]
            kw = {}
            if t["kind"] != "likert" and ranker:
                kw["ranks"] = ranker(t)
            if t["kind"] == "likert" and scorer:
                kw["scores"] = scorer(t)
            st = self.answer(st, **kw)
        return st


def table_counts(db_path) -> dict:
    """Row counts of every table (to check that a refused request changed nothing)."""
    con = sqlite3.connect(db_path)
    try:
        names = [r[0] for r in con.execute(
            "select name from sqlite_master where type='table' and name not like 'sqlite_%'")]
        out = {n: con.execute(f"select count(*) from {n}").fetchone()[0] for n in names}
        out["progress"] = con.execute("select coalesce(sum(progress), 0) from participants").fetchone()[0]
        out["status"] = sorted(r[0] for r in con.execute("select status from participants"))
        return out
    finally:
        con.close()


def image_of(client_or_app, url: str) -> str:
    """The image id behind a participant's image URL, as the experimenter (who
    holds the blinding key) finds it: the participant never can."""
    from study_app.blinding import image_of_url

    app = getattr(client_or_app, "application", client_or_app)
    state = app.extensions["caristudy"]
    slug = url.split("/s/", 1)[1].split("/", 1)[0]
    return image_of_url(state.blinding_key, url, state.study(slug).stimuli.images)
