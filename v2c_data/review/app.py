"""The review UI: a Gradio-hosted page over the journal, to check and correct predicted commands clip by clip.

Thin by design: the queue (:mod:`v2c_data.review.queue`) picks clips, the store
(:mod:`v2c_data.review.store`) validates and durably records decisions, :mod:`v2c_data.export` writes
the ground truth, :mod:`v2c_data.review.api` answers the page's JSON requests and
:mod:`v2c_data.review.auth` holds the logins. This module only hosts them.

The page: Gradio serves it (one ``gr.HTML`` holding ``<div id="v2c-root">``); the clip panel is our own
HTML, CSS and JS (``review/static/``), because stock components fight the keyboard flow (dropdowns on the
Tab path that re-run queries, focus left in text fields). The server is our own FastAPI app, served by
uvicorn: the JSON API and the login route are added first, then Gradio's page (``gr.mount_gradio_app``), and
only then does it listen, so a page loaded right after a restart never meets a 404.

With ``auth_file`` every page and API call needs a login (a signed cookie that outlives a server restart,
:mod:`v2c_data.review.auth`) and the reviewer name is the login; ``reviewer`` fixes the name without a login
(``make demo`` starts so: a newcomer sees a clip at once); otherwise the page asks for a name and keeps it in
the browser.

>>> double_review_setting.__name__
'double_review_setting'
"""

from __future__ import annotations

import os
import socket
import tempfile
import threading
import time
from pathlib import Path

import uvicorn
from fastapi import FastAPI

from v2c_data.errors import V2CError
from v2c_data.review._gradio import gr  # Gradio without its stub rewriting at import (see there)
from v2c_data.review.api import (  # noqa: F401 - re-exported: the names the app's callers know
    API,
    DECISION_KINDS,
    KEYS,
    ApiError,
    ReviewApp,
    media_url,
    playable_video,
)
from v2c_data.review.auth import ROLES, Sessions, check_login, load_roles, load_users, mount_login  # noqa: F401
from v2c_data.review.queue import suggestion  # noqa: F401
from v2c_data.workspace import Workspace, WorkspaceError


class PortError(V2CError, OSError):
    """The port the review UI should listen on is taken (or not allowed)."""


def build(app: ReviewApp) -> gr.Blocks:
    """The Blocks: one HTML element the page's JS fills (``review/static/review.js``)."""
    with gr.Blocks(title=f"v2c review · {app.ws.root.name}", analytics_enabled=False) as demo:
        gr.HTML('<div id="v2c-root"><p>Loading the review page…</p></div>', elem_id="v2c-host")
    return demo


def double_review_setting(ws: Workspace) -> float:
    """``workspace.json``'s ``review.double_review`` share (0 when unset); WorkspaceError when not 0-1."""
    setting = (ws.load_meta().get("review") or {}).get("double_review", 0)
    if isinstance(setting, bool) or not isinstance(setting, int | float) or not 0 <= setting <= 1:
        raise WorkspaceError(f"{ws.meta_path}: review.double_review {setting!r}: expected a share from 0 to 1 "
                             "(0.1 = one clip in ten)")  # fmt: skip
    return float(setting)


HEAD = '<link rel="stylesheet" href="/v2c/static/review.css"><script src="/v2c/static/review.js" defer></script>'


class Served:
    """A running review server: its Blocks (``blocks``), uvicorn's server and thread, where it listens
    (``server_name``, ``server_port``), and :meth:`close`."""

    def __init__(self, blocks: gr.Blocks, server: uvicorn.Server, thread: threading.Thread, host: str, port: int):
        self.blocks, self.server, self.thread = blocks, server, thread
        self.server_name, self.server_port = host, port

    def close(self) -> None:
        """Stop serving and free the port (idempotent)."""
        self.server.should_exit = True
        self.thread.join(timeout=10)


