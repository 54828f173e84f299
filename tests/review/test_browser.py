"""End to end in a real browser: Debian's chromium (headless) driven by Playwright reviews three clips
with the keyboard, reloads, and finds the decisions in the page and in the export."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

from v2c_data.export import load_export
from v2c_data.review.store import ReviewStore

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)"),
]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip


@pytest.fixture(scope="module")
def browser_page():
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="v2c-chromium-") as profile, sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=ARGS, viewport={"width": 1400, "height": 1000}
        )
        try:
            yield context.new_page()
        finally:
            context.close()


def clip_shown(page) -> str:
    return page.locator("#v2c-clip textarea, #v2c-clip input").first.input_value()


def wait_for_new_clip(page, previous: str) -> str:
    page.wait_for_function(
        "prev => { const el = document.querySelector('#v2c-clip textarea, #v2c-clip input');"
        " return el && el.value && el.value !== prev; }",
        arg=previous,
        timeout=15_000,
    )
    return clip_shown(page)


def press_and_wait_saved(page, key: str, clip: str) -> str:
    """Press ``key``, wait for the store's "Saved" for ``clip`` and the next clip; return the next clip id."""
    page.keyboard.press(key)
    page.wait_for_function(
        "clip => { const s = document.querySelector('#v2c-status'); return s && s.innerText.includes('Saved')"
        " && s.innerText.includes(clip); }",
        arg=clip,
        timeout=15_000,
    )
    return wait_for_new_clip(page, clip)


def test_review_three_clips_with_the_keyboard_then_reload_and_export(running_app, review_workspace, browser_page):
    url, app = running_app
    page = browser_page
    page.goto(url)
    page.wait_for_function(
        "() => { const el = document.querySelector('#v2c-clip textarea, #v2c-clip input'); return el && el.value; }",
        timeout=30_000,
    )
    page.locator("#v2c-reviewer textarea, #v2c-reviewer input").first.fill("ana")
    page.locator("#v2c-progress").click()  # leave the text field: keys act on the page again
    first = clip_shown(page)
    assert first == review_workspace.predicted[-1]  # lowest top-1 score first
    # the clip's video is served from WS/media and plays
    page.wait_for_function("() => { const v = document.getElementById('v2c-video'); return v && v.readyState >= 2; }")
    assert "/media/" in page.locator("#v2c-video").get_attribute("src")
    assert "&lt;b&gt;shiny" in page.locator("#v2c-media").inner_html()  # the namer's text is escaped
    assert page.locator("kbd", has_text="Ctrl+Z").count() == 1  # the keys are listed

    # 1: Enter accepts the prediction.
    second = press_and_wait_saved(page, "Enter", first)

    # 2: 4 picks "put"; typing in the object field ("kettle": k and e are not shortcuts there), Ctrl+S saves.
    page.keyboard.press("4")
    object_box = page.locator("#v2c-object textarea, #v2c-object input").first
    object_box.click()
    object_box.fill("")
    object_box.type("a kettle")
    page.locator("#v2c-target textarea, #v2c-target input").first.fill("the plates")
    page.locator("#v2c-preposition input").first.click()
    page.locator("#v2c-preposition input").first.fill("onto")
    page.keyboard.press("Enter")
    assert clip_shown(page) == second  # no key fired while typing
    page.wait_for_function(
        "() => document.querySelector('#v2c-command textarea, #v2c-command input').value === 'put kettle onto plate'"
    )
    third = press_and_wait_saved(page, "Control+s", second)

    # 3: R rejects.
    page.locator("#v2c-progress").click()
    fourth = press_and_wait_saved(page, "r", third)
    assert fourth not in {first, second, third}

    page.reload()
    page.wait_for_function(
        "() => { const el = document.querySelector('#v2c-clip textarea, #v2c-clip input'); return el && el.value; }",
        timeout=30_000,
    )
    assert clip_shown(page) == fourth  # resumes at the first unreviewed clip
    assert "Reviewed 3 /" in page.locator("#v2c-progress").inner_text()
    page.wait_for_function(
        "clips => { const t = document.querySelector('#v2c-queue').innerText;"
        " return clips.every(c => t.includes(c)) && t.includes('rejected'); }",
        arg=[first, second, third],
        timeout=15_000,
    )
    table = page.locator("#v2c-queue").inner_text()
    assert "accepted" in table and "corrected" in table and "rejected" in table
    page.locator("#v2c-reviewer textarea, #v2c-reviewer input").first.fill("ana")
    page.locator("#v2c-progress").click()
    page.keyboard.press("k")
    assert wait_for_new_clip(page, fourth) == third
    assert "rejected" in page.locator("#v2c-info").inner_text()
    page.keyboard.press("k")
    assert wait_for_new_clip(page, third) == second
    assert "put kettle onto plate" in page.locator("#v2c-info").inner_text()

    # the export button writes the ground truth with the reviewed rows and without the rejected clip
    page.locator("#v2c-export").click()
    page.wait_for_selector("#v2c-exported", timeout=30_000)
    export = review_workspace.exports_dir / "review"
    rows = {}
    for split in ("train", "test", "test_novel", "self"):
        for row in load_export(export, split).to_pylist():
            rows[row["clip_id"]] = row
    assert rows[first]["provenance"] == "reviewed" and rows[first]["reviewer"] == "ana"
    assert rows[second]["command"] == "put kettle onto plate"
    assert third not in rows
    with ReviewStore(review_workspace.review_db_path) as store:
        assert [d.status for d in (store.latest_decision(c) for c in (first, second, third))] == [
            "accepted", "corrected", "rejected"]  # fmt: skip
    assert os.stat(review_workspace.clip_media_dir(first) / "video.webm").st_size > 0
