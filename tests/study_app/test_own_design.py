"""A lab's own study design (issue #29, items 3 and 4): free method ids and
2-8 methods a page, no reference face, free statements (or none), a scale of
2-11 points, texts from the study file, and the export's datapackage.json.

Each of these fails on the code before #29: it refused any method id but the
paper's five, any statement id but its three, any score above 5, and wrote
no data package.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
import textwrap

import pytest

from caristudy_common.errors import BadInput
from study_app import load_tables
from study_app.design import plan_participant, williams_square
from study_app.export import export
from study_app.study import load_study

from ..helpers import CLI
from .helpers import Participant
from .stimuli_factory import build_set, manifest_methods

#: the paper's five and three of the lab's own: 8 methods, the most a page takes
OWN_METHODS = ("edfm", "sela", "geo1", "geo2", "deep", "scale2", "blender", "geo_soft")
LABELS = {"scale2": "Scale x2", "blender": "Blender", "geo_soft": "Geo (soft)"}


@pytest.fixture(scope="module")
def own_set(tmp_path_factory):
    """4 identities x (original + 8 methods), with methods.json."""
    return build_set(tmp_path_factory.mktemp("own_set"), n_identities=4,
                     methods=("original",) + OWN_METHODS, labels=LABELS)


def own_study(folder, stimuli, body="", *, name="own", top=""):
    """A study file of the lab's own design; ``top`` goes before any table."""
    text = textwrap.dedent(f"""
        slug = "{name}"
        title = "Our own caricature study"
        stimuli = "{stimuli}"
        seed = 3
        demographics = false
        practice = false
        """) + textwrap.dedent(top) + textwrap.dedent(body)
    path = folder / f"{name}.toml"
    path.write_text(text)
    return path


EIGHT_ON_SEVEN = """
    methods = ["edfm", "sela", "geo1", "geo2", "deep", "scale2", "blender", "geo_soft"]
    reference = false
    trials = 3

    [method.scale2]
    callable = "lab_methods.scale2:caricaturize"
    label = "Scale x2"

    [scale]
    points = 7
    labels = ["Strongly disagree", "Strongly agree"]

    [[statements]]
    id = "realism"
    text = "They look like real people"

    [[statements]]
    id = "charm"
    text = "They are charming"
    """


@pytest.fixture
def own_app(tmp_path, own_set, make_app):
    path = own_study(tmp_path, own_set, EIGHT_ON_SEVEN)
    app = make_app({"DATABASE_URL": str(tmp_path / "own.db"), "STUDIES": [path],
                    "TESTING": True, "SESSION_COOKIE_SECURE": False})
    return app, path, tmp_path / "own.db"


def image_id(url):
    return url.rsplit("/", 1)[1]


# ------------------------------------------------------------ study file
def test_own_design_is_read(tmp_path, own_set):
    study = load_study(own_study(tmp_path, own_set, EIGHT_ON_SEVEN))
    assert study.methods == OWN_METHODS
    assert study.reference is False
    assert study.statements == (("realism", "They look like real people"),
                                ("charm", "They are charming"))
    assert study.scale.points == 7 and study.scale.max == 7
    assert study.scale.point_labels == ["Strongly disagree", "2", "3", "4", "5", "6",
                                        "Strongly agree"]
    # the instructed item's default wording names the instructed answer's label
    assert "\u201c2\u201d" in study.attention.instructed_text
    assert study.method_label("scale2") == "Scale x2" and study.method_label("edfm") == "EDFM"
    # nothing participant-facing describes the paper's design
    assert "five" not in study.debrief and "8 computer methods" in study.debrief


def test_omitted_statements_are_the_papers_and_an_empty_list_is_none(tmp_path, own_set):
    paper = load_study(own_study(tmp_path, own_set, name="a"))
    assert paper.statement_ids == ["identity", "expected", "like"]
    assert paper.scale.points == 5 and paper.scale.labels[0] == "Strongly disagree"
    none = load_study(own_study(tmp_path, own_set, top="statements = []\n", name="b"))
    assert none.statements == () and not none.has_likert
    kinds = {t.kind for t in plan_participant(none, 0).trials}
    assert kinds == {"ranking"}  # no Part 2


