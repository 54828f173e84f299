# ruff: noqa: F811 - the tests take the imported fixtures (browser, tab, page) as arguments
"""The review page's last wrong-field paths, the blind summary and the legibility fixes (issue 34, items 1-8):
each test is one item, driven by keyboard or mouse in Debian's chromium against the real server, checking the
journal (review.sqlite) for what was stored and the page for what the annotator saw."""

from __future__ import annotations

import shutil
import uuid

import cv2
import httpx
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
from test_browser_intent import active, open_clip

from v2c_data.review.app import launch
from v2c_data.review.store import ReviewStore
from v2c_data.testing import free_port

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)"),
]


def transfer_clips(ws) -> list[dict]:
    """Predicted clips whose proposal is a transfer with a target (put / pour / move ... onto / into ...)."""
    clips = {c["clip_id"]: c for c in ws.load_clips().to_pylist()}
    found = [clips[c] for c in ws.predicted[:-1] if clips[c]["target"] and clips[c]["primitive"] in ("put", "pour",
                                                                                                     "move")]
    assert len(found) >= 3, found
    return found


def watch_clips(page) -> None:
    """Record every clip id the panel shows (window.shownClips), however briefly."""
    page.evaluate("""() => { window.shownClips = [document.getElementById('v2c-clip').innerText];
        new MutationObserver(() => window.shownClips.push(document.getElementById('v2c-clip').innerText))
          .observe(document.getElementById('v2c-clip'), {childList: true, characterData: true, subtree: true}); }""")


# ---- 1: the question goes back to the field it is about ------------------------------------------------
def test_edit_the_name_returns_to_the_target_the_question_was_about(running_app, page, review_workspace):
    clip = transfer_clips(review_workspace)[0]
    open_clip(page, running_app[0], clip["clip_id"], reviewer="ada")
    start = head(review_workspace)
    before = page.locator("#v2c-object").input_value()
    page.keyboard.press("t")
    page.keyboard.type("zorbo")
    page.keyboard.press("Enter")
    asked = wait_status(page, "New name:")
    assert "target “zorbo”" in asked and "edit the target" in asked
    assert page.locator("#v2c-edit").inner_text() == "Edit the target (Esc)"
    page.keyboard.press("Escape")
    assert "Not saved: edit the target" in status(page)
    assert active(page) == "v2c-target"
    assert page.evaluate("getSelection().toString() || document.activeElement.value.substring("
                         "document.activeElement.selectionStart, document.activeElement.selectionEnd)") == "zorbo"
    page.keyboard.type("zorbu")  # asked again; this time the mouse answers "edit"
    page.keyboard.press("Enter")
    wait_status(page, "target “zorbu”")
    page.locator("#v2c-edit").click()
    assert active(page) == "v2c-target" and page.locator("#v2c-object").input_value() == before
    page.keyboard.type("plate")
    page.keyboard.press("Enter")
    wait_status(page, f"Saved {clip['clip_id']}")
    rows = journal(review_workspace, start)
    assert [(r["clip_id"], r["object"], r["target"]) for r in rows] == [(clip["clip_id"], clip["object"], "plate")]


