"""examples/paper.toml runs the paper's study (section 5.3) in the real study app.

Participants go through the Flask test client; the answers then go through
`caristudy analyze --db --paper`, which writes the replication table.
"""
import json
import random
from pathlib import Path

import pytest

from stimuli.config import load_config
from study_app import create_app
from study_app.study import load_study
from tests.analysis.conftest import run_cli
from tests.study_app.helpers import Participant, image_of
from tests.study_app.stimuli_factory import build_set, manifest_methods

PAPER = Path(__file__).resolve().parents[2] / "examples" / "paper.toml"
METHODS = {"edfm", "sela", "geo1", "geo2", "deep"}
# Table 1 of the paper.
TABLE_1 = {
    "geo1": {"curvature_eyes": 0.5, "curvature_nose": 0, "curvature_mouth": 0,
             "curvature_rest": 0, "curvature_full": 4, "proportion_eyes": 1,
             "proportion_nose": 0.5, "proportion_mouth": 0.75, "proportion_rest": 0,
             "proportion_full": 0.75, "k": 40},
    "geo2": {"curvature_eyes": 0, "curvature_nose": 0, "curvature_mouth": 3,
             "curvature_rest": 2, "curvature_full": 8, "proportion_eyes": 0,
             "proportion_nose": 1.75, "proportion_mouth": 0, "proportion_rest": 0,
             "proportion_full": 0, "k": 40},
}


@pytest.fixture(scope="module")
def stimuli(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("paper_stimuli"))


@pytest.fixture
def app(tmp_path, stimuli):
    return create_app({"DATABASE_URL": str(tmp_path / "paper.db"), "STUDIES": [PAPER],
                       "STIMULI": str(stimuli), "TESTING": True,
                       "SESSION_COOKIE_SECURE": False})


def test_paper_toml_loads_in_both_readers(stimuli):
    study = load_study(PAPER, stimuli=stimuli)
    assert study.slug == "paper" and set(study.methods) == METHODS and study.trials == 12
    assert not study.practice
    assert not study.attention.instructed_item and not study.attention.repeat_trial
    ex = study.exclusion
    assert not ex.attention_failed and not ex.straightlining
    assert ex.min_retest_tau is None and ex.speeder_median_rt_ms is None
    assert study.statement_ids == ["identity", "expected", "like"]
    build = load_config(PAPER)
    assert build.identities == 12 and build.render.yaw == 30.0
    assert build.render.cartoon.blur > 0 and build.render.cartoon.contrast > 0
    assert set(build.methods) == METHODS
    for method, table in TABLE_1.items():
        assert build.params[method] == pytest.approx(table), method


def test_a_participant_sees_12_ranking_and_5_likert_pages_only(app, stimuli):
    images = manifest_methods(stimuli)

    def image(url):
        return images[image_of(app, url)]  # the URL names are per participant (#30)

    p = Participant(app.test_client(), slug="paper")
    st = p.state()
    assert st["phase"] == "demographics" and st["total"] == 17
    assert p.demographics(31, "male").status_code == 201
    st = p.state()
    phases, seen_ids, likert_methods = [], [], []
    while st["phase"] in ("practice", "ranking", "likert"):
        phases.append(st["phase"])
        t = st["trial"]
        if t["kind"] == "ranking":
            ident, ref = image(t["reference"]["url"])
            assert ref == "original"
            shown = [image(item["url"]) for item in t["items"]]
            assert {i for i, _ in shown} == {ident}
            assert sorted(m for _, m in shown) == sorted(METHODS)
            seen_ids.append(ident)
        else:
            assert t["kind"] == "likert", t["kind"]
            assert [s["id"] for s in t["statements"]] == ["identity", "expected", "like"]
            shown = [image(item["url"]) for item in t["items"]]
            assert len({m for _, m in shown}) == 1 and len({i for i, _ in shown}) == 12
            likert_methods.append(shown[0][1])
        st = p.answer(st)
    assert phases == ["ranking"] * 12 + ["likert"] * 5
    assert len(set(seen_ids)) == 12                       # every face once, none repeated
    assert sorted(likert_methods) == sorted(METHODS)      # every method once
    assert st["phase"] == "done" and st["status"] == "completed"
    done = p.get("completion")
    assert done.status_code == 200 and len(done.get_json()["code"]) >= 6


def test_paper_study_answers_go_through_the_papers_analysis(app, stimuli, tmp_path):
    images = manifest_methods(stimuli)
    rng = random.Random(5)

    def ranker(trial):  # a taste for edfm, noise otherwise
        methods = [images[image_of(app, item["url"])][1] for item in trial["items"]]
        score = [rng.random() + (0.6 if m == "edfm" else 0) for m in methods]
        order = sorted(range(len(methods)), key=lambda i: -score[i])
        ranks = [0] * len(methods)
        for r, i in enumerate(order, 1):
            ranks[i] = r
        return ranks

    def scorer(trial):
        return {s["id"]: rng.randint(1, 5) for s in trial["statements"]}

    client = app.test_client()
    for _ in range(6):
        st = Participant(client, slug="paper").complete(ranker=ranker, scorer=scorer)
        assert st["phase"] == "done"
    db = tmp_path / "paper.db"
    out = tmp_path / "results"
    res = run_cli("analyze", "--db", db, "--out", out, "--paper", "--no-figures")
    assert res.returncode == 0, res.stderr
    assert "paper mode" in res.stdout
    stats = json.loads((out / "stats.json").read_text())
    assert stats["n_participants"] == 6 and stats["exclusions"]["n_excluded"] == 0
    assert stats["mode"]["posthoc_p"] == "p"
    assert len(stats["per_participant_top1"]["tests"]) == 6
    rep = stats["replication"]
    assert rep["this_n"] == {"participants": 6, "identities": 12, "methods": 5}
    assert sum(rep["summary"].values()) == sum(c["verdict"] is not None for c in rep["claims"])
    html = (out / "report.html").read_text()
    assert "Replication of the paper" in html and "paper mode" in html