@pytest.mark.parametrize("top, body, words", [
    ('methods = ["edfm", "Scale2"]', "", r"'methods' entry 'Scale2' must match"),
    ('methods = ["edfm", "sela", "geo1", "geo2", "deep", "scale2", "blender", "geo_soft", '
     '"extra"]', "", r"'methods' must have 2 to 8 ids .* got 9"),
    ('methods = ["edfm"]', "", r"'methods' must have 2 to 8 ids"),
    ('methods = ["edfm", "edfm", "sela"]', "", r"'methods' lists edfm more than once"),
    ('methods = ["edfm", "original"]', "", r"'methods' lists 'original'"),
    ('methods = ["edfm", "cubism"]', "", r"'methods' 'cubism' have no images"),
    ("", "[scale]\npoints = 12\nlabels = ['a', 'b']\n", r"\[scale\]: 'points' must be in 2..11"),
    ("", "[scale]\npoints = 1\nlabels = ['a', 'b']\n", r"\[scale\]: 'points' must be in 2..11"),
    ("", "[scale]\npoints = 7\nlabels = ['a', 'b', 'c']\n",
     r"\[scale\]: 'labels' must have 2 \(the ends\) or 7"),
    ("", "[scale]\npoints = 7\n", r"\[scale\]: 'labels' is required with points = 7"),
    ("", "[scale]\npoints = 7\nlabels = ['a', '']\n", r"\[scale\]: 'labels' entries"),
    ("", "[scale]\nsteps = 7\n", r"\[scale\]: unknown key\(s\) 'steps'"),
    ("", "[[statements]]\nid = 'Realism'\ntext = 'x'\n", r"statement id 'Realism' must match"),
    ("", "[[statements]]\nid = 'realism'\n", r"'text' of statement 'realism' is required"),
    ("", "[[statements]]\nid = 'attention'\ntext = 'x'\n", r"'attention' is reserved"),
    ("", "".join(f"[[statements]]\nid = 's{i}'\ntext = 'x'\n" for i in range(11)),
     r"'statements' has 11 entries, at most 10"),
    ("", "[[statements]]\nid = 'a'\ntext = 'x'\n[[statements]]\nid = 'a'\ntext = 'y'\n",
     r"statement id\(s\) a repeat"),
    ("", "[scale]\npoints = 3\nlabels = ['no', 'yes']\n[attention]\ninstructed_answer = 4\n",
     r"\[attention\]: instructed_answer must be in 1..3"),
    ("statements = []", "[attention]\ninstructed_item = true\n",
     r"instructed_item needs a Likert part"),
    ("reference = 'no'", "", r"'reference' must be bool"),
    ("", "[texts]\nintro = 'x'\n", r"\[texts\]: unknown key\(s\) 'intro'"),
    ("", "[texts]\nranking_task = 'Rank {count}'\n", r"'ranking_task' may use only"),
])
def test_ill_formed_designs_are_refused_naming_the_key(tmp_path, own_set, top, body, words):
    with pytest.raises(BadInput, match=words):
        load_study(own_study(tmp_path, own_set, body, top=top + "\n"))


