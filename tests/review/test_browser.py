"""The review page in a real browser: Debian's chromium (headless, 1280x720) driven by Playwright with the
keyboard only. Each test reproduces one defect of issue 10 and checks the journal (review.sqlite) for what
was stored, and the page for what the annotator saw."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from v2c_data.review.store import ReviewStore
from v2c_data.testing import free_port

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)"),
]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip
VIEWPORT = {"width": 1280, "height": 720}
REPO = Path(__file__).resolve().parents[2]



@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        chromium = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


class Tabs:
    """The module's page (``current``); ``renew`` closes its context and opens the next one."""

    def __init__(self, browser) -> None:
        self.browser, self.current = browser, None
        self.renew()

    def renew(self):
        if self.current is not None:
            self.current.context.close()
        tab = self.browser.new_context(viewport=VIEWPORT).new_page()
        tab.visited = set()  # the origins the page has been on: their storage is cleared before the next test
        tab.clocked = False  # a test that installs Playwright's fake clock sets it: the clock stays with the context
        tab.on("framenavigated", lambda frame: tab.visited.add("/".join(frame.url.split("/")[:3])))
        self.current = tab
        return tab


@pytest.fixture(scope="module")
def tab(browser):
    """One browser context and page per test module, which ``page`` clears before each test. A page load in
    the page's live renderer costs about a third of the CPU of one in a new context or a new page (a new
    renderer process, the Gradio app's JS compiled again)."""
    tabs = Tabs(browser)
    try:
        yield tabs
    finally:
        tabs.current.context.close()


@pytest.fixture
def page(tab):
    """The module's page as a fresh browser profile has it: on about:blank, no cookies, no localStorage or
    sessionStorage, no permissions granted, no fake clock, 1280x720, the mouse at 0,0 (checked before the test
    starts). A test that needs a second profile (a second reviewer) opens a context of its own."""
    if tab.current.clocked:  # Playwright cannot take its clock off a context: the next test gets a new one
        tab.renew()
    tab = tab.current
    ctx = tab.context
    if tab.url.startswith("http"):  # sessionStorage belongs to the tab: cleared from its page (no test leaves two)
        tab.evaluate("sessionStorage.clear()")
    tab.goto("about:blank")  # the last test's page is gone, its scripts with it, before its storage is cleared
    cdp = ctx.new_cdp_session(tab)
    try:
        for site in sorted(o for o in tab.visited if o.startswith("http")):  # localStorage, IndexedDB, caches
            cdp.send("Storage.clearDataForOrigin", {"origin": site, "storageTypes": "all"})
    finally:
        cdp.detach()
    tab.visited.clear()
    ctx.clear_cookies()
    ctx.clear_permissions()
    tab.set_viewport_size(VIEWPORT)
    tab.mouse.move(0, 0)
    assert ctx.storage_state() == {"cookies": [], "origins": []}
    assert tab.evaluate("typeof globalThis.__pwClock") == "undefined"  # real timers (no test's clock)
    return tab


def open_page(page, url: str, reviewer: str | None = "ana", path: str = ""):
    """Load the page; type the reviewer name (focus starts in the empty name field) and Esc to the clip."""
    page.goto(url.rstrip("/") + "/" + path)
    page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
    if reviewer and page.evaluate("document.activeElement.id") == "v2c-reviewer":
        page.keyboard.type(reviewer)
        page.keyboard.press("Enter")
        page.wait_for_function("() => window.v2c.state.view && !window.v2c.state.busy", timeout=15_000)
    return page


def shown(page) -> str:
    return page.locator("#v2c-clip").inner_text()


def status(page) -> str:
    return page.locator("#v2c-status").inner_text()


def wait_status(page, text: str, timeout: float = 15_000) -> str:
    page.wait_for_function("t => document.getElementById('v2c-status').innerText.includes(t)", arg=text,
                           timeout=timeout)  # fmt: skip
    return status(page)


def wait_idle(page) -> None:
    """Until no request of the page is in flight."""
    page.wait_for_function("() => !window.v2c.state.busy", timeout=15_000)
    page.wait_for_timeout(300)
    page.wait_for_function("() => !window.v2c.state.busy", timeout=15_000)


