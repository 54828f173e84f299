"""The review UI: a Gradio-hosted page over the journal, to check and correct predicted commands clip by clip.

Thin by design: the queue (:mod:`v2c_data.review.queue`) picks clips, the store
(:mod:`v2c_data.review.store`) validates and durably records decisions, :mod:`v2c_data.export` writes
the ground truth, :mod:`v2c_data.review.api` answers the page's JSON requests and
:mod:`v2c_data.review.auth` holds the logins. This module only hosts them.

The page: Gradio serves it (one ``gr.HTML`` holding ``<div id="v2c-root">``); the clip panel is our own
HTML, CSS and JS (``review/static/``), because stock components fight the keyboard flow (dropdowns on the
Tab path that re-run queries, focus left in text fields). The JSON API and the login route are added to
Gradio's FastAPI app *before* it starts serving (``launch(_app=...)``), so a page loaded right after a
restart never meets a 404.

With ``auth_file`` every page and API call needs a login (a signed cookie that outlives a server restart,
:mod:`v2c_data.review.auth`) and the reviewer name is the login; ``reviewer`` fixes the name without a login
(``make demo`` starts so: a newcomer sees a clip at once); otherwise the page asks for a name and keeps it in
the browser.

>>> double_review_setting.__name__
'double_review_setting'
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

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
) -> tuple[gr.Blocks, ReviewApp]:
    """Start the review UI of ``workspace`` on ``host:port`` (127.0.0.1 by default: this machine only).

    With ``block`` False it returns at once (tests, benchmarks); close with ``demo.close()``. ``double_review``
    None takes the workspace setting (``workspace.json``: ``{"review": {"double_review": 0.1}}``), else 0.
    """
    users = load_users(auth_file) if auth_file else None
    roles = load_roles(auth_file) if auth_file else None
    ws = Workspace.open(workspace)
    if double_review is None:
        double_review = double_review_setting(ws)
    app = ReviewApp(ws, run=run, auth=users, reviewer=reviewer, roles=roles, adjudicator=adjudicator,
                    double_review=double_review, learn_every=learn_every)  # fmt: skip
    demo = build(app)
    server = _server_app(Sessions(ws.root, users) if users else None)
    if users:
        mount_login(server, server.sessions, check_login(users))
    app.mount(server)  # before Gradio serves a page: no 404 from the API right after a (re)start
    # Gradio also serves its upload folder and examples cache: this app uses neither, so block both.
    upload_dir = os.environ.get("GRADIO_TEMP_DIR") or str(Path(tempfile.gettempdir()) / "gradio")
    cache_dir = os.environ.get("GRADIO_EXAMPLES_CACHE") or ".gradio"
    try:
        demo.launch(
            server_name=host,
            server_port=port,
            auth=check_login(users) if users else None,
            allowed_paths=[str(app.ws.media_dir.resolve())],
            blocked_paths=[str(Path(upload_dir).resolve()), str(Path(cache_dir).resolve())],
            prevent_thread_lock=True,
            quiet=True,  # Gradio's banner advises share=True, which this app never uses
            head=HEAD,
            footer_links=[],
            _app=server,
        )
    except OSError as err:
        app.close()
        if "port" not in str(err).lower():
            raise
        raise PortError(f"cannot listen on {host}:{port} (in use by another program, or another v2c review): "
                        f"pick a free port with --port, e.g. --port {port + 1}") from err  # fmt: skip
    if block:
        print(f"v2c review of {ws.root}: http://{host}:{demo.server_port}/ (Ctrl+C stops it)", flush=True)
        demo.block_thread()
    return demo, app


def _server_app(sessions: Sessions | None):
    """Gradio's FastAPI app, made before ``launch`` so the API can be mounted first; with ``sessions`` its
    logins are signed cookies (:class:`~v2c_data.review.auth.Sessions`) under a cookie name that survives a
    restart."""
    from gradio.routes import App

    class ReviewServer(App):
        def configure_app(self, blocks) -> None:
            super().configure_app(blocks)  # resets self.tokens
            if sessions is not None:
                self.tokens = sessions
                self.cookie_id = sessions.cookie_id

    server = ReviewServer()
    server.sessions = sessions
    return server
