# ruff: noqa: F811 - the tests take the imported fixtures (browser, tab, page) as arguments
"""The review page stores only what the annotator meant and never misleads (issue 18): each test is one repro,
driven by keyboard or mouse in Debian's chromium, checking the journal for what was stored and the page
for what the annotator saw."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from test_browser import (  # noqa: F401 - fixtures shared with the first browser tests
    CHROMIUM,
    browser,
    head,
    journal,
    open_page,
    page,
    shown,
    status,
    tab,
    wait_idle,
    wait_status,
)

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)"),
]


def active(page) -> str:
    return page.evaluate("document.activeElement.id")


def tab_to(page, element_id: str, limit: int = 30) -> int:
    """Press Tab until ``element_id`` has focus; the number of presses."""
    for n in range(1, limit + 1):
        page.keyboard.press("Tab")
        if active(page) == element_id:
            return n
    raise AssertionError(f"Tab never reached #{element_id}")


def open_clip(page, url: str, clip: str, reviewer: str = "ana"):
    open_page(page, url, reviewer=reviewer)
    if shown(page) != clip:
        page.goto(url.rstrip("/") + f"/?clip={clip}")
        page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
        page.wait_for_function("c => window.v2c.state.view && window.v2c.state.view.clip === c", arg=clip)
    return page


# ---- 1-5: stores only what was meant -------------------------------------------------------------------
def test_a_hotkey_typed_on_the_preposition_never_changes_it(running_app, page, review_workspace):
    open_page(page, running_app[0], reviewer="pia")
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("9")  # pour: a transfer with a preposition
    page.keyboard.press("o")
    tab_to(page, "v2c-preposition")
    before = page.locator("#v2c-preposition").input_value()
    page.keyboard.press("o")  # a hotkey (edit the object), never the select's type-ahead
    assert active(page) == "v2c-object" and page.locator("#v2c-preposition").input_value() == before
    page.keyboard.press("Escape")
    page.keyboard.press("Enter")
    wait_status(page, f"Saved {clip}")
    rows = journal(review_workspace, start)
    assert [(r["clip_id"], r["preposition"] or "") for r in rows] == [(clip, before)]
    # the preposition changes only by its own keys: ↑/↓ on it, or P anywhere
    page.keyboard.press("9")
    page.keyboard.press("o")
    tab_to(page, "v2c-preposition")
    old = page.locator("#v2c-preposition").input_value()
    page.keyboard.press("ArrowDown")
    new = page.locator("#v2c-preposition").input_value()
    assert new != old and "Preposition:" in status(page)
    page.keyboard.press("Escape")
    page.keyboard.press("p")
    assert page.locator("#v2c-preposition").input_value() not in (new,)


def test_o_and_t_select_the_whole_name_so_typing_replaces_it(running_app, page, review_workspace):
    open_page(page, running_app[0], reviewer="quin")
    start = head(review_workspace)
    clip = shown(page)
    assert page.locator("#v2c-object").input_value()  # a predicted name to replace
    page.keyboard.press("2")
    page.keyboard.press("o")
    page.keyboard.type("cup")
    assert page.locator("#v2c-object").input_value() == "cup"
    page.keyboard.press("Escape")
    page.keyboard.press("4")  # put: a target
    page.keyboard.press("t")
    page.keyboard.type("bowl")
    assert page.locator("#v2c-target").input_value() == "bowl"
    page.keyboard.press("Control+s")
    wait_status(page, f"Saved {clip}")
    assert [(r["object"], r["target"]) for r in journal(review_workspace, start)] == [("cup", "bowl")]


def test_enter_and_space_on_a_tab_focused_button_act_on_the_clip_not_the_button(running_app, page,
                                                                                review_workspace):  # fmt: skip
    open_page(page, running_app[0], reviewer="rio")
    start = head(review_workspace)
    clip = shown(page)
    tab_to(page, "v2c-reject")
    assert page.evaluate("getComputedStyle(document.activeElement).outlineStyle") != "none"  # focus shows
    page.keyboard.press("Enter")  # accepts the clip (what Enter does everywhere); Reject is pressed by R or a click
    wait_status(page, f"Saved {clip}")
    rows = journal(review_workspace, start)
    assert [(r["clip_id"], r["status"]) for r in rows] == [(clip, "accepted")]
    second = shown(page)
    tab_to(page, "v2c-skip")
    paused = page.evaluate("document.getElementById('v2c-video').paused")
    page.keyboard.press(" ")  # play / pause, never "skip"
    wait_idle(page)
    assert journal(review_workspace, start + 1) == [] and shown(page) == second
    assert page.evaluate("document.getElementById('v2c-video').paused") != paused


def test_a_pasted_newline_shows_the_name_that_will_be_stored_and_asks(running_app, page, review_workspace):
    page.context.grant_permissions(["clipboard-read", "clipboard-write"])
    open_page(page, running_app[0], reviewer="sol")
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("8")  # pull
    page.keyboard.press("o")
    page.evaluate("navigator.clipboard.writeText('apple\\nbanana')")
    page.keyboard.press("Control+v")
    typed = page.locator("#v2c-object").input_value()
    assert "apple" in typed and "banana" in typed, typed
    page.wait_for_function("() => document.getElementById('v2c-command').innerText.includes('stored as')")
    assert "object stored as “banana”, without “apple”" in page.locator("#v2c-command").inner_text()
    page.keyboard.press("Enter")
    asked = wait_status(page, "will be stored as “banana”")
    assert "without “apple”" in asked and journal(review_workspace, start) == []
    assert page.locator("#v2c-question").is_visible()
    page.keyboard.press("Enter")
    wait_status(page, f"Saved {clip}: corrected pull banana")
    assert [r["object"] for r in journal(review_workspace, start)] == ["banana"]


def test_a_question_belongs_to_its_clip_moving_away_cancels_it(running_app, page, review_workspace):
    open_page(page, running_app[0], reviewer="tam")
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("2")
    page.keyboard.press("o")
    page.keyboard.type("zorblat")
    page.keyboard.press("Enter")
    wait_status(page, "New name:")
    page.locator("#v2c-next").click()
    page.wait_for_function("c => window.v2c.state.view.clip !== c && !window.v2c.state.busy", arg=clip)
    after = status(page)
    assert "Enter: save it" not in after and "cancelled" in after and not page.locator("#v2c-question").is_visible()
    other = shown(page)
    page.keyboard.press("Enter")  # accepts the clip in view with its own fields, no zorblat
    wait_status(page, f"Saved {other}")
    rows = journal(review_workspace, start)
    assert [r["clip_id"] for r in rows] == [other] and rows[0]["object"] != "zorblat"
    # Esc closes a question from anywhere
    page.keyboard.press("o")
    page.keyboard.type("zorblatt")
    page.keyboard.press("Enter")
    wait_status(page, "New name:")
    page.keyboard.press("Escape")
    assert "Not saved: edit the object" in status(page) and not page.locator("#v2c-question").is_visible()


# ---- 6: after a click, the keys keep working -----------------------------------------------------------
def test_after_a_click_focus_returns_to_the_clip_and_a_key_that_does_nothing_says_why(running_app, page,
                                                                                      review_workspace):  # fmt: skip
    open_page(page, running_app[0], reviewer="uma")
    start = head(review_workspace)
    first = shown(page)
    page.locator("#v2c-next").click()
    page.wait_for_function("c => window.v2c.state.view.clip !== c && !window.v2c.state.busy", arg=first)
    assert active(page) == "v2c-stage"
    second = shown(page)
    page.keyboard.press("Enter")  # saves the clip the click brought, never passes it unreviewed
    wait_status(page, f"Saved {second}")
    third = shown(page)
    page.locator("#v2c-actions button[data-action=pick]").click()
    assert active(page) == "v2c-stage"
    page.keyboard.press("Enter")
    wait_status(page, f"Saved {third}: corrected pick")
    rows = journal(review_workspace, start)
    assert [(r["clip_id"], r["action"]) for r in rows][0] == (second, rows[0]["action"])
    assert [r["clip_id"] for r in rows] == [second, third] and rows[1]["action"] == "pick"
    page.keyboard.press("q")
    assert "Key “q” does nothing here" in status(page)


# ---- 8: boxes where the video shows them ---------------------------------------------------------------
def red_edges(image: np.ndarray) -> tuple[int, int, int, int]:
    """x0, y0, x1, y1 of the object box's outline (#f43f5e) in a BGR screenshot: its long straight runs."""
    b, g, r = (image[..., i].astype(int) for i in range(3))
    red = (r > 200) & (g < 120) & (b > 50) & (b < 140)
    cols = np.flatnonzero(red.sum(axis=0) > 0.6 * red.sum(axis=0).max())
    rows = np.flatnonzero(red.sum(axis=1) > 0.6 * red.sum(axis=1).max())
    return int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())