def journal(ws, after: int = 0) -> list[dict]:
    with ReviewStore(ws.review_db_path) as store:
        return [r for r in store.to_table().to_pylist() if r["revision"] > after]


def head(ws) -> int:
    with ReviewStore(ws.review_db_path) as store:
        return store.head_revision()


def in_viewport(page, selector: str) -> dict:
    box = page.locator(selector).first.bounding_box()
    assert box is not None, f"{selector} is not rendered"
    assert box["x"] >= 0 and box["y"] >= 0, (selector, box)
    assert box["x"] + box["width"] <= VIEWPORT["width"] + 0.5, (selector, box)
    assert box["y"] + box["height"] <= VIEWPORT["height"] + 0.5, (selector, box)
    return box


def test_layout_fits_1280x720_and_tells_where_scores_come_from(running_app, page, tmp_path):
    open_page(page, running_app[0])
    page.wait_for_function("() => document.getElementById('v2c-video').readyState >= 2", timeout=15_000)
    assert in_viewport(page, "#v2c-video")["width"] >= 480
    for selector in ["#v2c-predicted", "#v2c-label", "#v2c-object", "#v2c-preposition", "#v2c-target",
                     "#v2c-command", "#v2c-note", "#v2c-accept", "#v2c-correct", "#v2c-reject", "#v2c-flag",
                     "#v2c-skip", "#v2c-undo", "#v2c-next", "#v2c-previous", "#v2c-status", "#v2c-actions",
                     "#v2c-timeline", "#v2c-progress", "#v2c-reviewer"]:  # fmt: skip
        in_viewport(page, selector)
    page.wait_for_selector("#v2c-queue tbody tr")
    for th in page.locator("#v2c-queue th").all():  # every column shows, none wraps or is cut
        box = th.bounding_box()
        assert box["width"] > 10 and box["height"] < 24 and box["x"] + box["width"] <= VIEWPORT["width"]
        assert th.evaluate("el => el.scrollWidth <= el.clientWidth"), th.inner_text()
    assert page.evaluate("document.documentElement.scrollHeight <= innerHeight + 1")
    assert page.locator("#v2c-score").inner_text() == "action score 0.40 (model)"  # what the number is
    assert page.locator(".v2c-mark").count() == 1  # the keyframe, on the timeline
    # `make docs-pictures` sets V2C_DOCS_PICTURES=docs/assets: this screenshot is the docs' picture of the page
    pictures = Path(os.environ.get("V2C_DOCS_PICTURES") or tmp_path)
    page.screenshot(path=str(pictures / "review-page.png"))


def test_tab_walk_does_not_cross_filters_or_swap_the_clip(running_app, page):
    open_page(page, running_app[0])
    clip = shown(page)
    page.keyboard.press("o")
    page.keyboard.press("Control+a")
    page.keyboard.type("kettle")
    visited = []
    for _ in range(16):
        page.keyboard.press("Tab")
        visited.append(page.evaluate("(() => { const a = document.activeElement; "
                                     "return (a.closest('#v2c-drawer') ? 'DRAWER:' : '') + (a.id || a.tagName); })()"))
    assert not [v for v in visited if v.startswith("DRAWER:")], visited
    assert "v2c-target" in visited and "v2c-accept" in visited
    assert shown(page) == clip and page.locator("#v2c-object").input_value() == "kettle"
    # the page itself is never selected (at most the focused field's own text, as Tab selects it)
    assert page.evaluate("['', document.activeElement.value].includes(String(getSelection()))")


def test_burst_enter_stores_each_clip_once_with_its_own_base_revision(running_app, page, review_workspace):
    open_page(page, running_app[0])
    start = head(review_workspace)
    first = shown(page)
    for _ in range(5):
        page.keyboard.press("Enter")
        page.wait_for_timeout(40)
    wait_idle(page)
    rows = journal(review_workspace, start)
    clips = [r["clip_id"] for r in rows]
    assert rows and clips[0] == first and len(clips) == len(set(clips)), clips
    assert all(r["status"] == "accepted" and r["base_revision"] is None and not r["conflict"] for r in rows), rows
    if len(rows) < 5:
        assert "ignored: still waiting for the server" in page.evaluate("window.v2c.statusLog.join(' | ')")


