# ruff: noqa: F811 - the tests take the imported fixtures (browser, tab, page, zygote) as arguments
"""Nothing is lost across a kill and a restart (issue 18 item 7): the review server under --auth, stopped with
SIGSTOP while a decision is in flight and killed with SIGKILL, restarted on the same port; the page keeps
the decision with its id until the server confirms it, asks after reconnecting whether it was stored, says
which, and resends it with the same id when it was not. The journal then holds it exactly once."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import pytest
from test_browser import (  # noqa: F401 - fixtures shared with the first browser tests
    CHROMIUM,
    browser,
    page,
    shown,
    start_server,
    status,
    tab,
    wait_status,
    zygote,
)

from v2c_data.review.store import ReviewStore
from v2c_data.testing import free_port

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)"),
]


def start(zygote, root: Path, port: int, users: Path):
    return start_server(zygote, root, port, auth_file=users, ready=401)  # 401: the API answers, not logged in


def stop(proc) -> None:
    proc.kill()
    proc.wait(timeout=10)


@pytest.fixture
def served(review_workspace, tmp_path):
    """A private copy of the workspace, a users file and a free port: (root, users, port)."""
    root = tmp_path / "ws"
    shutil.copytree(review_workspace.root, root, ignore=shutil.ignore_patterns("review.sqlite*", "exports",
                                                                              ".review-secret"))  # fmt: skip
    users = tmp_path / "users.json"
    users.write_text(json.dumps({"ida": "pw-ida"}))
    return root, users, free_port()


def login(ctx, url: str) -> None:
    answer = ctx.request.post(f"{url}/login", form={"username": "ida", "password": "pw-ida"})
    assert answer.status == 200, answer.text()


def open_logged_in(page, url: str):
    page.goto(url + "/")
    page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
    page.wait_for_function("() => window.v2c.state.view && !window.v2c.state.busy", timeout=15_000)
    assert page.locator("#v2c-reviewer").input_value() == "ida"
    return page


def stored(root: Path) -> list[dict]:
    with ReviewStore(root / "review.sqlite") as store:
        assert store.integrity_check() == "ok"
        return store.to_table().to_pylist()


def test_sigstop_in_flight_then_sigkill_and_restart_stores_the_decision_once_and_says_so(served, page, zygote):
    root, users, port = served
    url = f"http://127.0.0.1:{port}"
    server = start(zygote, root, port, users)
    try:
        login(page.context, url)
        open_logged_in(page, url)
        # 1. stopped with the request in flight, then let go: it was stored; the page asks and says so
        clip = shown(page)
        os.kill(server.pid, signal.SIGSTOP)
        page.keyboard.press("Enter")
        wait_status(page, "Not confirmed yet", timeout=30_000)
        assert "is kept (decision id" in status(page)
        os.kill(server.pid, signal.SIGCONT)
        told = wait_status(page, "Saved", timeout=60_000)
        assert clip in told
        said = " | ".join(page.evaluate("window.v2c.statusLog"))
        assert "never got it" not in said  # the server may have held the first send queued (issue 34 item 6)
        rows = [r for r in stored(root) if r["clip_id"] == clip]
        assert len(rows) == 1, rows
        # 2. stopped with the request in flight, then killed (never stored) and restarted: resent with the same id
        page.wait_for_function("c => window.v2c.state.view.clip !== c && !window.v2c.state.busy", arg=clip)
        second = shown(page)
        os.kill(server.pid, signal.SIGSTOP)
        page.keyboard.press("Enter")
        wait_status(page, "Not confirmed yet", timeout=30_000)
        pending = page.evaluate("window.v2c.state.pending.id")
        stop(server)
        server = start(zygote, root, port, users)  # the same cookie still logs ida in (signed, key in the workspace)
        told = wait_status(page, "Sent again after reconnecting", timeout=60_000)
        assert f"Saved {second}" in told
        rows = stored(root)
        assert [r["decision_id"] for r in rows].count(pending) == 1
        assert len({r["decision_id"] for r in rows}) == len(rows) and [r["clip_id"] for r in rows] == [clip, second]
    finally:
        stop(server)


def test_kill_mid_burst_then_a_new_login_resends_the_kept_decision_once(served, page, zygote):
    root, users, port = served
    url = f"http://127.0.0.1:{port}"
    server = start(zygote, root, port, users)
    try:
        login(page.context, url)
        open_logged_in(page, url)
        page.keyboard.press("Enter")
        wait_status(page, "Saved")
        os.kill(server.pid, signal.SIGSTOP)
        clip = shown(page)
        page.keyboard.press("Enter")  # in flight when the server dies
        page.keyboard.press("Enter")  # refused, said: one decision at a time
        wait_status(page, "Not confirmed yet", timeout=30_000)
        pending = page.evaluate("window.v2c.state.pending.id")
        stop(server)
        page.context.clear_cookies()  # the login is gone too
        server = start(zygote, root, port, users)
        told = wait_status(page, "log in", timeout=60_000)
        assert "sends it after the login" in told
        login(page.context, url)
        page.reload()  # the new page finds the kept decision, asks the server, resends it with the same id
        page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
        told = wait_status(page, f"Saved {clip}", timeout=60_000)
        rows = stored(root)
        assert [r["decision_id"] for r in rows].count(pending) == 1
        assert [r["clip_id"] for r in rows].count(clip) == 1 and len(rows) == 2
        assert page.evaluate("localStorage.getItem('v2c-pending:ida')") is None
    finally:
        stop(server)


def test_a_page_load_without_a_login_shows_the_login_form_and_the_login_outlives_a_restart(served, page, zygote):
    """Issue 33: the login page is ours (Gradio's page is mounted with ``auth_dependency``): a wrong password is
    said there, the right one opens the review page, and after a kill and restart a reload needs no new login."""
    root, users, port = served
    url = f"http://127.0.0.1:{port}"
    server = start(zygote, root, port, users)
    try:
        page.goto(url + "/")
        page.fill("input[name=username]", "ida")
        page.fill("input[name=password]", "wrong")
        page.click("button[type=submit]")
        page.wait_for_function("() => document.getElementById('v2c-login-error').textContent !== ''")
        assert "Wrong user name or password" in page.inner_text("#v2c-login-error")
        assert page.context.cookies() == [] and page.locator("#v2c-root").count() == 0
        page.fill("input[name=password]", "pw-ida")
        page.click("button[type=submit]")
        page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
        assert page.locator("#v2c-reviewer").input_value() == "ida"
        stop(server)
        server = start(zygote, root, port, users)
        page.reload()
        page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)  # the same cookie: no login form
        assert page.locator("#v2c-reviewer").input_value() == "ida" and page.locator("#v2c-login").count() == 0
    finally:
        stop(server)