@pytest.mark.parametrize("viewport", [{"width": 1280, "height": 720}, {"width": 1024, "height": 640}])
def test_a_box_of_known_video_coordinates_lands_on_its_screen_pixels(running_app, page, review_workspace,
                                                                    viewport):  # fmt: skip
    clip = review_workspace.predicted[0]
    page.set_viewport_size(viewport)  # before the page loads: it is laid out at this size from the start
    open_clip(page, running_app[0], clip, reviewer="vic")
    page.wait_for_function("() => document.getElementById('v2c-video').readyState >= 2", timeout=15_000)
    view = page.evaluate("window.v2c.state.view")
    sel = next(s for s in view["selections"] if s["role"] == "object")
    page.evaluate("f => { const v = document.getElementById('v2c-video'); v.pause(); v.currentTime = f; }",
                  (sel["frame"] + 0.2) / view["fps"])  # fmt: skip
    page.wait_for_function("f => document.getElementById('v2c-frame').innerText === `frame ${f}`",
                           arg=sel["frame"])  # fmt: skip
    page.wait_for_timeout(200)
    stage = page.locator("#v2c-stage")
    image = cv2.imdecode(np.frombuffer(stage.screenshot(), np.uint8), cv2.IMREAD_COLOR)  # the stage's pixels
    box = stage.bounding_box()
    size = page.evaluate("(() => { const v = document.getElementById('v2c-video'); "
                         "return [v.videoWidth, v.videoHeight]; })()")  # fmt: skip
    scale = min(box["width"] / size[0], box["height"] / size[1])  # object-fit: contain, letterboxed
    left = (box["width"] - size[0] * scale) / 2
    top = (box["height"] - size[1] * scale) / 2
    assert top > 10  # a 16:9 video in a 4:3 stage: the letterbox is real
    fx, fy = size[0] / view["width"], size[1] / view["height"]  # decoded-frame pixels -> video pixels
    x0, y0, x1, y1 = sel["xyxy"]
    expected = (left + x0 * fx * scale, top + y0 * fy * scale, left + x1 * fx * scale, top + y1 * fy * scale)
    found = red_edges(image)
    assert all(abs(f - e) <= 3 for f, e in zip(found, expected, strict=True)), (found, expected)


