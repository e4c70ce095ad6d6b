"""Flagged images (manifest status = flagged) and the study file's ``flagged`` key:
left out of trials by default, shown with "serve", their identity left out with
"drop-identity"; listed in the admin."""
from __future__ import annotations

import re

import pytest
from werkzeug.security import generate_password_hash

from caristudy_common.errors import BadInput
from study_app import load_study, load_tables, plan_participant
from study_app.constants import LIKERT, METHODS, RANKING

from .conftest import write_study
from .helpers import Participant, image_of
from .stimuli_factory import build_set, manifest_methods

FLAGGED_CELL = ("id03", "sela")
PASSWORD = "s3cret-enough"


@pytest.fixture(scope="module")
def flagged_dir(tmp_path_factory):
    return build_set(tmp_path_factory.mktemp("flagged_stimuli"), flagged=[FLAGGED_CELL])


@pytest.fixture(scope="module")
def flagged_id(flagged_dir):
    return next(i for i, cell in manifest_methods(flagged_dir).items() if cell == FLAGGED_CELL)


def _app(make_app, tmp_path, stimuli, extra=""):
    study = write_study(tmp_path, stimuli, extra=extra)
    return make_app({"DATABASE_URL": str(tmp_path / "study.db"), "STUDIES": [study],
                     "TESTING": True, "SESSION_COOKIE_SECURE": False,
                     "ADMIN_PASSWORD_HASH": generate_password_hash(PASSWORD)})


def _run(app, n, images):
    """``n`` participants through the API; every page's (kind, identity/method, cells)."""
    pages = []
    client = app.test_client()
    for _ in range(n):
        p = Participant(client)
        st = p.state()
        assert p.demographics(30, "female").status_code == 201
        st = p.state()
        while st["phase"] in ("practice", "ranking", "likert"):
            t = st["trial"]
            cells = [images[image_of(app, item["url"])] for item in t["items"]]
            if t["kind"] != "likert":
                cells.append(images[image_of(app, t["reference"]["url"])])
            pages.append((t["kind"], cells, [item["url"] for item in t["items"]]))
            st = p.answer(st)
        assert st["status"] == "completed"
    return pages


def _url_of(app, url, image_id):
    """The URL image ``image_id`` would have for the participant of ``url``
    (made with the server's key, as no participant can)."""
    from study_app.blinding import image_tag

    slug, _, participant = url.split("/")[2:5]
    tag = image_tag(app.extensions["caristudy"].blinding_key, slug, participant, image_id)
    return f"/s/{slug}/img/{participant}/{tag}"


def _instructions(app):
    client = app.test_client()
    client.set_cookie("caristudy_pilot", "any")  # the page itself needs no valid token
    html = client.get("/s/pilot/run").get_data(as_text=True)
    return html[html.index('id="instructions"'):html.index('id="ranking"')]


def _login(client):
    page = client.get("/admin/login").get_data(as_text=True)
    csrf = re.search(r'name="csrf" value="([^"]+)"', page).group(1)
    assert client.post("/admin/login", data={"csrf": csrf, "password": PASSWORD}).status_code == 302


def test_by_default_a_flagged_image_reaches_no_participant(tmp_path, flagged_dir, flagged_id,
                                                           make_app):
    app = _app(make_app, tmp_path, flagged_dir)
    images = manifest_methods(flagged_dir)
    pages = _run(app, 3, images)
    ident, method = FLAGGED_CELL
    assert all(FLAGGED_CELL not in cells for _, cells, _ in pages)
    rankings = [cells for kind, cells, _ in pages if kind in ("ranking", "practice")
                if cells[-1][0] == ident]
    assert rankings and all(sorted(m for _, m in c[:-1]) == sorted(set(METHODS) - {method})
                            for c in rankings)
    likert = [cells for kind, cells, _ in pages if kind == "likert" and cells[0][1] == method]
    assert len(likert) == 3 and all(len(c) == 11 and ident not in {i for i, _ in c}
                                    for c in likert)
    # the image URL refuses it; the others are served
    client = app.test_client()
    assert client.get(_url_of(app, pages[0][2][0], flagged_id)).status_code == 404
    assert client.get(pages[0][2][0]).status_code == 200
    # the export has one row per shown method: 4 for the flagged identity's trials
    tables = load_tables(app.extensions["caristudy"].db)
    rk = tables["rankings"]
    sizes = rk.groupby(["participant", "trial", "identity"]).size()
    assert set(sizes.xs(ident, level="identity")) == {4}
    assert set(sizes.drop(ident, level="identity")) == {5}
    assert method not in set(rk.loc[rk.identity == ident, "method"])
    assert sorted(rk.loc[rk.identity == ident].groupby("participant")["rank"]
                  .apply(sorted).iloc[0]) == [1, 2, 3, 4]
    lk = tables["likert"]
    assert set(lk.method) == set(METHODS) and len(lk) == 3 * 5 * 3
    # the admin lists it, with its figures, and still previews it
    _login(client)
    dash = client.get("/admin/").get_data(as_text=True)
    assert "Flagged images" in dash and "flipped_area_fraction 0.034" in dash
    row = re.search(r"<tr><td>id03</td><td>sela</td>.*?</tr>", dash, re.S)
    assert row and flagged_id in row.group(0) and ">no<" in row.group(0).replace(" ", "")
    stim = client.get("/admin/pilot/stimuli").get_data(as_text=True)
    assert "flagged, not shown" in stim
    assert client.get(f"/admin/pilot/img/{flagged_id}").status_code == 200
    assert "some faces have fewer" in _instructions(app)