def launch(
    workspace: str | os.PathLike,
    *,
    host: str = "127.0.0.1",
    port: int = 7860,
    auth_file: str | os.PathLike | None = None,
    run: str | os.PathLike | None = None,
    reviewer: str | None = None,
    adjudicator: bool = False,
    double_review: float | None = None,
    learn_every: int | None = None,
    block: bool = True,
) -> tuple[Served, ReviewApp]:
    """Start the review UI of ``workspace`` on ``host:port`` (127.0.0.1 by default: this machine only).

    With ``block`` False it returns at once (tests, benchmarks) while a thread serves; close with
    ``served.close()``. ``double_review`` None takes the workspace setting (``workspace.json``:
    ``{"review": {"double_review": 0.1}}``), else 0. A taken port raises :class:`PortError`.
    """
    users = load_users(auth_file) if auth_file else None
    roles = load_roles(auth_file) if auth_file else None
    ws = Workspace.open(workspace)
    if double_review is None:
        double_review = double_review_setting(ws)
    try:
        listening = _listen(host, port)
    except OSError as err:
        raise PortError(f"cannot listen on {host}:{port} ({err.strerror or err}: in use by another program, or "
                        f"another v2c review): pick a free port with --port, e.g. --port {port + 1}") from err
    port = listening.getsockname()[1]
    app = None
    try:
        app = ReviewApp(ws, run=run, auth=users, reviewer=reviewer, roles=roles, adjudicator=adjudicator,
                        double_review=double_review, learn_every=learn_every)  # fmt: skip
        served = _serve(app, host, port, listening, users)
    except BaseException:
        listening.close()
        if app is not None:
            app.close()
        raise
    if block:
        print(f"v2c review of {ws.root}: http://{host}:{port}/ (Ctrl+C stops it)", flush=True)
        try:
            served.thread.join()
        except KeyboardInterrupt:
            served.close()
        finally:
            app.close()
    return served, app


def _serve(app: ReviewApp, host: str, port: int, listening: socket.socket, users: dict[str, str] | None) -> Served:
    """Our FastAPI app (the JSON API and the login first, then Gradio's page), served on ``listening`` by
    uvicorn in a thread; returns once it answers."""
    demo = build(app)
    sessions = Sessions(app.ws.root, users) if users else None
    server = FastAPI(openapi_url=None, docs_url=None, redoc_url=None)
    if sessions is not None:
        mount_login(server, sessions, check_login(users))
    app.mount(server, sessions.user_of if sessions else None)  # first: matched before Gradio's routes
    # Gradio also serves its upload folder and examples cache: this app uses neither, so block both.
    upload_dir = os.environ.get("GRADIO_TEMP_DIR") or str(Path(tempfile.gettempdir()) / "gradio")
    cache_dir = os.environ.get("GRADIO_EXAMPLES_CACHE") or ".gradio"
    gr.mount_gradio_app(
        server,
        demo,
        path="/",
        server_name=host,
        server_port=port,
        auth_dependency=sessions.user_of if sessions else None,
        allowed_paths=[str(app.ws.media_dir.resolve())],
        blocked_paths=[str(Path(upload_dir).resolve()), str(Path(cache_dir).resolve())],
        head=HEAD,
        footer_links=[],
    )
    uv = uvicorn.Server(uvicorn.Config(server, log_level="warning", timeout_graceful_shutdown=2))
    thread = threading.Thread(target=uv.run, kwargs={"sockets": [listening]}, name="v2c-review", daemon=True)
    thread.start()  # not the main thread: uvicorn leaves the signals (Ctrl+C) to it
    deadline = time.monotonic() + 120
    while not uv.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.005)
    if not uv.started:
        uv.should_exit = True
        raise V2CError(f"the review server on {host}:{port} did not start (see the log above)")
    return Served(demo, uv, thread, host, port)


def _listen(host: str, port: int) -> socket.socket:
    """A socket bound to ``host:port`` (port 0: any free one), so a taken port fails here, before anything runs."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart reuses a port in TIME_WAIT
        sock.bind((host, port))
        sock.listen(2048)
    except OSError:
        sock.close()
        raise
    return sock
