"""The pairwise trial type in the study app (issue #34): study file, plan, answers,
idempotency, export and the asap scheduler served from the stored answers."""
from __future__ import annotations

import csv
import json
import textwrap
import uuid

import pytest

from caristudy_common.errors import BadInput
from study_app.export import export as export_db, load_tables
from study_app.study import load_study

from .helpers import Participant, image_of
from .stimuli_factory import build_set, manifest_methods

METHODS = ("edfm", "sela", "geo1")


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("pw_set"), n_identities=2,
                     methods=("original",) + METHODS)


def pairwise_study(folder, stimuli, part1, *, slug="pw", extra=""):
    path = folder / f"{slug}.toml"
    path.write_text(textwrap.dedent(f"""
        slug = "{slug}"
        title = "Which caricature is better?"
        stimuli = "{stimuli}"
        methods = {list(METHODS)}
        seed = 5
        demographics = false
        statements = []
        {extra}

        [part1]
        """) + textwrap.dedent(part1))
    return path


def make(make_app, tmp_path, study):
    return make_app({"DATABASE_URL": str(tmp_path / "pw.db"), "STUDIES": [study],
                     "TESTING": True, "SESSION_COOKIE_SECURE": False})


#: the hand-checked truth of the tiny design: geo1 > edfm > sela for every identity
PREFERENCE = {"geo1": 3, "edfm": 2, "sela": 1}


def methods_of(client, trial):
    lookup = manifest_methods(client.application.extensions["caristudy"].study("pw").stimuli.root)
    return [lookup[image_of(client, it["url"])][1] for it in trial["items"]]