# ---- 3, 4: what the grammar drops is shown as dropped; the select shows what will be stored --------------
def test_fields_the_grammar_drops_are_greyed_and_a_typed_target_is_asked_about(running_app, page,
                                                                               review_workspace):  # fmt: skip
    first, second = transfer_clips(review_workspace)[:2]
    open_clip(page, running_app[0], first["clip_id"], reviewer="bea")
    start = head(review_workspace)
    assert page.locator("#v2c-target").input_value() == first["target"]
    page.keyboard.press("2")  # pick: takes no target
    assert "v2c-dropped" in page.locator("#v2c-target-label").get_attribute("class")
    assert "v2c-dropped" in page.locator("#v2c-preposition-label").get_attribute("class")
    assert f"pick takes no target: “{first['target']}” is not stored" in page.locator("#v2c-dropped").inner_text()
    page.wait_for_function("o => document.getElementById('v2c-command').innerText.startsWith(`pick ${o}`)",
                           arg=first["object"])  # fmt: skip
    page.keyboard.press("4")  # put: the target counts again
    assert "v2c-dropped" not in (page.locator("#v2c-target-label").get_attribute("class") or "")
    page.keyboard.press("2")
    page.keyboard.press("Enter")  # stored as shown: no target, no question (the reviewer typed none)
    wait_status(page, f"Saved {first['clip_id']}: corrected pick {first['object']}")
    # a typed target on a touch clip is asked about, never dropped without a word
    open_clip(page, running_app[0], second["clip_id"], reviewer="bea")
    watch_clips(page)
    page.keyboard.press("1")  # touch
    page.keyboard.press("t")
    page.keyboard.type("spoon")
    assert "touch takes no target: “spoon” is not stored" in page.locator("#v2c-dropped").inner_text()
    page.keyboard.press("Enter")
    asked = wait_status(page, "touch takes no target")
    assert "“spoon” will not be stored" in asked and page.locator("#v2c-question").is_visible()
    assert page.locator("#v2c-confirm").inner_text() == "Save without the target (Enter)"
    assert set(page.evaluate("window.shownClips")) == {second["clip_id"]}  # the page knew it would ask: no next clip
    assert [r["clip_id"] for r in journal(review_workspace, start)] == [first["clip_id"]]
    page.keyboard.press("Escape")
    assert active(page) == "v2c-target"  # back to the field the question is about
    page.keyboard.press("Enter")
    wait_status(page, "touch takes no target")
    page.locator("#v2c-confirm").click()
    wait_status(page, f"Saved {second['clip_id']}")
    rows = journal(review_workspace, start)
    assert [(r["clip_id"], r["action"], r["preposition"], r["target"], r["command"]) for r in rows] == [
        (first["clip_id"], "pick", None, None, f"pick {first['object']}"),
        (second["clip_id"], "touch", None, None, f"touch {second['object']}")]


def test_the_preposition_select_shows_the_preposition_that_will_be_stored(running_app, page, review_workspace):
    clip = transfer_clips(review_workspace)[2]  # a clip no other test decides
    open_clip(page, running_app[0], clip["clip_id"], reviewer="cai")
    start = head(review_workspace)
    page.keyboard.press("4")  # put, with the clip's target
    for _ in range(page.evaluate("document.getElementById('v2c-preposition').selectedIndex")):
        page.keyboard.press("Shift+P")  # back to the empty choice: the grammar's default
    select = page.locator("#v2c-preposition")
    assert select.input_value() == ""
    shown_text = select.evaluate("s => s.options[s.selectedIndex].text")
    assert shown_text == "onto (default)", shown_text
    assert "Preposition: onto (default)" in status(page)
    page.wait_for_function("c => document.getElementById('v2c-command').innerText.startsWith(c)",
                           arg=f"put {clip['object']} onto {clip['target']}")  # fmt: skip
    page.keyboard.press("9")  # pour: its own default
    assert select.evaluate("s => s.options[s.selectedIndex].text") == "into (default)"
    page.keyboard.press("4")
    page.keyboard.press("Control+s")
    wait_status(page, f"Saved {clip['clip_id']}")
    assert [(r["preposition"], r["command"]) for r in journal(review_workspace, start)] == [
        ("onto", f"put {clip['object']} onto {clip['target']}")]