def test_flag_note_then_enter_enter_flags_only_the_clip_in_view(running_app, page, review_workspace):
    open_page(page, running_app[0])
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("f")
    assert page.evaluate("document.activeElement.id") == "v2c-note"
    assert "Type what needs a second look" in status(page)
    page.keyboard.type("two cups?")
    page.keyboard.press("Enter")
    page.keyboard.press("Enter")
    wait_idle(page)
    rows = journal(review_workspace, start)
    assert rows[0]["clip_id"] == clip and rows[0]["status"] == "flagged" and rows[0]["note"] == "two cups?"
    assert all(r["note"] for r in rows if r["status"] == "flagged")
    assert all(r["status"] != "flagged" for r in rows[1:])  # the next clip is never flagged by the second Enter
    assert page.evaluate("document.activeElement.id") == "v2c-stage"  # focus is back on the clip


@pytest.mark.parametrize(("name", "shown_error"), [
    ("<img src=x onerror=alert(1)>", "has '<', '=', '(', '1', ')': use letters, spaces, hyphens"),
    ("<b>cup</b>", "has '<', '>', '/': use letters, spaces, hyphens"),
])  # fmt: skip
def test_junk_names_are_refused_visibly(running_app, page, review_workspace, name, shown_error):
    open_page(page, running_app[0])
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("o")
    page.keyboard.press("Control+a")
    page.keyboard.type(name)
    page.keyboard.press("Enter")
    text = wait_status(page, "Refused:")
    assert shown_error in text and page.locator("#v2c-status.error").is_visible()
    in_viewport(page, "#v2c-status")
    assert shown(page) == clip and journal(review_workspace, start) == []
    assert not page.evaluate("window.alerted === true")


def test_a_new_name_needs_a_visible_confirmation_and_is_recorded_as_new(running_app, page, review_workspace):
    open_page(page, running_app[0])
    start = head(review_workspace)
    clip = shown(page)
    page.keyboard.press("2")  # pick
    page.keyboard.press("o")
    page.keyboard.press("Control+a")
    page.keyboard.type("zorblat")
    page.keyboard.press("Enter")
    asked = wait_status(page, "New name:")
    assert "object “zorblat” is not in annotations/objects.yaml" in asked and journal(review_workspace, start) == []
    assert page.locator("#v2c-status.ask").is_visible()
    page.keyboard.press("Enter")
    wait_status(page, f"Saved {clip}: corrected pick zorblat")
    rows = journal(review_workspace, start)
    assert [(r["clip_id"], r["command"], r["new_names"]) for r in rows] == [(clip, "pick zorblat", "zorblat")]


def test_excluded_clips_only_on_purpose(running_app, page, review_workspace):
    excluded = {c["clip_id"] for c in review_workspace.load_clips().to_pylist() if c["split"] == "excluded"}
    open_page(page, running_app[0])
    page.wait_for_selector("#v2c-queue tbody tr")
    listed = set(page.locator("#v2c-queue tbody tr").evaluate_all("rows => rows.map(r => r.dataset.clip)"))
    assert listed and not listed & excluded and shown(page) not in excluded
    page.keyboard.press("/")  # the drawer: focus on the split filter
    assert page.evaluate("document.activeElement.dataset.filter") == "split"
    page.keyboard.type("ex")  # select "excluded"
    page.wait_for_function("ex => ex.includes(document.getElementById('v2c-clip').innerText)", arg=sorted(excluded))
    page.keyboard.press("Escape")
    assert page.locator("#v2c-excluded").is_visible()
    assert "re-includes it in the export" in page.locator("#v2c-excluded").inner_text()
    clip = shown(page)
    start = head(review_workspace)
    page.keyboard.press("2")
    page.keyboard.press("o")
    page.keyboard.press("Control+a")
    page.keyboard.type("cup")
    page.keyboard.press("Control+s")
    wait_status(page, f"Saved {clip}: corrected pick cup")
    assert [r["clip_id"] for r in journal(review_workspace, start)] == [clip]