def test_study_file_checks(tmp_path, tiny_set):
    ok = load_study(pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\n'))
    assert ok.pairwise.design == "full" and ok.pairwise.pairs == 2 * 3   # 2 identities x 3 pairs
    assert not ok.practice and ok.design()["part1"]["task"] == "pairwise"
    with pytest.raises(BadInput, match="'pairs'.*required"):
        load_study(pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\ndesign = "random"\n'))
    with pytest.raises(BadInput, match="only 6 distinct pairs"):
        load_study(pairwise_study(tmp_path, tiny_set,
                                  'task = "pairwise"\ndesign = "random"\npairs = 7\n'))
    with pytest.raises(BadInput, match="design.*must be one of"):
        load_study(pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\ndesign = "best"\n'))
    with pytest.raises(BadInput, match="unknown key|not allowed|unknown"):
        load_study(pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\nparis = 3\n'))
    with pytest.raises(BadInput, match="'practice' applies to a ranking"):
        load_study(pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\n', extra="practice = true"))
    with pytest.raises(BadInput, match="apply to task = \"pairwise\" only"):
        load_study(pairwise_study(tmp_path, tiny_set, 'task = "ranking"\ndesign = "full"\n'))


def test_full_design_answers_export_and_hand_check(tmp_path, tiny_set, make_app):
    study = pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\nno_difference = true\n')
    app = make(make_app, tmp_path, study)
    client = app.test_client()
    shown = []
    people = [Participant(client, slug="pw") for _ in range(2)]
    for who in people:
        st = who.state()
        assert st["phase"] == "pairwise" and st["total"] == 6
        lefts = {}
        while st["phase"] == "pairwise":
            t = st["trial"]
            assert t["kind"] == "pairwise" and len(t["items"]) == 2 and t["reference"]
            assert t["no_difference"] is True
            left, right = methods_of(client, t)
            lefts[left] = lefts.get(left, 0) + 1
            chosen = 1 if PREFERENCE[left] > PREFERENCE[right] else 2
            if who is people[1] and t["number"] == 1:
                chosen = 0   # "no difference" once
            body = {"trial_id": t["id"], "submission_id": uuid.uuid4().hex, "rt_ms": 900 + t["number"],
                    "chosen": chosen}
            r = who.post("answers", body)
            assert r.status_code == 201, r.get_json()
            again = who.post("answers", body)          # a retry: acknowledged, not stored twice
            assert again.status_code == 200 and again.get_json()["status"] == "duplicate"
            shown.append((who.public_id, t["number"], left, right, chosen))
            st = r.get_json()["next"]
        assert st["phase"] == "done"
        # 6 pairs of 3 methods: each method is in 4 pairs, on the left twice (balanced)
        assert sorted(lefts.values()) == [2, 2, 2], lefts
    bad = people[0].post("answers", {"trial_id": 1, "submission_id": uuid.uuid4().hex,
                                     "rt_ms": 5, "chosen": 3})
    assert bad.status_code in (409, 422)
    out = tmp_path / "export"
    paths = export_db(tmp_path / "pw.db", out)
    rows = list(csv.DictReader(open(paths["pairwise"])))
    assert list(rows[0])[:7] == ["participant", "trial", "identity", "left", "right", "chosen", "rt_ms"]
    assert len(rows) == 12
    got = {(r["participant"], int(r["trial"])): r for r in rows}
    for pid, number, left, right, chosen in shown:
        r = got[(pid, number)]
        assert (r["left"], r["right"]) == (left, right)
        assert r["chosen"] == {1: left, 2: right, 0: ""}[chosen]
        assert int(r["rt_ms"]) == 900 + number
    package = json.loads((out / "datapackage.json").read_text())
    res = {r["name"]: r for r in package["resources"]}
    assert res["pairwise"]["schema"]["primaryKey"] == ["participant", "trial"]
    assert package["design"]["part1"] == {"task": "pairwise", "design": "full", "pairs": 6,
                                          "no_difference": True}
    # a study without no_difference refuses 0
    study2 = pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\ndesign = "random"\npairs = 2\n',
                            slug="pw2")
    app2 = make_app({"DATABASE_URL": str(tmp_path / "pw2.db"), "STUDIES": [study2],
                     "TESTING": True, "SESSION_COOKIE_SECURE": False})
    who = Participant(app2.test_client(), slug="pw2")
    st = who.state()
    r = who.post("answers", {"trial_id": st["trial"]["id"], "submission_id": uuid.uuid4().hex,
                             "rt_ms": 5, "chosen": 0})
    assert r.status_code == 422 and "no 'no difference'" in r.get_json()["error"]
    r = who.post("answers", {"trial_id": st["trial"]["id"], "submission_id": uuid.uuid4().hex,
                             "rt_ms": 5, "ranks": [1, 2]})
    assert r.status_code == 422


def test_asap_serves_from_stored_answers_and_rebuilds(tmp_path, tiny_set, make_app):
    study = pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\ndesign = "asap"\npairs = 4\n')
    app = make(make_app, tmp_path, study)
    client = app.test_client()
    scheduler = app.extensions["caristudy"].asap["pw"]
    people = [Participant(client, slug="pw") for _ in range(6)]
    firsts = [tuple(methods_of(client, p.first_state["trial"])) + (p.first_state["trial"]["id"],)
              for p in people]
    # 6 participants at once get the 6 distinct pairs of the first batch (2 identities x 3)
    lookup = manifest_methods(tiny_set)
    pairs_seen = {(lookup[image_of(client, p.first_state["trial"]["reference"]["url"])][0],
                   frozenset(f[:2])) for p, f in zip(people, firsts)}
    assert len(pairs_seen) == 6
    for who in people:
        st = who.state()
        while st["phase"] == "pairwise":
            left, right = methods_of(client, st["trial"])
            body = {"trial_id": st["trial"]["id"], "submission_id": uuid.uuid4().hex,
                    "rt_ms": 700, "chosen": 1 if PREFERENCE[left] > PREFERENCE[right] else 2}
            r = who.post("answers", body)
            assert r.status_code == 201, r.get_json()
            st = r.get_json()["next"]
        assert st["phase"] == "done"
    scheduler.rebuild()
    assert scheduler.version[0] == 24
    batch = list(scheduler.batch)
    # a fresh app on the same database rebuilds the same state from the stored answers
    app_b = make_app({"DATABASE_URL": str(tmp_path / "pw.db"), "STUDIES": [study],
                      "TESTING": True, "SESSION_COOKIE_SECURE": False})
    other = app_b.extensions["caristudy"].asap["pw"]
    assert other.version == scheduler.version and other.batch == batch
    rows = load_tables(tmp_path / "pw.db")["pairwise"]
    assert len(rows) == 24 and not rows.duplicated(["participant", "trial"]).any()


def test_default_texts_of_a_pairwise_study_speak_of_pairs(tmp_path, tiny_set):
    """A pairwise study's computed consent and debrief do not ask participants to rank."""
    study = load_study(pairwise_study(tmp_path, tiny_set, 'task = "pairwise"\n'))
    assert "compare pairs of computer-generated caricatures" in study.consent
    assert "rank" not in study.consent and "rankings" not in study.debrief
    assert "choices" in study.debrief