# ---- 5, 6: an unsavable clip stays; refusals and prompts say the right thing, focus goes to the fix --------
def test_enter_on_a_clip_that_cannot_be_saved_never_shows_the_next_clip(running_app, page, review_workspace):
    clips = review_workspace.load_clips().to_pylist()
    unlabelled = next(c["clip_id"] for c in clips if c["split"] == "unlabelled" and not c["primitive"])
    open_clip(page, running_app[0], unlabelled, reviewer="dov")
    start = head(review_workspace)
    watch_clips(page)
    page.keyboard.press("Enter")  # no action, no object
    told = wait_status(page, "Refused:")
    assert "an accepted decision needs an action" in told
    assert set(page.evaluate("window.shownClips")) == {unlabelled}
    labelled = transfer_clips(review_workspace)[0]["clip_id"]
    open_clip(page, running_app[0], labelled, reviewer="dov")
    watch_clips(page)
    page.keyboard.press("o")
    page.keyboard.press("Backspace")  # the whole name was selected: blank
    page.keyboard.press("Escape")
    page.wait_for_function("() => document.getElementById('v2c-command').innerText.includes('needs an object')")
    assert "an accepted decision needs an object name" in page.locator("#v2c-command").inner_text()
    assert active(page) == "v2c-stage"
    page.keyboard.press("Enter")
    told = wait_status(page, "Refused:")
    assert "an accepted decision needs an object name" in told and "a accepted" not in told
    assert active(page) == "v2c-object"  # focus goes to the field to fix
    assert set(page.evaluate("window.shownClips")) == {labelled}
    assert journal(review_workspace, start) == []


def test_flag_cancel_and_a_save_under_an_adjudication_say_so(running_app, page, review_workspace):
    clip = transfer_clips(review_workspace)[0]["clip_id"]
    with ReviewStore(review_workspace.review_db_path) as store:  # an adjudicator settled the clip before
        store.record(clip, "judge", "adjudicated", action="put", object="cup", target="plate",
                     decision_id=str(uuid.uuid4()))  # fmt: skip
    open_clip(page, running_app[0], clip, reviewer="eli")
    page.keyboard.press("f")
    assert "Type what needs a second look" in status(page) and active(page) == "v2c-note"
    page.keyboard.press("Escape")
    assert status(page) == "Flag cancelled: nothing saved." and active(page) == "v2c-stage"
    page.keyboard.press("r")
    told = wait_status(page, f"Saved {clip}: rejected")
    assert "the adjudication (revision" in told and "still decides this clip's export" in told
    with ReviewStore(review_workspace.review_db_path) as store:
        assert store.latest_decision(clip).status == "adjudicated"  # what the status line said


# ---- 7: 1024x640: whole queue columns, legible captions -------------------------------------------------
QUEUE_VALUES = {  # the longest values each narrow queue column shows
    1: ["split", "train", "test", "novel", "self", "unlab.", "excl."],
    2: ["act", "touch", "pick", "move", "put", "open", "close", "push", "pull", "pour", "drop"],
    3: ["score", "0.00", "label", "—"],
    4: ["st", "—", "ok", "fix", "rej", "flag!", "adj", "2nd"],
}


def luminance(bgr) -> float:
    def channel(v):
        v = v / 255
        return v / 12.92 if v <= 0.03928 else ((v + 0.055) / 1.055) ** 2.4

    b, g, r = (channel(float(v)) for v in bgr)
    return 0.2126 * r + 0.7152 * g + 0.0722 * b


