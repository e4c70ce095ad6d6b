"""A lab's own design in Debian's chromium (issue #29): 8 caricatures a ranking
page ranked with the keyboard only, no original face, two statements of the
lab's own on a 7-point scale; the export holds exactly the answers given."""
from __future__ import annotations

import textwrap
import threading

import pytest

from study_app import create_app, load_tables
from study_app.app import close_app

from .stimuli_factory import build_set, manifest_methods
from .test_browser import press_until

pytestmark = [pytest.mark.browser]
pytest.importorskip("playwright.sync_api", reason="needs the playwright package")

METHODS = ("edfm", "sela", "geo1", "geo2", "deep", "scale2", "blender", "geo_soft")
STUDY = """
    slug = "own"
    title = "Our own caricature study"
    stimuli = "{stimuli}"
    methods = {methods}
    reference = false
    trials = 3
    seed = 11
    demographics = false
    practice = true

    [texts]
    instructions = "Practice first: rank all {{n}} caricatures, A to H."

    [scale]
    points = 7
    labels = ["Not at all", "Completely"]

    [[statements]]
    id = "realism"
    text = "They look like real people"

    [[statements]]
    id = "charm"
    text = "They are charming"
    """


@pytest.fixture(scope="module")
def own_server(tmp_path_factory):
    from werkzeug.serving import make_server

    folder = tmp_path_factory.mktemp("own_browser")
    # 4 identities: 3 trials and a spare one for the practice trial
    stimuli = build_set(folder / "set", n_identities=4, methods=("original",) + METHODS,
                        labels={"scale2": "Scale x2"})
    study = folder / "own.toml"
    study.write_text(textwrap.dedent(STUDY.format(stimuli=stimuli, methods=list(METHODS))))
    db = folder / "own.db"
    app = create_app({"DATABASE_URL": str(db), "STUDIES": [study]})
    httpd = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{httpd.server_port}", "db": db,
           "lookup": manifest_methods(stimuli)}
    httpd.shutdown()
    thread.join(5)
    close_app(app)


@pytest.fixture
def page(chromium):
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    pg.set_default_timeout(15000)
    yield pg
    context.close()


ORDINALS = ["1st", "2nd", "3rd", "4th", "5th", "6th", "7th", "8th"]


def rank_eight_by_keyboard(page, ranks, letters):
    """Ranks by keyboard alone: odd positions by Tab to the card and a digit,
    even ones by Tab to the numbered button and Enter."""
    page.locator("#main").focus()
    for pos, rank in sorted(ranks.items()):
        letter = letters[pos]
        if pos % 2:
            press_until(page, label=f"Caricature {letter}, not ranked yet", limit=300)
            page.keyboard.press(str(rank))
        else:
            suffix = " (best)" if rank == 1 else " (worst)" if rank == len(ranks) else ""
            press_until(page, label=f"Rank caricature {letter} {ORDINALS[rank - 1]}{suffix}",
                        limit=300)
            page.keyboard.press("Enter")


def test_eight_caricatures_keyboard_only_on_a_seven_point_scale(page, own_server):
    lookup = own_server["lookup"]
    page.goto(f"{own_server['url']}/s/own/?PROLIFIC_PID=kbd8")
    page.wait_for_selector("#agree")
    press_until(page, "agree")
    page.keyboard.press("Enter")
    given_ranks, given_scores, pages = {}, {}, 0
    while True:
        page.wait_for_selector("#ranking:not([hidden]), #likert:not([hidden]), .debrief")
        if page.locator(".debrief").count():
            break
        before = page.locator("#where").inner_text()
        if page.locator("#ranking").is_visible():
            practice = page.locator("#instructions").is_visible()
            if practice:
                assert "rank all 8 caricatures, A to H" in page.inner_text("#instructions")
            assert not page.locator("#reference").is_visible()  # reference = false
            cards = page.locator("#ranking .card")
            assert cards.count() == 8 and page.locator("#slots .slot-drop").count() == 8
            assert "worst (8)" in page.inner_text("#ranking-task")
            layout, letters = {}, {}
            for i in range(8):
                c = cards.nth(i)
                pos = int(c.get_attribute("data-position"))
                letters[pos] = c.get_attribute("data-letter")
                layout[pos] = lookup[c.locator("img").get_attribute("src").rsplit("/", 1)[1]]
            assert sorted(letters.values()) == list("ABCDEFGH")
            identity = {ident for ident, _ in layout.values()}.pop()
            shift = int(identity[2:])
            ranks = {pos: (pos + shift) % 8 + 1 for pos in layout}
            assert page.locator("#ranking-submit").is_disabled()
            rank_eight_by_keyboard(page, ranks, letters)
            for pos, rank in ranks.items():
                assert page.locator(f'#slots .slot-drop[data-rank="{rank}"] .card').get_attribute(
                    "data-position") == str(pos)
            press_until(page, "ranking-submit", limit=300)
            page.keyboard.press("Enter")
            if not practice:
                given_ranks[identity] = {layout[pos][1]: r for pos, r in ranks.items()}
        else:
            srcs = page.locator("#likert-grid img").evaluate_all(
                "els => els.map(e => e.getAttribute('src'))")
            method = {lookup[s.rsplit("/", 1)[1]][1] for s in srcs}.pop()
            assert "here are 3 caricatures made the same way" in page.inner_text("#likert-task")
            fieldsets = page.locator("#likert-items fieldset")
            assert fieldsets.count() == 2
            labels = fieldsets.nth(0).locator("label span").all_inner_texts()
            assert labels == ["Not at all", "2", "3", "4", "5", "6", "Completely"]
            scores = {}
            for i in range(2):
                name = fieldsets.nth(i).locator("input").first.get_attribute("name")
                value = 7 if i == 0 else (METHODS.index(method) % 7) + 1
                press_until(page, f"s{i}v1")
                page.keyboard.press("Space")
                for _ in range(value - 1):
                    page.keyboard.press("ArrowRight")
                scores[name] = value
            press_until(page, "likert-submit")
            page.keyboard.press("Enter")
            given_scores[method] = scores
        pages += 1
        page.wait_for_function(
            "(before) => { const w = document.getElementById('where'); "
            "return !w || w.textContent !== before || !!document.querySelector('.debrief'); }",
            arg=before)
    assert pages == 1 + 3 + 8  # practice, 3 trials, 8 Likert pages
    tables = load_tables(str(own_server["db"]))
    got = {}
    for row in tables["rankings"].itertuples():
        got.setdefault(row.identity, {})[row.method] = row.rank
    assert got == given_ranks and len(got) == 3
    got_l = {}
    for row in tables["likert"].itertuples():
        got_l.setdefault(row.method, {})[row.statement] = row.score
    assert got_l == given_scores and len(got_l) == 8
    assert (tables["likert"][tables["likert"].statement == "realism"].score == 7).all()