def test_reload_keeps_the_place_and_the_reviewer(running_app, page):
    open_page(page, running_app[0], reviewer="gil")
    page.keyboard.press("j")
    page.wait_for_function("() => !window.v2c.state.busy && location.search.startsWith('?clip=')")
    page.keyboard.press("j")
    wait_idle(page)
    clip = shown(page)
    assert page.evaluate("decodeURIComponent(location.search)") == f"?clip={clip}"
    page.reload()
    page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
    assert shown(page) == clip and page.locator("#v2c-reviewer").input_value() == "gil"


def test_two_reviewers_start_apart_and_a_conflict_is_shown_to_both(running_app, browser, page, review_workspace):
    other = browser.new_context(viewport=VIEWPORT)  # ben's own profile (the reviewer name is kept in it)
    try:
        ana = open_page(page, running_app[0], reviewer="ana2")
        ben = open_page(other.new_page(), running_app[0], reviewer="ben2")
        assert shown(ana) != shown(ben)  # two reviewers do not start on the same clip
        clip = shown(ana)
        ben.goto(running_app[0] + f"?clip={clip}")
        ben.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
        assert shown(ben) == clip
        ben.keyboard.press("r")
        wait_status(ben, f"Saved {clip}: rejected")
        ana.keyboard.press("Enter")  # ana still sees the clip as it was before ben's save
        told = wait_status(ana, "conflict on")
        assert f"conflict on {clip}: ben2 saved it (rejected" in told and "'conflict' queue" in told
        ben.keyboard.press("j")  # ben's next action tells him
        ben.wait_for_function("c => document.getElementById('v2c-notices').innerText.includes(c)", arg=clip)
        notice = ben.locator("#v2c-notices").inner_text()
        assert "ana2 saved" in notice and "over your rejected" in notice
        in_viewport(ben, "#v2c-notices div")
        ana.keyboard.press("/")
        ana.keyboard.press("Tab")
        ana.keyboard.press("Tab")
        ana.keyboard.press("Tab")  # split -> action -> object set -> status
        assert ana.evaluate("document.activeElement.dataset.filter") == "status"
        ana.keyboard.type("con")  # the adjudication queue (type-ahead passes "corrected" on the way)
        ana.wait_for_function("() => document.activeElement.value === 'conflict' && !window.v2c.state.busy")
        wait_idle(ana)
        assert shown(ana) == clip and ana.locator("#v2c-where").inner_text() == "1 of 1 in this queue"
    finally:
        other.close()


def test_export_on_an_existing_name_asks_before_replacing(running_app, page, review_workspace):
    open_page(page, running_app[0])
    page.keyboard.press("/")
    for _ in range(6):
        page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.id") == "v2c-export-name"
    page.keyboard.press("Control+a")
    page.keyboard.type("ui-twice")
    page.keyboard.press("Enter")
    wait_status(page, "Exported")
    manifest = review_workspace.exports_dir / "ui-twice" / "manifest.json"
    before = manifest.stat().st_mtime_ns
    page.keyboard.press("/")
    for _ in range(6):
        page.keyboard.press("Tab")
    page.keyboard.press("Enter")
    asked = wait_status(page, "exists. Enter: replace it")
    assert "Export “ui-twice” exists" in asked and page.locator("#v2c-status.ask").is_visible()
    page.keyboard.press("Escape")
    wait_status(page, "Export kept")
    assert manifest.stat().st_mtime_ns == before
    page.keyboard.press("/")
    for _ in range(6):
        page.keyboard.press("Tab")
    page.keyboard.press("Enter")
    wait_status(page, "exists. Enter: replace it")
    page.keyboard.press("Enter")
    wait_status(page, "replaced the old one")
    assert manifest.stat().st_mtime_ns != before


def test_undo_key_restores_and_names_the_undoer(running_app, page, review_workspace):
    open_page(page, running_app[0], reviewer="hal")
    clip = shown(page)
    page.keyboard.press("r")
    wait_status(page, f"Saved {clip}: rejected")
    page.keyboard.press("Control+z")
    wait_status(page, "Undone revision")
    assert shown(page) == clip
    row = journal(review_workspace)[-1]
    assert (row["clip_id"], row["reviewer"], row["status"], row["author"]) == (clip, "hal", "undone", None)