@pytest.mark.parametrize("size", [(1024, 640), (1280, 720)])
def test_queue_columns_are_whole_and_video_captions_legible(running_app, page, review_workspace, tmp_path, size):
    page.set_viewport_size({"width": size[0], "height": size[1]})
    clip = review_workspace.predicted[0]
    open_clip(page, running_app[0], clip, reviewer="fay")
    page.wait_for_selector("#v2c-queue tbody tr")
    for column, values in QUEUE_VALUES.items():  # each value, in the cell's own font, fits the cell
        fits = page.evaluate("""([col, values]) => {
            const td = document.querySelector('#v2c-queue tbody tr').cells[col];
            const probe = document.createElement('span'); probe.style.font = getComputedStyle(td).font;
            probe.style.position = 'absolute'; document.body.appendChild(probe);
            const pad = parseFloat(getComputedStyle(td).paddingLeft) + parseFloat(getComputedStyle(td).paddingRight);
            const out = values.map(v => { probe.textContent = v; return [v, probe.getBoundingClientRect().width,
              td.clientWidth - pad]; });
            probe.remove(); return out; }""", [column, values])  # fmt: skip
        assert all(w <= room + 0.5 for _, w, room in fits), fits
    for cell in page.locator("#v2c-queue tbody td:nth-child(-n+5), #v2c-queue th").all():
        assert cell.evaluate("c => c.scrollWidth <= c.clientWidth"), cell.inner_text()
    page.wait_for_function("() => document.getElementById('v2c-video').readyState >= 2", timeout=15_000)
    view = page.evaluate("window.v2c.state.view")
    sel = next(s for s in view["selections"] if s["role"] == "object")
    page.evaluate("f => { const v = document.getElementById('v2c-video'); v.pause(); v.currentTime = f; }",
                  (sel["frame"] + 0.2) / view["fps"])  # fmt: skip
    page.wait_for_function("() => window.v2c.captions.length > 0")
    page.wait_for_timeout(200)
    caption = page.evaluate("window.v2c.captions[0]")
    assert caption["text"] == f"object: {sel['name']}" and "bold 14px" in caption["font"]
    stage = page.locator("#v2c-stage")
    image = cv2.imdecode(np.frombuffer(stage.screenshot(path=str(tmp_path / "stage.png")), np.uint8),
                         cv2.IMREAD_COLOR)  # fmt: skip
    x, y, w, h = (int(round(caption[k])) for k in ("x", "y", "w", "h"))
    chip = image[y + 1 : y + h - 1, x + 1 : x + w - 1].reshape(-1, 3).astype(int)
    lum = np.array([luminance(p) for p in chip])
    background = np.median(chip[lum < np.median(lum) + 0.05], axis=0)
    brightest = chip[lum.argmax()]
    share_bg = np.mean(np.abs(chip - background).max(axis=1) < 12)
    assert share_bg > 0.5, share_bg  # a solid chip behind the text, not the video's pixels
    contrast = (luminance(brightest) + 0.05) / (luminance(background) + 0.05)
    assert contrast >= 4.5, (contrast, background, brightest)


