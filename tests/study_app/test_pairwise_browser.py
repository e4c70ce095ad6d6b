"""A pairwise study in Debian's chromium (issue #34): one participant on a desktop
answers with the arrow keys, one on a phone by taps; the export holds exactly
the choices made, and the stored response times are the page's."""
from __future__ import annotations

import sqlite3
import threading
import time

import pytest

from study_app import create_app, load_tables
from study_app.app import close_app

from .helpers import image_of
from .stimuli_factory import build_set, manifest_methods
from .test_pairwise_app import METHODS, PREFERENCE, pairwise_study

pytestmark = [pytest.mark.browser]
pytest.importorskip("playwright.sync_api", reason="needs the playwright package")


@pytest.fixture(scope="module")
def pw_server(tmp_path_factory):
    from werkzeug.serving import make_server

    folder = tmp_path_factory.mktemp("pw_browser")
    stimuli = build_set(folder / "set", n_identities=2, methods=("original",) + METHODS)
    study = pairwise_study(folder, stimuli, 'task = "pairwise"\ndesign = "random"\npairs = 4\n'
                                            'no_difference = true\n')
    db = folder / "pw.db"
    app = create_app({"DATABASE_URL": str(db), "STUDIES": [study]})
    httpd = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield {"url": f"http://127.0.0.1:{httpd.server_port}", "db": db, "app": app,
           "lookup": manifest_methods(stimuli)}
    httpd.shutdown()
    thread.join(5)
    close_app(app)


def stored(db, pid):
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT count(*) FROM pairwise_values v JOIN answers a ON a.id = "
                           "v.answer_id JOIN participants p ON p.id = a.participant_id "
                           "WHERE p.external_id = ?", (f"PROLIFIC_PID:{pid}",)).fetchone()[0]
    finally:
        con.close()


def wait_past(page, db, pid, n, total, where, timeout_s=15.0):
    """Until answer ``n`` is stored, then until the page shows the next trial (or the
    debrief after the last); Playwright's wait_for_function is refused by the CSP."""
    t0 = time.monotonic()
    while stored(db, pid) < n:
        assert time.monotonic() - t0 < timeout_s, f"answer {n} of {pid} was never stored"
        time.sleep(0.05)
    if n == total:
        page.wait_for_selector(".debrief")
        return
    while page.locator("#where").inner_text() == where:
        assert time.monotonic() - t0 < timeout_s, f"the page stayed at {where!r}"
        page.wait_for_timeout(50)


def run_participant(page, server, pid, answer):
    """Consent, then every pairwise trial answered by ``answer(page, left, right)``
    (which returns the method it chose, or None for 'no difference')."""
    page.goto(f"{server['url']}/s/pw/?PROLIFIC_PID={pid}")
    page.locator("#agree").click()
    given = []
    while len(given) < 4:
        page.wait_for_selector("#pairwise:not([hidden])")
        where = page.locator("#where").inner_text()
        assert page.locator("#pairwise-reference").is_visible()
        left, right = (server["lookup"][image_of(server["app"], page.locator(sel).get_attribute("src"))]
                       for sel in ("#pairwise-left-img", "#pairwise-right-img"))
        assert left[0] == right[0]                       # one identity
        given.append((left[0], left[1], right[1], answer(page, left[1], right[1])))
        wait_past(page, server["db"], pid, len(given), 4, where)
    return given


def _sortable(row):
    """A (identity, left, right, chosen) row with None ("no difference") sortable."""
    return tuple("" if v is None else v for v in row)


def test_desktop_keys_and_phone_taps(chromium, pw_server):
    desktop = chromium.new_context(viewport={"width": 1280, "height": 900})
    phone = chromium.new_context(viewport={"width": 390, "height": 844}, has_touch=True,
                                 is_mobile=True)
    try:
        page = desktop.new_page()
        page.set_default_timeout(15000)

        def keys(pg, left, right):
            if (left, right) == ("edfm", "sela") or (right, left) == ("edfm", "sela"):
                pg.keyboard.press("ArrowDown")           # 'no difference' once per such pair
                return None
            better_left = PREFERENCE[left] > PREFERENCE[right]
            pg.keyboard.press("ArrowLeft" if better_left else "ArrowRight")
            return left if better_left else right

        desk = run_participant(page, pw_server, "desk1", keys)
        tap_page = phone.new_page()
        tap_page.set_default_timeout(15000)

        def taps(pg, left, right):
            width = pg.evaluate("() => document.documentElement.scrollWidth")
            assert width <= 390, f"the page is {width} px wide on a phone"
            worse_left = PREFERENCE[left] < PREFERENCE[right]   # the phone picks the worse one
            pg.locator("#pairwise-left" if worse_left else "#pairwise-right").tap()
            return left if worse_left else right

        tapped = run_participant(tap_page, pw_server, "phone1", taps)
    finally:
        desktop.close()
        phone.close()
    assert len(desk) == len(tapped) == 4
    table = load_tables(pw_server["db"])["pairwise"]
    assert len(table) == 8
    got = [(r.identity, r.left, r.right, r.chosen or None) for r in table.itertuples()]
    # two participants may meet the same pair, one answering "no difference" (None)
    assert sorted(got, key=_sortable) == sorted(desk + tapped, key=_sortable)
    assert (table["rt_ms"] > 0).all()