# ---- 10, 11: any script; the mouse confirms --------------------------------------------------------------
def test_names_in_other_scripts_are_names(running_app, page, review_workspace):
    open_page(page, running_app[0], reviewer="wen")
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("2")
    page.keyboard.press("o")
    page.keyboard.insert_text("كوب")
    page.keyboard.press("Enter")
    wait_status(page, "New name:")
    page.keyboard.press("Escape")
    page.keyboard.press("Escape")
    page.keyboard.press("Control+s")
    wait_status(page, "New name:")
    page.locator("#v2c-confirm").click()
    wait_status(page, f"Saved {clip}: corrected pick كوب")
    assert [r["object"] for r in journal(review_workspace, start)] == ["كوب"]
    page.keyboard.press("o")
    page.keyboard.type("cup2")
    page.keyboard.press("Enter")
    assert "has '2': use letters" in wait_status(page, "Refused:")  # a refusal says what is wrong


def test_a_mouse_user_confirms_a_new_name_with_the_question_buttons(running_app, page, review_workspace):
    open_page(page, running_app[0], reviewer="xia")
    start = head(review_workspace)
    clip = shown(page)
    page.locator("#v2c-actions button[data-action=pick]").click()
    page.locator("#v2c-object").click()
    page.locator("#v2c-object").fill("glorpnik")
    page.locator("#v2c-correct").click()
    wait_status(page, "New name:")
    page.locator("#v2c-correct").click()  # clicking Save again only asks again
    wait_status(page, "New name:")
    assert journal(review_workspace, start) == []
    page.locator("#v2c-confirm").click()
    wait_status(page, f"Saved {clip}: corrected pick glorpnik")
    assert [(r["object"], r["new_names"]) for r in journal(review_workspace, start)] == [("glorpnik", "glorpnik")]


