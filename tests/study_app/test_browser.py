"""End-to-end: Debian's chromium driven by Playwright through whole studies.

Three participants: one ranks by drag and drop, one uses the keyboard only,
one reloads mid-study and resumes.  Afterwards the exported CSVs must hold
exactly the answers given.  Screenshots of every page type go to
``$CARISTUDY_SCREENSHOTS`` (e.g. docs/screenshots) when set.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from study_app import create_app, load_tables
from study_app.app import close_app

from .conftest import write_study
from .helpers import image_of
from .stimuli_factory import manifest_methods

PASSWORD = "correct horse battery"

pytestmark = [pytest.mark.browser]
sync_api = pytest.importorskip("playwright.sync_api", reason="needs the playwright package")


def _serve(tmp_path_factory, stimulus_dir):
    from werkzeug.security import generate_password_hash
    from werkzeug.serving import make_server

    folder = tmp_path_factory.mktemp("browser")
    study = write_study(folder, stimulus_dir)
    db = folder / "study.db"
    app = create_app({"DATABASE_URL": str(db), "STUDIES": [study],
                      "ADMIN_PASSWORD_HASH": generate_password_hash(PASSWORD)})
    httpd = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{httpd.server_port}", "db": db, "stimuli": stimulus_dir,
           "app": app}
    httpd.shutdown()
    thread.join(5)
    close_app(app)


@pytest.fixture(scope="module")
def server(tmp_path_factory, stimulus_dir):
    yield from _serve(tmp_path_factory, stimulus_dir)


#: the flagged image of flagged_server's set: its trials rank 4 caricatures
FLAGGED_CELL = ("id03", "sela")


@pytest.fixture(scope="module")
def flagged_server(tmp_path_factory):
    from .stimuli_factory import build_set
    stimuli = build_set(tmp_path_factory.mktemp("flagged_set"), flagged=[FLAGGED_CELL])
    for info in _serve(tmp_path_factory, stimuli):
        yield dict(info, flagged=True)


@pytest.fixture
def page(chromium):
    context = chromium.new_context(viewport={"width": 1280, "height": 900})
    pg = context.new_page()
    pg.set_default_timeout(15000)
    yield pg
    context.close()


SHOTS = os.environ.get("CARISTUDY_SCREENSHOTS")


def shot(page, name):
    if SHOTS:
        from PIL import Image

        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        path = Path(SHOTS) / f"{name}.png"
        page.screenshot(path=str(path), full_page=True)
        # palette PNG: a fifth of the size, no visible loss for flat UI colours
        Image.open(path).convert("RGB").quantize(colors=128).save(path, optimize=True)


class Journey:
    """Records, from the page itself, what a participant saw and answered."""

    def __init__(self, page, server):
        self.page, self.server = page, server
        self.lookup = manifest_methods(server["stimuli"])
        self.rankings, self.likert = {}, {}  # identity -> {method: rank}; method -> {statement: score}
        self.seen = set()

    def image(self, src):
        """The image id behind a URL the page shows (its names are per participant:
        the experimenter's key tells them: the test server's app holds it, a
        server in another process keeps it in its instance folder)."""
        if "app" in self.server:
            return image_of(self.server["app"], src)
        from study_app.blinding import image_of_url, load_key

        key = load_key(self.server.get("instance"), create=False)
        return image_of_url(key, src, self.lookup)

    def start(self, params=""):
        self.page.goto(f"{self.server['url']}/s/pilot/{params}")

    def where(self):
        return self.page.locator("#where").inner_text()

    def wait_trial(self):
        self.page.wait_for_selector("#ranking:not([hidden]), #likert:not([hidden])")
        return "likert" if self.page.locator("#likert").is_visible() else "ranking"

    def layout(self):
        """position -> method of the current ranking trial, and its identity."""
        ref = self.image(self.page.locator("#reference-img").get_attribute("src"))
        cards = self.page.locator("#ranking .card")
        out = {}
        for i in range(cards.count()):
            c = cards.nth(i)
            img = self.image(c.locator("img").get_attribute("src"))
            out[int(c.get_attribute("data-position"))] = (c.get_attribute("data-letter"),
                                                          self.lookup[img][1])
        return self.lookup[ref][0], out

    def desired_ranks(self, identity, layout):
        """A rank per position that differs between trials (so a mix-up would show)."""
        methods = sorted(m for _, m in layout.values())
        shift = int(identity[2:])
        rank_of = {m: (i + shift) % len(methods) + 1 for i, m in enumerate(methods)}
        return {pos: rank_of[m] for pos, (_, m) in layout.items()}

    def record_ranking(self, practice, identity, layout, ranks):
        if practice:
            return
        if identity in self.seen:
            return  # the repeated trial (attention check) is not exported
        self.seen.add(identity)
        self.rankings[identity] = {layout[pos][1]: r for pos, r in ranks.items()}

    def likert_method(self):
        srcs = self.page.locator("#likert-grid img").evaluate_all("els => els.map(e => e.getAttribute('src'))")
        cells = {self.lookup[self.image(s)] for s in srcs}
        methods = {m for _, m in cells}
        assert len(methods) == 1 and len(srcs) == 12 - self.left_out(methods)
        return methods.pop()

    def left_out(self, methods) -> int:
        """Images of a Likert page left out (flagged; flagged_server's set only)."""
        return sum(1 for (ident, m) in self.lookup.values()
                   if m in methods and (ident, m) == FLAGGED_CELL
                   and self.server.get("flagged"))

    def likert_choice(self, method, sid):
        return 2 if sid == "attention" else ("edfm sela geo1 geo2 deep".split().index(method)
                                             + len(sid)) % 5 + 1

    def check_export(self):
        tables = load_tables(str(self.server["db"]), include_all=True)
        return tables


def check_exported(journey, public_id):
    tables = load_tables(str(journey.server["db"]))
    r = tables["rankings"][tables["rankings"].participant == public_id]
    got = {}
    for row in r.itertuples():
        got.setdefault(row.identity, {})[row.method] = row.rank
    assert got == journey.rankings
    lk = tables["likert"][tables["likert"].participant == public_id]
    got_l = {}
    for row in lk.itertuples():
        got_l.setdefault(row.method, {})[row.statement] = row.score
    assert got_l == journey.likert
    assert (r.rt_ms > 0).all() and (lk.rt_ms > 0).all()
    people = tables["participants"].set_index("participant")
    return people.loc[public_id]


def participant_id(server, external):
    tables = load_tables(str(server["db"]), include_all=True)["participants"]
    return tables.set_index("external_id").loc[external, "participant"]


def consent_and_demographics(j, pid, keyboard=False):
    j.start(f"?PROLIFIC_PID={pid}&STUDY_ID=s&SESSION_ID=x")
    page = j.page
    page.wait_for_selector("#agree")
    if keyboard:
        press_until(page, "agree")
        page.keyboard.press("Enter")
    else:
        page.click("#agree")
    page.wait_for_selector("#demographics:not([hidden])")
    if not keyboard:
        shot(page, "2_demographics")
    if keyboard:
        page.keyboard.type("41")  # the age field has the focus
        press_until(page, "gender")
        page.keyboard.press("ArrowDown")  # "Female"
        press_until(page, "demographics-continue")
        page.keyboard.press("Enter")
    else:
        page.fill("#age", "29")
        page.select_option("#gender", "male")
        page.click("#demographics-continue")


def press_until(page, target_id=None, label=None, limit=80):
    """Press Tab until the focused element has this id or aria-label."""
    for _ in range(limit):
        page.keyboard.press("Tab")
        got = page.evaluate("() => [document.activeElement.id, document.activeElement.getAttribute('aria-label')]")
        if (target_id and got[0] == target_id) or (label and got[1] == label):
            return
    raise AssertionError(f"Tab never reached {target_id or label!r}")


def rank_by_drag(j, ranks, layout):
    page = j.page
    for pos, rank in sorted(ranks.items(), key=lambda kv: kv[1]):
        card = page.locator(f'#ranking .card[data-position="{pos}"] img')
        card.drag_to(page.locator(f'#slots .slot-drop[data-rank="{rank}"]'))
    for pos, rank in ranks.items():
        assert page.locator(f'#slots .slot-drop[data-rank="{rank}"] .card').get_attribute(
            "data-position") == str(pos)


def rank_by_keyboard(j, ranks, layout):
    page = j.page
    page.locator("#main").focus()
    for pos, rank in sorted(ranks.items()):
        letter = layout[pos][0]
        if pos % 2:
            # Tab to the numbered button and press Enter
            suffix = " (best)" if rank == 1 else " (worst)" if rank == len(ranks) else ""
            ordinal = ["1st", "2nd", "3rd", "4th", "5th"][rank - 1]
            press_until(page, label=f"Rank caricature {letter} {ordinal}{suffix}")
            page.keyboard.press("Enter")
        else:
            # Tab to the card itself and type the digit
            press_until(page, label=f"Caricature {letter}, not ranked yet")
            page.keyboard.press(str(rank))


def rank_by_click(j, ranks, layout):
    """Tap-to-assign: tap a caricature, then the rank box."""
    page = j.page
    for pos, rank in ranks.items():
        page.click(f'#ranking .card[data-position="{pos}"] img')
        page.click(f'#slots .slot-drop[data-rank="{rank}"]')


def do_ranking(j, how, practice):
    identity, layout = j.layout()
    ranks = j.desired_ranks(identity, layout)
    assert j.page.locator("#ranking-submit").is_disabled()
    {"drag": rank_by_drag, "keyboard": rank_by_keyboard, "click": rank_by_click}[how](
        j, ranks, layout)
    assert j.page.locator("#ranking-submit").is_enabled()
    if how == "keyboard":
        press_until(j.page, "ranking-submit")
        j.page.keyboard.press("Enter")
    else:
        j.page.click("#ranking-submit")
    j.record_ranking(practice, identity, layout, ranks)
    return identity


def do_likert(j, how):
    page = j.page
    method = j.likert_method()
    fieldsets = page.locator("#likert-items fieldset")
    scores = {}
    for i in range(fieldsets.count()):
        name = fieldsets.nth(i).locator("input").first.get_attribute("name")
        value = j.likert_choice(method, name)
        if how == "keyboard":
            press_until(page, f"s{i}v1")  # Tab enters the radio group at its first radio
            page.keyboard.press("Space")
            for _ in range(value - 1):
                page.keyboard.press("ArrowRight")
        else:
            page.click(f"#s{i}v{value} + span")
        scores[name] = value
    assert page.locator("#likert-submit").is_enabled()
    if how == "keyboard":
        press_until(page, "likert-submit")
        page.keyboard.press("Enter")
    else:
        page.click("#likert-submit")
    j.likert[method] = {k: v for k, v in scores.items() if k != "attention"}


def run_pages(j, how, stop_after=None, screenshots=False):
    """Answer pages until the debrief (or ``stop_after`` answered pages)."""
    n = 0
    while True:
        j.page.wait_for_selector("#ranking:not([hidden]), #likert:not([hidden]), .debrief")
        if j.page.locator(".debrief").count():
            return n
        kind = "likert" if j.page.locator("#likert").is_visible() else "ranking"
        practice = j.page.locator("#instructions").is_visible()
        before = j.where()
        if screenshots:
            if practice:
                shot(j.page, "3_instructions_practice")
            elif kind == "ranking" and "trial 2 " in before:
                shot(j.page, "4_ranking_trial")
            elif kind == "likert" and "set 1 " in before:
                shot(j.page, "5_likert_page")
        if kind == "ranking":
            do_ranking(j, how, practice)
        else:
            do_likert(j, how)
        n += 1
        j.page.wait_for_function(
            "(before) => { const w = document.getElementById('where'); "
            "return !w || w.textContent !== before || !!document.querySelector('.debrief'); }",
            arg=before)
        if stop_after and n >= stop_after:
            return n


def test_drag_and_drop_participant(page, server):
    j = Journey(page, server)
    j.start("?PROLIFIC_PID=drag1")
    page.wait_for_selector("#agree")
    shot(page, "1_consent")
    consent_and_demographics(j, "drag1")
    page.wait_for_selector("#instructions:not([hidden])")
    j.wait_trial()
    # one card per rank box: dropping on a full box sends its card back where the new one came from
    slot1 = page.locator('#slots .slot-drop[data-rank="1"]')
    page.locator('#ranking .card[data-position="1"] img').drag_to(slot1)
    page.locator('#ranking .card[data-position="2"] img').drag_to(slot1)
    assert slot1.locator(".card").get_attribute("data-position") == "2"
    assert page.locator('#pool .card[data-position="1"]').count() == 1
    n = run_pages(j, "drag", screenshots=True)
    assert n == 19  # practice, 12 trials, the repeated trial, 5 Likert pages
    code = page.locator("#completion-code").inner_text()
    assert len(code) == 8
    shot(page, "6_debrief")
    row = check_exported(j, participant_id(server, "PROLIFIC_PID:drag1"))
    assert row.status == "completed" and row.age == 29 and row.gender == "male"
    assert row.completion_code == code and row.attention_passed


def test_keyboard_only_participant(page, server):
    j = Journey(page, server)
    consent_and_demographics(j, "keys1", keyboard=True)
    page.wait_for_selector("#instructions:not([hidden])")
    run_pages(j, "keyboard")
    assert page.locator("#completion-code").is_visible()
    row = check_exported(j, participant_id(server, "PROLIFIC_PID:keys1"))
    assert row.status == "completed" and row.age == 41 and row.gender == "female"


def test_reload_and_lost_connection_resume_at_the_right_trial(page, server):
    """Taps instead of drags; reloads mid-trial; loses the connection while sending."""
    j = Journey(page, server)
    consent_and_demographics(j, "reload1")
    run_pages(j, "click", stop_after=4)  # practice + 3 trials
    j.page.wait_for_selector("#ranking:not([hidden])")
    assert "trial 4 of 13" in j.where()
    # half-done trial, then reload: nothing of it was sent, the same trial comes back
    identity, layout = j.layout()
    page.locator('#ranking .card[data-position="1"] img').drag_to(
        page.locator('#slots .slot-drop[data-rank="1"]'))
    page.reload()
    j.wait_trial()
    assert "trial 4 of 13" in j.where()
    assert j.layout()[0] == identity
    assert page.locator("#slots .card").count() == 0
    # going back to the landing page with the cookie resumes too
    page.goto(f"{server['url']}/s/pilot/")
    j.wait_trial()
    assert "trial 4 of 13" in j.where()
    # offline while submitting: the participant is told, the answer goes out once back online
    page.context.set_offline(True)
    do_ranking(j, "click", practice=False)
    page.wait_for_selector("#offline:not([hidden])")
    shot(page, "9_offline_banner")
    page.context.set_offline(False)
    page.wait_for_function("() => document.getElementById('where').textContent.includes('trial 5 of 13')")
    assert page.locator("#offline").is_hidden()
    run_pages(j, "click")
    assert page.locator("#completion-code").is_visible()
    check_exported(j, participant_id(server, "PROLIFIC_PID:reload1"))


def test_admin_dashboard(page, server):
    page.goto(f"{server['url']}/admin/")
    page.wait_for_selector("#password")
    page.fill("#password", "wrong password")
    page.click("button[type=submit]")
    assert "Wrong password" in page.content()
    page.fill("#password", PASSWORD)
    page.click("button[type=submit]")
    page.wait_for_selector(".stats")
    shot(page, "7_admin_dashboard")
    assert "completed" in page.inner_text(".stats")
    page.click("text=Participants")
    page.wait_for_selector("table")
    shot(page, "8_admin_participants")
    page.goto(f"{server['url']}/admin/pilot/stimuli")
    assert page.locator(".stim-grid img").count() == 72


@pytest.mark.parametrize("how", ["keyboard", "drag"])
def test_trials_with_a_flagged_image_rank_four(page, flagged_server, how):
    """The flagged image is left out: its identity's trials show 4 caricatures
    (A-D, ranks 1-4), and the answers are exported as given."""
    j = Journey(page, flagged_server)
    pid = f"flag{how}"
    consent_and_demographics(j, pid, keyboard=how == "keyboard")
    page.wait_for_selector("#instructions:not([hidden])")
    four = 0
    while True:
        page.wait_for_selector("#ranking:not([hidden]), #likert:not([hidden]), .debrief")
        if page.locator(".debrief").count():
            break
        if page.locator("#ranking").is_visible():
            identity, layout = j.layout()
            methods = sorted(m for _, m in layout.values())
            if identity == FLAGGED_CELL[0]:
                four += 1
                assert methods == ["deep", "edfm", "geo1", "geo2"]
                assert page.locator("#slots .slot-drop").count() == 4
                assert sorted(letter for letter, _ in layout.values()) == list("ABCD")
                assert "worst (4)" in page.inner_text("#ranking-task")
            else:
                assert len(methods) == 5
        if run_pages(j, how, stop_after=1) == 0:
            break
    assert four >= 1
    assert FLAGGED_CELL[1] not in j.rankings[FLAGGED_CELL[0]]
    row = check_exported(j, participant_id(flagged_server, f"PROLIFIC_PID:{pid}"))
    assert row.status == "completed"