def test_cli_exits_2_naming_the_key(tmp_path, own_set):
    bad = own_study(tmp_path, own_set, "[scale]\npoints = 12\nlabels = ['a', 'b']\n")
    r = subprocess.run(CLI + ["serve", "--study", str(bad), "--db", str(tmp_path / "d.db")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "'points' must be in 2..11" in r.stderr and "Traceback" not in r.stderr


def test_a_study_without_the_reference_needs_no_original_images(tmp_path):
    stimuli = build_set(tmp_path / "set", n_identities=3, methods=("scale2", "blender", "edfm"))
    study = load_study(own_study(tmp_path, stimuli, top='methods = ["scale2", "blender", "edfm"]\n'
                                                        "reference = false\n"))
    assert study.trials == 3
    with pytest.raises(BadInput, match="lacks images|have images for all of original"):
        load_study(own_study(tmp_path, stimuli, top='methods = ["scale2", "blender"]\n',
                             name="withref"))


# ------------------------------------------------------------------ plans
@pytest.mark.parametrize("k", [2, 3, 6, 7, 8])
def test_positions_and_part2_orders_are_balanced_for_any_number_of_methods(tmp_path, k):
    methods = ("edfm", "sela", "geo1", "geo2", "deep", "scale2", "blender", "geo_soft")[:k]
    rows = len(williams_square(k))  # k rows when k is even, 2k when odd
    stimuli = build_set(tmp_path / "set", n_identities=rows, methods=("original",) + methods,
                        size=32)
    study = load_study(own_study(tmp_path, stimuli, top=f"methods = {list(methods)}\n"
                                                        f"trials = {rows}\n"))
    # within a participant: over the square's rows, each method at each position equally often
    plan = plan_participant(study, 5)
    counts = {}
    for t in plan.trials:
        if t.kind == "ranking":
            for pos, img in t.items:
                if pos:
                    counts[(img.method, pos)] = counts.get((img.method, pos), 0) + 1
    assert set(counts.values()) == {rows // k} and len(counts) == k * k
    # across participants: each method on each Part 2 page equally often
    pages = {}
    for seq in range(rows):
        likert = [t for t in plan_participant(study, seq).trials if t.kind == "likert"]
        assert len(likert) == k
        for page, t in enumerate(likert):
            pages[(t.method, page)] = pages.get((t.method, page), 0) + 1
    assert set(pages.values()) == {rows // k} and len(pages) == k * k


# -------------------------------------------------------------------- API
def test_eight_methods_seven_points_custom_statements_through_the_api(own_app, own_set):
    app, path, db = own_app
    client = app.test_client()
    p = Participant(client, slug="own")
    st = p.first_state
    lookup = manifest_methods(own_set)
    ranking_pages = 0
    while st["phase"] == "ranking":
        t = st["trial"]
        assert t["reference"] is None  # reference = false
        assert len(t["items"]) == 8
        assert sorted(lookup[image_id(i["url"])][1] for i in t["items"]) == sorted(OWN_METHODS)
        bad = p.post("answers", p.answer_body(st, ranks=[1, 2, 3, 4, 5, 6, 7, 9]))
        assert bad.status_code == 422 and "1..8" in bad.get_json()["error"]
        st = p.answer(st, ranks=[8, 7, 6, 5, 4, 3, 2, 1])
        ranking_pages += 1
    assert ranking_pages == 3
    likert_pages = 0
    while st["phase"] == "likert":
        t = st["trial"]
        assert [s["id"] for s in t["statements"]] == ["realism", "charm"]
        assert t["scale"] == {"points": 7, "labels": ["Strongly disagree", "2", "3", "4", "5",
                                                      "6", "Strongly agree"]}
        r = p.post("answers", p.answer_body(st, scores={"realism": 8, "charm": 1}))
        assert r.status_code == 422 and "1..7" in r.get_json()["error"]
        r = p.post("answers", p.answer_body(st, scores={"identity": 3, "charm": 1}))
        assert r.status_code == 422  # the paper's statement is not this study's
        st = p.answer(st, scores={"realism": 7, "charm": 1 + likert_pages % 7})
        likert_pages += 1
    assert likert_pages == 8 and st["phase"] == "done"
    tables = load_tables(str(db))
    assert sorted(tables["rankings"].method.unique()) == sorted(OWN_METHODS)
    assert set(tables["rankings"]["rank"]) == set(range(1, 9))
    lk = tables["likert"]
    assert sorted(lk.statement.unique()) == ["charm", "realism"]
    assert (lk[lk.statement == "realism"].score == 7).all()


def test_the_run_page_has_no_hard_coded_counts(own_app):
    app, _, _ = own_app
    client = app.test_client()
    r = client.post("/s/own/consent", data={"choice": "agree"})
    assert r.status_code == 302
    html = client.get("/s/own/run").get_data(as_text=True)
    assert "twelve" not in html and "five" not in html
    assert 'data-parts="2"' in html
    assert json.loads(html.split("data-likert-labels='")[1].split("'")[0])[-1] == "Strongly agree"


# ------------------------------------------------------------------ export
def _complete(client, slug, n=2):
    for k in range(n):
        p = Participant(client, slug=slug, params={"PROLIFIC_PID": f"p{slug}{k}"})
        p.complete(ranker=lambda t: list(range(len(t["items"]), 0, -1)),
                   scorer=lambda t: {s["id"]: 2 if s["id"] == "attention" else
                                     len(t["items"]) % t["scale"]["points"] + 1
                                     for s in t["statements"]})


def test_export_writes_a_valid_data_package_with_the_design(own_app, own_set, tmp_path):
    frictionless = pytest.importorskip("frictionless")
    app, path, db = own_app
    _complete(app.test_client(), "own")
    paths = export(str(db), tmp_path / "out")
    package = json.loads(paths["datapackage"].read_text())
    report = frictionless.validate(str(paths["datapackage"]))
    assert report.valid, report.flatten(["rowNumber", "fieldName", "type", "note"])
    assert package["profile"] == "tabular-data-package"
    assert [r["path"] for r in package["resources"]] == ["rankings.csv", "likert.csv",
                                                         "participants.csv"]
    design = package["design"]
    assert design["study_digest"] == "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()
    assert [m["id"] for m in design["methods"]] == list(OWN_METHODS)
    scale2 = design["methods"][OWN_METHODS.index("scale2")]
    assert scale2["label"] == "Scale x2" and scale2["source"] == "plugin"
    assert scale2["params"] == {"strength": 2.0}
    assert design["methods"][0] == {"id": "edfm", "label": "EDFM", "source": "builtin",
                                    "base": "edfm", "params": {"factor": 1.5}}
    assert design["reference"] is False and design["trials"] == 3
    assert design["statements"] == [{"id": "realism", "text": "They look like real people"},
                                    {"id": "charm", "text": "They are charming"}]
    assert design["scale"] == {"points": 7, "min": 1, "max": 7,
                               "labels": ["Strongly disagree", "Strongly agree"]}
    fields = {f["name"]: f for r in package["resources"] if r["name"] == "likert"
              for f in r["schema"]["fields"]}
    assert fields["score"]["constraints"] == {"minimum": 1, "maximum": 7}


def test_a_score_outside_the_declared_scale_makes_the_package_invalid(own_app, tmp_path):
    """The schema's constraints are checked: the validation can fail."""
    frictionless = pytest.importorskip("frictionless")
    app, _, db = own_app
    _complete(app.test_client(), "own", n=1)
    paths = export(str(db), tmp_path / "out")
    text = paths["likert"].read_text().splitlines()
    head = text[0].split(",")
    row = text[1].split(",")
    row[head.index("score")] = "8"
    paths["likert"].write_text("\n".join([text[0], ",".join(row)] + text[2:]) + "\n")
    assert not frictionless.validate(str(paths["datapackage"])).valid


def test_the_papers_export_gains_only_the_package(client, db_path, tmp_path, stimulus_dir):
    """The pilot study (the paper's design): the CSVs are what write_csvs always
    wrote, and datapackage.json is the one new file, with the paper's design."""
    frictionless = pytest.importorskip("frictionless")
    from study_app.export import load_tables as tables_of, to_csv
    _complete(client, "pilot", n=2)
    paths = export(str(db_path), tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "datapackage.json", "likert.csv", "participants.csv", "rankings.csv"]
    tables = tables_of(str(db_path))
    for name in ("rankings", "likert", "participants"):
        assert paths[name].read_text() == to_csv(tables[name])
    assert frictionless.validate(str(paths["datapackage"])).valid
    design = json.loads(paths["datapackage"].read_text())["design"]
    assert [m["id"] for m in design["methods"]] == ["edfm", "sela", "geo1", "geo2", "deep"]
    assert [m["label"] for m in design["methods"]] == ["EDFM", "Sela", "Geo.1", "Geo.2", "Deep"]
    assert design["scale"]["points"] == 5 and design["reference"] is True
    assert [s["id"] for s in design["statements"]] == ["identity", "expected", "like"]


def test_cli_export_writes_the_package(own_app, tmp_path):
    app, _, db = own_app
    _complete(app.test_client(), "own", n=1)
    r = subprocess.run(CLI + ["export", "--db", str(db), "--out", str(tmp_path / "cli")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "datapackage.json: data package" in r.stdout and "no design" not in r.stdout
    assert json.loads((tmp_path / "cli" / "datapackage.json").read_text())["design"][
        "study"] == "own"


# --------------------------------------------------------------- simulator
def test_the_simulator_takes_an_own_design_through_the_live_server(tmp_path, own_set):
    from analysis.preference import PreferenceModel
    from caristudy.simulator import run

    from .live import LiveServer

    path = own_study(tmp_path, own_set, EIGHT_ON_SEVEN + "\n[attention]\ninstructed_item = true\n")
    db = tmp_path / "sim.db"
    server = LiveServer(path, db, workers=1).start()
    try:
        summary = run(server.url + "/s/own/", participants=4, concurrency=2, seed=5,
                      model=PreferenceModel.planted("geo2", strength=4.0), stimuli=own_set)
    finally:
        server.stop()
    assert summary["errors"] == []
    assert summary["completed"] == 4
    assert summary["answers_acknowledged"] == 4 * (3 + 8)  # 3 rankings of 8, 8 Likert pages
    tables = load_tables(str(db))
    assert sorted(tables["rankings"].method.unique()) == sorted(OWN_METHODS)
    assert set(tables["rankings"]["rank"]) == set(range(1, 9))
    lk = tables["likert"]
    assert sorted(lk.statement.unique()) == ["charm", "realism"] and len(lk) == 4 * 8 * 2
    assert lk.score.between(1, 7).all()
    # the scores use the 7-point range, not the paper's 1..5 (measured: 9 of 64 above 5;
    # the bound leaves a margin of 7)
    assert (lk.score > 5).sum() >= 2
    people = tables["participants"]
    assert people.attention_passed.all()  # the instructed answer (2) is on the scale


def test_an_export_of_two_studies_gives_each_design(tmp_path, own_set, stimulus_dir, make_app):
    frictionless = pytest.importorskip("frictionless")
    from .conftest import write_study
    own = own_study(tmp_path, own_set, EIGHT_ON_SEVEN)
    pilot = write_study(tmp_path, stimulus_dir)
    db = tmp_path / "two.db"
    app = make_app({"DATABASE_URL": str(db), "STUDIES": [own, pilot], "TESTING": True,
                    "SESSION_COOKIE_SECURE": False})
    _complete(app.test_client(), "own", n=1)
    _complete(app.test_client(), "pilot", n=1)
    both = export(str(db), tmp_path / "both", include_all=True)
    package = json.loads(both["datapackage"].read_text())
    assert "design" not in package and sorted(package["designs"]) == ["own", "pilot"]
    assert frictionless.validate(str(both["datapackage"])).valid
    one = export(str(db), tmp_path / "one", study="pilot")
    package = json.loads(one["datapackage"].read_text())
    assert package["design"]["study"] == "pilot" and "designs" not in package
    assert frictionless.validate(str(one["datapackage"])).valid
