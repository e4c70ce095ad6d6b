"""A whole study on a phone (390 x 844, touch), by taps only (#20).

On every page the layout must fit the screen (no sideways scrolling, the
header's Withdraw button on screen), every tap must land on what it aims at
(Playwright's tap fails when another element would take it), and on ranking
pages the original face stays in view while the participant reaches the
rank boxes below."""
from __future__ import annotations

import pytest

from .test_browser import (Journey, check_exported,  # noqa: F401
                           participant_id, server, shot)

pytestmark = [pytest.mark.browser]
WIDTH, HEIGHT = 390, 844


@pytest.fixture
def phone(chromium):
    context = chromium.new_context(viewport={"width": WIDTH, "height": HEIGHT}, has_touch=True,
                                  is_mobile=True, device_scale_factor=3)
    page = context.new_page()
    page.set_default_timeout(15000)
    yield page
    context.close()


def check_fits(page, where):
    width = page.evaluate("() => document.documentElement.scrollWidth")
    assert width <= WIDTH, f"{where}: the page is {width} px wide"
    box = page.locator("#withdraw").bounding_box() if page.locator("#withdraw").count() else None
    if box is not None:
        assert 0 <= box["x"] and box["x"] + box["width"] <= WIDTH, f"{where}: Withdraw at {box}"


def in_view(page, selector):
    box = page.locator(selector).bounding_box()
    return box is not None and box["y"] + box["height"] > 0 and box["y"] < HEIGHT


def test_a_phone_participant_finishes_by_taps_alone(phone, server):  # noqa: F811
    j = Journey(phone, server)
    j.start("?PROLIFIC_PID=phone1&STUDY_ID=s&SESSION_ID=x")
    phone.wait_for_selector("#agree")
    check_fits(phone, "consent")
    phone.locator("#agree").tap()
    phone.wait_for_selector("#demographics:not([hidden])")
    check_fits(phone, "demographics")
    phone.locator("#demographics-skip").tap()
    pages = 0
    while True:
        phone.wait_for_selector("#ranking:not([hidden]), #likert:not([hidden]), .debrief")
        if phone.locator(".debrief").count():
            break
        before = j.where()
        check_fits(phone, before)
        if phone.locator("#ranking").is_visible():
            practice = phone.locator("#instructions").is_visible()
            identity, layout = j.layout()
            ranks = j.desired_ranks(identity, layout)
            for pos, rank in ranks.items():
                phone.locator(f'#ranking .card[data-position="{pos}"] img').tap()
                slot = phone.locator(f'#slots .slot-drop[data-rank="{rank}"]')
                slot.tap()
                # the original face is still on screen next to the rank box just used
                assert in_view(phone, "#reference-img"), f"{before}: the original face scrolled away"
            for pos, rank in ranks.items():
                assert phone.locator(f'#slots .slot-drop[data-rank="{rank}"] .card').get_attribute(
                    "data-position") == str(pos)
            check_fits(phone, before + " (ranked)")
            if pages == 2:
                shot(phone, "10_phone_ranking")
            phone.locator("#ranking-submit").tap()
            j.record_ranking(practice, identity, layout, ranks)
        else:
            method = j.likert_method()
            fieldsets = phone.locator("#likert-items fieldset")
            scores = {}
            for i in range(fieldsets.count()):
                name = fieldsets.nth(i).locator("input").first.get_attribute("name")
                value = j.likert_choice(method, name)
                phone.locator(f"#s{i}v{value} + span").tap()
                scores[name] = value
            check_fits(phone, before)
            phone.locator("#likert-submit").tap()
            j.likert[method] = {k: v for k, v in scores.items() if k != "attention"}
        pages += 1
        phone.wait_for_function(
            "(before) => { const w = document.getElementById('where'); "
            "return !w || w.textContent !== before || !!document.querySelector('.debrief'); }",
            arg=before)
    assert pages == 19
    check_fits(phone, "debrief")
    assert phone.locator("#completion-code").is_visible()
    row = check_exported(j, participant_id(server, "PROLIFIC_PID:phone1"))
    assert row.status == "completed"