ZYGOTE = r"""
import json, os, signal, sys, traceback
from v2c_data.review.app import launch  # imported once: each server is a fork of this process
signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the kernel reaps the servers
for line in sys.stdin:
    job = json.loads(line)
    pid = os.fork()
    if pid == 0:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        null = os.open(os.devnull, os.O_RDWR)
        log = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        os.dup2(null, 0), os.dup2(null, 1), os.dup2(log, 2)
        try:
            launch(job["root"], port=job["port"], auth_file=job["auth_file"])
        except BaseException:
            traceback.print_exc()  # into the log: the exit below skips Python's own report
        finally:
            os._exit(1)
    print(pid, flush=True)
"""


class Forked:
    """A review server forked from the module's zygote (not this process's child: it is gone once it ends)."""

    def __init__(self, pid: int, log: Path) -> None:
        self.pid, self.log = pid, log

    def poll(self) -> int | None:
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return -signal.SIGKILL
        # a zombie not reaped yet has ended too, once all its threads have (the last one closes its sockets)
        for task in Path(f"/proc/{self.pid}/task").glob("*"):
            try:
                if (task / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                    return None
            except (FileNotFoundError, ProcessLookupError):
                continue  # that thread is gone
        return -signal.SIGKILL

    def wait(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while (code := self.poll()) is None:
            if time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(f"review server {self.pid}", timeout)
            time.sleep(0.05)
        return code

    def kill(self) -> None:
        if self.poll() is None:
            os.kill(self.pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    """Starts review servers as `v2c review` would (a fresh ``launch`` in a new process), for the tests that
    stop, kill and restart them: a process that imported the review app (Gradio: 4-5 CPU-s) once forks each."""
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-c", ZYGOTE], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)  # fmt: skip
    folder = tmp_path_factory.mktemp("servers")
    started: list[Forked] = []

    def start(root: Path, port: int, auth_file: Path | None = None) -> Forked:
        log = folder / f"server-{len(started)}.log"
        proc.stdin.write(json.dumps({"root": str(root), "port": port, "auth_file": auth_file and str(auth_file),
                                     "log": str(log)}) + "\n")  # fmt: skip
        proc.stdin.flush()
        started.append(Forked(int(proc.stdout.readline()), log))
        return started[-1]

    try:
        yield start
    finally:
        for server in started:
            server.kill()
        proc.kill()
        proc.wait(timeout=10)


def start_server(zygote, ws_root: Path, port: int, auth_file: Path | None = None, ready: int = 200) -> Forked:
    """A review server of ``ws_root`` on ``port``, once its API answers (``ready``: 401 under a login)."""
    import httpx

    server = zygote(ws_root, port, auth_file)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and server.poll() is None:
        try:  # the API is mounted before the page is served
            if httpx.get(f"http://127.0.0.1:{port}/v2c/api/ping", timeout=1).status_code == ready:
                return server
        except httpx.HTTPError:
            time.sleep(0.2)
    server.kill()
    raise AssertionError(f"review server did not start: {server.log.read_text()[-2000:]}")


def test_kill_9_mid_burst_keeps_every_confirmed_decision(review_workspace, page, zygote, tmp_path):
    import shutil

    root = tmp_path / "ws"
    shutil.copytree(review_workspace.root, root, ignore=shutil.ignore_patterns("review.sqlite*", "exports"))
    port = free_port()
    server = start_server(zygote, root, port)
    try:
        open_page(page, f"http://127.0.0.1:{port}/", reviewer="ida")
        page.evaluate("""() => { window.confirmed = [];
            new MutationObserver(() => { const t = document.getElementById('v2c-status').innerText;
              const m = t.match(/^Saved (\\S+): .*\\(revision (\\d+)\\)/);
              if (m) window.confirmed.push([m[1], Number(m[2])]); })
            .observe(document.getElementById('v2c-status'),
                     {childList: true, characterData: true, subtree: true}); }""")
        for i in range(12):
            page.keyboard.press("Enter")
            page.wait_for_timeout(60)
            if i == 6:
                os.kill(server.pid, signal.SIGKILL)
        server.wait(timeout=10)
        wait_idle(page)
        confirmed = page.evaluate("window.confirmed")
        assert confirmed, "no decision was confirmed before the kill"
        assert "Not confirmed yet: the server did not answer" in status(page)  # the decision is kept
        server = start_server(zygote, root, port)
        page.wait_for_function("() => !window.v2c.state.pending && !window.v2c.state.busy", timeout=60_000)
        assert "Saved" in status(page)  # the kept decision: confirmed, or resent with its id
        with ReviewStore(root / "review.sqlite") as store:
            stored = {(r["clip_id"], r["revision"]) for r in store.to_table().to_pylist()}
            assert store.integrity_check() == "ok"
        assert {tuple(c) for c in confirmed} <= stored
        with ReviewStore(root / "review.sqlite") as store:
            ids = [r["decision_id"] for r in store.to_table().to_pylist()]
            assert len(ids) == len(set(ids))  # never a decision twice
        clip = shown(page)  # the page goes on against the restarted server
        page.keyboard.press("Enter")
        wait_status(page, f"Saved {clip}")
    finally:
        server.kill()
        server.wait(timeout=10)


def test_a_link_to_an_unknown_clip_says_so_and_opens_the_queue(running_app, page):
    open_page(page, running_app[0], reviewer=None, path="?clip=ssv2:404404")
    text = wait_status(page, "Refused: clip 'ssv2:404404' is not in this workspace")
    assert page.locator("#v2c-status.error").is_visible() and "pick one from the queue" in text
    assert shown(page).startswith("ssv2:") and shown(page) != "ssv2:404404"


def test_the_score_line_says_which_number_it_shows(review_workspace, page, tmp_path):
    """The line above the proposed command names its score's source: the trajectory prior's score of the label's
    action, the prior's proposal without a command (once shown as "top-1 0.000"), a score copied from the label."""
    import shutil

    import pyarrow.parquet as pq

    from v2c_data import schema
    from v2c_data.review.app import launch

    root = tmp_path / "ws"
    shutil.copytree(review_workspace.root, root, ignore=shutil.ignore_patterns("review.sqlite*", "exports"))
    rows = pq.read_table(root / "predictions" / "run1.parquet").to_pylist()[:3]
    rows[0]["action_source"] = "label_prior"  # score 0.9
    rows[1].update(action_source="prior", command=None)  # score 0.8, no object named
    rows[2]["action_source"] = "label"
    pq.write_table(schema.from_rows(rows, schema.PREDICTIONS, "run2"), root / "predictions" / "run2.parquet")
    port = free_port()
    demo, app = launch(root, port=port, run=root / "predictions" / "run2.parquet", block=False)
    try:
        url = f"http://127.0.0.1:{port}/"
        open_page(page, url)  # the uncertainty order's first clip: the one without a command (score 0), then 0.9
        expected = [
            (rows[1]["clip_id"], "action score 0.80 (trajectory prior) · no command: first in uncertainty order"),
            (rows[0]["clip_id"], "action score 0.90 (trajectory prior of the label's action)"),
            (rows[2]["clip_id"], "score: label (copied from the label, not a confidence)"),
        ]
        for i, (clip, note) in enumerate(expected):
            if i == 1:
                page.keyboard.press("j")
            elif i == 2:  # no score: among the clips without one, in id order
                page.goto(f"{url}?clip={clip}")
            page.wait_for_function("c => window.v2c && window.v2c.state.view && window.v2c.state.view.clip === c && "
                                   "!window.v2c.state.busy", arg=clip, timeout=15_000)  # fmt: skip
            assert page.locator("#v2c-score").inner_text() == note
            line, sources = page.locator("#v2c-score").bounding_box(), page.locator("#v2c-sources").bounding_box()
            assert line["y"] + line["height"] <= sources["y"] + 0.5  # above the sources, not over them
    finally:
        demo.close()
        app.close()