def test_a_ranking_trial_with_fewer_items_takes_only_their_ranks(tmp_path, flagged_dir, make_app):
    app = _app(make_app, tmp_path, flagged_dir)
    images = manifest_methods(flagged_dir)
    p = Participant(app.test_client())
    assert p.demographics().status_code == 201
    st = p.state()
    while images[image_of(app, st["trial"]["reference"]["url"])][0] != FLAGGED_CELL[0]:
        st = p.answer(st)
    t = st["trial"]
    assert len(t["items"]) == 4 and [i["position"] for i in t["items"]] == [1, 2, 3, 4]
    for ranks in ([1, 2, 3, 4, 5], [1, 2, 3], [1, 2, 3, 5]):
        r = p.post("answers", p.answer_body(st, ranks=ranks))
        assert r.status_code == 422 and "permutation of 1..4" in r.get_json()["error"], ranks
    assert p.post("answers", p.answer_body(st, ranks=[4, 2, 1, 3])).status_code == 201


def test_serve_shows_flagged_images(tmp_path, flagged_dir, flagged_id, make_app):
    app = _app(make_app, tmp_path, flagged_dir, extra='flagged = "serve"')
    pages = _run(app, 2, manifest_methods(flagged_dir))
    # every trial of the flagged identity shows it: one per participant, plus the
    # repeated trial when the participant's keyed plan repeats that identity
    flagged_trials = [cells for kind, cells, _ in pages
                      if kind == "ranking" and cells[-1][0] == FLAGGED_CELL[0]]
    assert len(flagged_trials) >= 2 and all(FLAGGED_CELL in c for c in flagged_trials)
    assert sum(FLAGGED_CELL in cells for kind, cells, _ in pages if kind == "likert") == 2
    assert all(len(cells) == 6 for kind, cells, _ in pages if kind == "ranking")
    client = app.test_client()
    assert client.get(_url_of(app, pages[0][2][0], flagged_id)).status_code == 200
    _login(client)
    row = re.search(r"<tr><td>id03</td><td>sela</td>.*?</tr>",
                    client.get("/admin/").get_data(as_text=True), re.S)
    assert row and ">yes<" in row.group(0).replace(" ", "")


def test_drop_identity_leaves_the_identity_out(tmp_path, flagged_dir, flagged_id, make_app):
    with pytest.raises(BadInput, match="1 more left out for flagged images"):
        load_study(write_study(tmp_path, flagged_dir, extra='flagged = "drop-identity"'))
    extra = 'flagged = "drop-identity"\ntrials = 11'
    study = load_study(write_study(tmp_path, flagged_dir, extra=extra))
    assert FLAGGED_CELL[0] not in study.identities and len(study.identities) == 11
    app = _app(make_app, tmp_path, flagged_dir, extra=extra)
    pages = _run(app, 2, manifest_methods(flagged_dir))
    assert all(FLAGGED_CELL[0] not in {i for i, _ in cells} for _, cells, _ in pages)
    assert all(len(cells) == 6 for kind, cells, _ in pages if kind != "likert")
    assert all(len(cells) == 11 for kind, cells, _ in pages if kind == "likert")
    assert app.test_client().get(_url_of(app, pages[0][2][0], flagged_id)).status_code == 404
    assert "fewer" not in _instructions(app) and "worst (5)" in _instructions(app)
    with pytest.raises(BadInput, match="'id03' is left out with flagged = 'drop-identity'"):
        load_study(write_study(tmp_path, flagged_dir,
                               extra=extra + '\nidentities = ["id01", "id03"]\n'))


def test_an_identity_with_too_few_unflagged_caricatures_is_left_out(tmp_path):
    cells = [("id05", m) for m in ("edfm", "sela", "geo1", "geo2")] + [("id07", "original")]
    folder = build_set(tmp_path / "set", flagged=cells)
    study = load_study(write_study(tmp_path, folder, extra="trials = 10"))
    assert dict(study.left_out).keys() == {"id05", "id07"}
    assert "only 1 unflagged caricature" in dict(study.left_out)["id05"]
    for seq in range(3):
        plan = plan_participant(study, seq)
        shown = {(img.identity, img.method) for t in plan.trials for _, img in t.items}
        assert not shown & {(i, m) for i in ("id05", "id07") for m in METHODS + ("original",)}
        assert [len(t.items) for t in plan.trials if t.kind == RANKING] == [6] * 10
        assert [len(t.items) for t in plan.trials if t.kind == LIKERT] == [10] * 5


def test_bad_flagged_value_is_refused(tmp_path, flagged_dir):
    with pytest.raises(BadInput, match="flagged must be one of 'omit', 'serve', 'drop-identity', "
                                       "got 'hide'"):
        load_study(write_study(tmp_path, flagged_dir, extra='flagged = "hide"'))