# ---- 12: layout from 1024x640 to 1920x1080 -------------------------------------------------------------
CONTROLS = ["#v2c-predicted", "#v2c-label", "#v2c-object", "#v2c-preposition", "#v2c-target", "#v2c-command",
            "#v2c-note", "#v2c-accept", "#v2c-correct", "#v2c-reject", "#v2c-flag", "#v2c-skip", "#v2c-undo",
            "#v2c-next", "#v2c-previous", "#v2c-status", "#v2c-actions", "#v2c-timeline", "#v2c-progress",
            "#v2c-reviewer", "#v2c-video"]  # fmt: skip


@pytest.mark.parametrize("size", [(1024, 640), (1280, 720), (1920, 1080)])
def test_layout_works_from_1024x640_to_1920x1080(running_app, page, tmp_path, size):
    width, height = size
    page.set_viewport_size({"width": width, "height": height})  # before the page loads, as a new window would be
    open_page(page, running_app[0], reviewer="yan")
    page.wait_for_selector("#v2c-queue tbody tr")
    page.wait_for_function("() => document.getElementById('v2c-video').readyState >= 2", timeout=15_000)
    page.wait_for_timeout(300)
    page.screenshot(path=str(tmp_path / f"review-{width}x{height}.png"))
    for selector in CONTROLS:  # every control is on the page, reachable (scrolling allowed) and not cut
        el = page.locator(selector).first
        el.scroll_into_view_if_needed()
        box = el.bounding_box()
        assert box and box["x"] >= 0 and box["x"] + box["width"] <= width + 0.5, (selector, box)
        assert 0 <= box["y"] and box["y"] + box["height"] <= height + 0.5, (selector, box)
    for button in page.locator("#v2c-panel button:visible").all():  # "5 op": no button text is cut
        assert button.evaluate("b => b.scrollWidth <= b.clientWidth + 1"), button.inner_text()
    for el in page.locator(".v2c-top > *").all():  # the top bar's text is whole, and on hover too
        assert el.evaluate("e => e.scrollWidth <= e.clientWidth + 1"), el.inner_text()
    assert page.locator("#v2c-progress").get_attribute("title")
    ids = page.locator("#v2c-queue tbody tr").evaluate_all(
        "rows => rows.map(r => [r.dataset.clip, r.cells[0].innerText, r.cells[0].title])")
    for clip, cell, title in ids:  # the distinguishing end of each id shows, the full one on hover
        assert title == clip and (cell == clip or (cell.startswith("…") and clip.endswith(cell[1:]))), (clip, cell)
    assert len({cell for _, cell, _ in ids}) == len(ids)
    video = page.locator("#v2c-video").bounding_box()
    if (width, height) == (1920, 1080):
        assert video["width"] >= 900  # the video takes the room a big screen gives
    elif (width, height) == (1280, 720):
        assert video["width"] >= 480 and page.evaluate("document.getElementById('v2c-root').scrollHeight <= "
                                                       "innerHeight + 1")  # fmt: skip