# ---- 8: the background retrain's message, when it happens --------------------------------------------------
def test_a_background_retrain_message_shows_when_it_happens(review_workspace, page, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(review_workspace.root, root, ignore=shutil.ignore_patterns("review.sqlite*", "exports"))
    port = free_port()
    demo, app = launch(root, port=port, block=False, learn_every=1)  # a retrain after every decision
    try:  # the first one ends at once (one decision is too few to learn from): the page is told as of any end
        open_page(page, f"http://127.0.0.1:{port}/", reviewer="gus")
        clip = shown(page)
        page.keyboard.press("Enter")
        wait_status(page, f"Saved {clip}")
        assert app.learner.status()["state"] in ("training", "failed")
        requests = []
        page.on("request", lambda r: requests.append(r.url.rsplit("/", 1)[-1]) if "/v2c/api/" in r.url else None)
        assert app.learner.wait(120)
        page.wait_for_function("() => document.getElementById('v2c-notices').innerText.includes('retraining failed')",
                               timeout=30_000)  # no key pressed: the page asked by itself
        assert "retraining failed" in page.locator("#v2c-progress").inner_text()
        assert "at least 2 are needed to learn" in page.locator("#v2c-notices").inner_text()
        assert "progress" in requests and not {"view", "decide"} & set(requests), requests
    finally:
        demo.close()
        app.close()


# ---- 2: a blind second review learns nothing of how it compared ------------------------------------------
def test_no_answer_of_a_blind_second_review_changes_with_the_hidden_judgement(review_workspace, browser, tmp_path):
    root = tmp_path / "ws"
    shutil.copytree(review_workspace.root, root, ignore=shutil.ignore_patterns("review.sqlite*", "exports"))
    port = free_port()
    demo, app = launch(root, port=port, block=False, double_review=1.0)
    url = f"http://127.0.0.1:{port}"
    agreeing, differing = (c["clip_id"] for c in transfer_clips(review_workspace)[:2])
    try:
        with httpx.Client(base_url=url + "/v2c/api", timeout=30) as api:
            for clip, obj in ((agreeing, None), (differing, "kazoo")):  # the first judgements, hidden from ben
                shown_view = api.post("/view", json={"clip_id": clip, "step": 0, "reviewer": "Olga"}).json()["view"]
                fields = {k: shown_view["fields"][k] for k in ("action", "object", "preposition", "target")}
                body = {"kind": "accept", "clip_id": clip, "base_revision": None, "reviewer": "Olga", **fields,
                        "decision_id": str(uuid.uuid4()), "confirm_new": True, "object": obj or fields["object"]}
                assert api.post("/decide", json=body).status_code == 200

            def listed(status: str | None) -> list[str]:  # ben's queue under a status filter
                rows = api.post("/queue", json={"reviewer": "ben", "filters": {"status": status},  # scored first
                                                "page": 1}).json()["rows"]  # fmt: skip
                return [r["clip_id"] for r in rows if r["clip_id"] in (agreeing, differing)]

            # Olga accepted one and corrected the other: no status list of ben's tells which
            assert [listed(s) for s in ("accepted", "corrected", "rejected")] == [[], [], []]
            assert sorted(listed(None)) == sorted(listed("second_review")) == sorted([agreeing, differing])
            context = browser.new_context(viewport={"width": 1280, "height": 720})
            try:
                ben = context.new_page()
                bodies = []
                seen = {}
                for clip in (agreeing, differing):
                    open_clip(ben, url, clip, reviewer="ben")
                    assert ben.locator("#v2c-clip-status").inner_text() == "second review (blind)"
                    ben.keyboard.press("Enter")  # ben's blind judgement: the proposal, as shown
                    wait_status(ben, f"Saved {clip}")
                    wait_idle(ben)
                    ben.locator("#v2c-agreement").click()  # the summary, asked again
                    ben.wait_for_timeout(300)
                    wait_idle(ben)
                    summary = api.get("/agreement", params={"reviewer": "ben"}).json()
                    listed = api.post("/queue", json={"reviewer": "ben", "filters": {"status": "adjudicate"},
                                                      "page": 1}).json()["rows"]  # fmt: skip
                    for step in (0, -1, 1):  # what the page would get for it and around it, as ben
                        bodies.append(api.post("/view", json={"clip_id": clip, "step": step, "reviewer": "ben"}).text)
                    open_clip(ben, url, clip, reviewer="ben")  # the clip again, after the judgement
                    seen[clip] = {"bar": ben.locator("#v2c-agreement").inner_text(),
                                  "summary": {k: v for k, v in summary.items() if k not in ("double_reviewed",
                                                                                           "revision")},
                                  "listed": [r["clip_id"] for r in listed],
                                  "status": ben.locator("#v2c-clip-status").inner_text(),
                                  "reviewers": ben.locator("#v2c-history td:nth-child(3)").all_inner_texts()}
                    assert "Olga" not in ben.locator("body").inner_text()
                    assert "kazoo" not in ben.locator("body").inner_text()
            finally:
                context.close()
            for clip in seen:
                seen[clip]["bar"] = seen[clip]["bar"].split("·", 1)[1]  # past the double-reviewed count
            assert seen[agreeing] == seen[differing], seen
            assert seen[differing]["summary"]["adjudicate"] == 0 and seen[differing]["summary"]["kappa"] is None
            assert seen[differing]["status"] == "second review (blind) · yours: accepted"
            assert seen[differing]["reviewers"] == ["ben"]  # only ben's own row of the clip
            assert bodies and not [b for b in bodies if "Olga" in b or "kazoo" in b]
            # the judgements did differ: an adjudicator is told
            assert app.agreement("ben")["adjudicate"] == 0 and app.agreement("Olga")["adjudicate"] == 1
            app.everyone_adjudicates = True
            assert app.agreement(None)["adjudicate"] == 1 and app.agreement(None)["exact_match"] == 0.5
    finally:
        demo.close()
        app.close()