# ---- 13: the smaller ones ----------------------------------------------------------------------------------
def test_a_flag_never_shows_a_new_name_and_a_confirmed_name_is_not_asked_again(running_app, page,
                                                                               review_workspace):  # fmt: skip
    open_page(page, running_app[0], reviewer="zed")
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("o")
    page.keyboard.type("rice")
    page.keyboard.press("Escape")
    page.keyboard.press("f")
    page.keyboard.type("grains everywhere")
    page.keyboard.press("Enter")  # a flag: no new-name question
    wait_status(page, f"Saved {clip}: flagged")
    page.keyboard.press("k")
    page.wait_for_function("c => window.v2c.state.view.clip === c && !window.v2c.state.busy", arg=clip)
    assert "new name" not in page.locator("#v2c-history").inner_text()
    page.keyboard.press("2")
    page.keyboard.press("o")
    page.keyboard.type("zorbex")
    page.keyboard.press("Enter")
    wait_status(page, "New name:")
    page.keyboard.press("Enter")
    wait_status(page, f"Saved {clip}: corrected pick zorbex")
    page.keyboard.press("k")
    page.wait_for_function("c => window.v2c.state.view.clip === c && !window.v2c.state.busy", arg=clip)
    asked = page.evaluate("window.v2c.statusLog.length")
    page.keyboard.press("Enter")  # accepted again: the name was confirmed on this clip, no second question
    wait_status(page, f"Saved {clip}: corrected pick zorbex")  # (corrected: it differs from the clip's proposal)
    assert not [t for t in page.evaluate("window.v2c.statusLog")[asked:] if "New name" in t]
    assert [r["status"] for r in journal(review_workspace, start)] == ["flagged", "corrected", "corrected"]


def test_a_conflict_notice_is_shown_once_not_again_in_a_fresh_browser_profile(running_app, browser, page,
                                                                              review_workspace):  # fmt: skip
    import uuid

    import httpx

    api = running_app[0].rstrip("/") + "/v2c/api"
    clip = [c for c in review_workspace.predicted][2]
    for who in ("ann3", "bob3"):  # both from a view without a decision: bob3's save overrides ann3's
        body = {"kind": "reject", "clip_id": clip, "base_revision": None, "reviewer": who,
                "decision_id": str(uuid.uuid4())}  # fmt: skip
        assert httpx.post(f"{api}/decide", json=body, timeout=30).status_code == 200
    seen = []
    other = browser.new_context(viewport={"width": 1280, "height": 720})
    try:  # two fresh profiles (own localStorage) of the same reviewer: the module's page (cleared), a new one
        for profile in (page, other.new_page()):
            open_page(profile, running_app[0], reviewer="ann3")
            wait_idle(profile)
            seen.append(profile.locator("#v2c-notices").inner_text())
    finally:
        other.close()
    assert f"bob3 saved {clip}" in seen[0] and seen[1] == "", seen


# Last in the module: its fake clock makes the module's page renew itself for any test after it.
def test_arrowing_through_the_status_filter_loads_one_queue_and_leaves_no_stale_message(running_app, page):
    # The page loads the queue once the filter has not moved for 300 ms. The key presses come 100 ms apart by
    # the page's clock (Playwright's, paused between them), however slowly a loaded machine delivers them.
    open_page(page, running_app[0], reviewer="abe")
    views = []

    def count(request) -> None:
        if request.url.endswith("/v2c/api/view"):
            views.append(request.url)

    page.on("request", count)
    page.keyboard.press("/")
    for _ in range(3):
        page.keyboard.press("Tab")  # split -> action -> object set -> status
    assert page.evaluate("document.activeElement.dataset.filter") == "status"
    wait_idle(page)
    page.clocked = True  # the clock stays with the page's context: the next test's `page` is a new one
    page.clock.install()
    page.clock.pause_at(page.evaluate("Date.now()") + 1000)
    for key in ["ArrowDown"] * 4 + ["ArrowUp"] * 4:  # unreviewed, accepted, corrected, rejected, back to "any"
        page.keyboard.press(key)
        page.clock.run_for(100)
    page.clock.run_for(300)  # the filter stood still for 300 ms
    page.clock.resume()
    page.wait_for_timeout(800)
    wait_idle(page)
    page.remove_listener("request", count)
    assert len(views) <= 1, views
    assert "no clip matches" not in status(page)
