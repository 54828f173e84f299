"""The review UI: a Gradio app over the journal, to check and correct predicted commands clip by clip.

Thin by design: the queue (:mod:`v2c_data.review.queue`) picks clips, the store
(:mod:`v2c_data.review.store`) validates and durably records decisions, :mod:`v2c_data.export` writes
the ground truth. This module lays them out, renders one clip, and wires the keyboard.

What is served: the workspace's ``media/`` folder only, through Gradio's ``/gradio_api/file=`` route
(``allowed_paths``); Gradio's own upload and cache folders are blocked, so every other path is a 403.
SSv2 videos outside ``media/`` are hard-linked (or copied) into ``ws.clip_media_dir(clip_id)`` the first
time their clip is shown; the source path comes from ``clips.parquet``, never from a request.

With ``auth`` (``users.json``: ``{"ana": "password", "ben": "sha256:<hex of the password>"}``) every page
and API call needs a login and the reviewer name is the login; without it the reviewer types a name.
Every event re-checks its inputs on the server (clip in the workspace, action one of the ten), whoever
calls it. Text typed by reviewers is HTML-escaped wherever it is shown.

>>> import tempfile
>>> from v2c_data.workspace import Workspace
>>> ReviewApp(Workspace.create(tempfile.mkdtemp())).queue.progress()["total"]
0
"""

from __future__ import annotations

import hashlib
import hmac
import html
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote

import gradio as gr

from v2c_data import schema
from v2c_data.commands import PREPOSITIONS
from v2c_data.errors import V2CError
from v2c_data.objects import vocabulary
from v2c_data.review.queue import ORDERS, QUEUE_STATUSES, QueueFilter, ReviewQueue
from v2c_data.review.store import ReviewStore, normalize_fields
from v2c_data.workspace import Workspace, WorkspaceError, atomic_path

PAGE_SIZE = 15
ANY = "any"
KEYS: tuple[tuple[str, str], ...] = (
    ("Enter", "accept the fields shown (stored as a correction when you changed them)"),
    ("Ctrl+S", "save the correction (works inside text fields too)"),
    ("R", "reject the clip (unusable; left out of exports)"),
    ("F", "flag: type a note, then Enter (F again with a note flags at once)"),
    ("S", "skip (recorded, status unchanged)"),
    ("J / → / ↓", "next clip"),
    ("K / ← / ↑", "previous clip"),
    ("1 … 0", "action: " + ", ".join(f"{(i + 1) % 10} {a}" for i, a in enumerate(schema.PRIMITIVES))),
    ("Ctrl+Z", "undo your last decision"),
    ("Space", "play / pause"),
    (", / .", "one frame back / forward"),
    ("[ / ]", "slower / faster"),
    ("Esc", "leave a text field (so the keys above work again)"),
)
SPEEDS = (0.25, 0.5, 1.0, 1.5, 2.0, 4.0)

KEYBOARD_JS = """
<script>
(() => {
  const SPEEDS = __SPEEDS__;
  const byId = (id) => document.getElementById(id);
  const click = (id) => { const el = byId(id); if (el) el.click(); };
  const isTyping = (el) => !!el && (el.tagName === 'TEXTAREA' || el.tagName === 'SELECT' || el.isContentEditable ||
      (el.tagName === 'INPUT' && !['radio', 'checkbox', 'button', 'submit'].includes(el.type)));
  const step = (video, frames) => {
    video.pause();
    const fps = parseFloat(video.dataset.fps) || 12;
    video.currentTime = Math.max(0, Math.min(video.duration || 1e9, video.currentTime + frames / fps));
  };
  const speed = (video, dir) => {
    const at = SPEEDS.indexOf(video.playbackRate);
    const next = SPEEDS[Math.max(0, Math.min(SPEEDS.length - 1, (at < 0 ? 2 : at) + dir))];
    video.playbackRate = next;
    const label = byId('v2c-rate');
    if (label) label.textContent = next.toFixed(2);
  };
  document.addEventListener('focusin', (e) => {
    if (e.target.tagName === 'INPUT' && e.target.closest('#v2c-object, #v2c-target')) {
      e.target.setAttribute('list', 'v2c-vocabulary');
    }
  });
  document.addEventListener('keydown', (e) => {
    if (!byId('v2c-accept')) return;
    const key = e.key, mod = e.ctrlKey || e.metaKey;
    if (mod && (key === 's' || key === 'S')) { e.preventDefault(); click('v2c-correct'); return; }
    if (isTyping(e.target)) {
      if (key === 'Escape') { e.target.blur(); }
      else if (key === 'Enter' && !e.shiftKey && e.target.closest('#v2c-note')) {
        e.preventDefault(); click('v2c-flag');
      }
      else if (key === 'Enter' && e.target.closest('#v2c-jump')) { e.preventDefault(); click('v2c-open'); }
      return;
    }
    if (mod && (key === 'z' || key === 'Z')) { e.preventDefault(); click('v2c-undo'); return; }
    if (mod || e.altKey || e.repeat) return;
    const video = byId('v2c-video');
    const digit = '1234567890'.indexOf(key);
    let handled = true;
    if (key === 'Enter') click('v2c-accept');
    else if (key === 'r' || key === 'R') click('v2c-reject');
    else if (key === 's' || key === 'S') click('v2c-skip');
    else if (key === 'f' || key === 'F') {
      const note = document.querySelector('#v2c-note textarea');
      if (note && !note.value.trim()) { note.focus(); } else { click('v2c-flag'); }
    }
    else if (key === 'j' || key === 'J' || key === 'ArrowRight' || key === 'ArrowDown') click('v2c-next');
    else if (key === 'k' || key === 'K' || key === 'ArrowLeft' || key === 'ArrowUp') click('v2c-previous');
    else if (digit >= 0) {
      const radios = document.querySelectorAll('#v2c-action input[type=radio]');
      if (radios[digit]) radios[digit].click();
    }
    else if (key === ' ' && video) { if (video.paused) video.play(); else video.pause(); }
    else if (key === ',' && video) step(video, -1);
    else if (key === '.' && video) step(video, 1);
    else if (key === '[' && video) speed(video, -1);
    else if (key === ']' && video) speed(video, 1);
    else handled = false;
    if (handled) e.preventDefault();
  }, true);
})();
</script>
""".replace("__SPEEDS__", json.dumps(SPEEDS))

CSS = """
.v2c-hidden { display: none !important; }
.v2c-media video { width: 100%; max-height: 360px; background: #000; }
.v2c-strip { display: flex; flex-wrap: wrap; gap: 6px; margin-top: 6px; }
.v2c-strip figure { margin: 0; font-size: 12px; text-align: center; }
.v2c-frame { position: relative; display: inline-block; }
.v2c-frame img { height: 96px; display: block; }
.v2c-box { position: absolute; border: 2px solid #f43f5e; box-sizing: border-box; }
.v2c-box.target { border-color: #22d3ee; }
.v2c-info table { font-size: 13px; border-collapse: collapse; }
.v2c-info td, .v2c-info th { padding: 2px 6px; text-align: left; }
.v2c-bar { display: inline-block; height: 8px; background: #6366f1; }
.v2c-conflict { color: #b91c1c; font-weight: 600; }
.v2c-status-ok { color: #15803d; font-weight: 600; }
"""


# ---- login -------------------------------------------------------------------------------------------
def load_users(path: str | os.PathLike) -> dict[str, str]:
    """Read ``users.json`` (``{"name": "password" | "sha256:<hex>"}``); raise WorkspaceError naming the file."""
    path = Path(path)
    try:
        users = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise WorkspaceError(f"{path}: unreadable users file ({err})") from err
    if not isinstance(users, dict) or not users:
        raise WorkspaceError(f'{path}: expected a JSON object {{"name": "password", ...}} with at least one user')
    for name, secret in users.items():
        if not name.strip() or not name.isprintable() or not isinstance(secret, str) or not secret:
            raise WorkspaceError(f"{path}: user {name!r}: name must be printable text and password a non-empty string")
    return users


def check_login(users: dict[str, str]) -> Callable[[str, str], bool]:
    """A Gradio ``auth`` callable comparing in constant time (plain or ``sha256:`` passwords)."""

    def check(username: str, password: str) -> bool:
        secret = users.get(username)
        if secret is None:
            return False
        if secret.startswith("sha256:"):
            return hmac.compare_digest(hashlib.sha256(password.encode()).hexdigest(), secret[7:].lower())
        return hmac.compare_digest(password.encode(), secret.encode())

    return check


# ---- media -------------------------------------------------------------------------------------------
def playable_video(ws: Workspace, clip: dict) -> Path | None:
    """The clip's browser-playable video under ``WS/media`` (linked there on first use), or None.

    ``media_path`` (relative to media) wins; otherwise the original ``video_path`` from clips.parquet is
    hard-linked (copied across file systems) to ``clip_media_dir/video<suffix>``.
    """
    media = ws.media_dir.resolve()
    if clip.get("media_path"):
        path = (media / clip["media_path"]).resolve()
        return path if path.is_relative_to(media) and path.is_file() else None
    if not clip.get("video_path"):
        return None
    source = Path(clip["video_path"])
    source = source if source.is_absolute() else ws.root / source
    if not source.is_file():
        return None
    if source.resolve().is_relative_to(media):
        return source.resolve()
    target = ws.clip_media_dir(clip["clip_id"]) / f"video{source.suffix.lower()}"
    if not target.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            tmp.unlink()
            try:
                os.link(source, tmp)
            except OSError:
                shutil.copyfile(source, tmp)
    return target


def media_url(ws: Workspace, relative_or_absolute: str | Path | None) -> str | None:
    """URL of a file under ``WS/media`` (a path relative to it, or absolute inside it), else None."""
    if not relative_or_absolute:
        return None
    media = ws.media_dir.resolve()
    path = (media / relative_or_absolute).resolve()
    if not path.is_relative_to(media) or not path.is_file():
        return None
    return f"/gradio_api/file={quote(str(path))}"


# ---- rendering ---------------------------------------------------------------------------------------
def _e(value: object) -> str:
    return html.escape("" if value is None else str(value))


def _box_style(xyxy: list[float] | None, width: int | None, height: int | None) -> str | None:
    if not xyxy or not width or not height:
        return None
    x0, y0, x1, y1 = xyxy
    return (
        f"left:{100 * x0 / width:.2f}%;top:{100 * y0 / height:.2f}%;"
        f"width:{100 * (x1 - x0) / width:.2f}%;height:{100 * (y1 - y0) / height:.2f}%"
    )


def render_media(ws: Workspace, clip: dict, prediction: dict | None) -> str:
    """Video, keyframes (with the selected boxes drawn on their frame) and crops, as escaped HTML."""
    parts = ['<div class="v2c-media">']
    video = playable_video(ws, clip)
    url = media_url(ws, video) if video else None
    if url:
        fps = clip.get("fps") or 12
        parts.append(
            f'<video id="v2c-video" src="{_e(url)}" data-fps="{float(fps):g}" controls loop autoplay '
            'muted playsinline preload="auto"></video>'
            '<div>speed <span id="v2c-rate">1.00</span>× · Space play · , . frame step · [ ] speed</div>'
        )
    else:
        parts.append(
            f"<p><b>No playable video</b> for {_e(clip['clip_id'])} "
            f"(video_path: {_e(clip.get('video_path') or 'none')}).</p>"
        )
    selections = []
    if prediction:
        for role in ("object", "target"):
            sel = prediction.get(f"{role}_selection")
            if sel:
                selections.append((role, sel))
    width = (prediction or {}).get("width") or clip.get("width")
    height = (prediction or {}).get("height") or clip.get("height")
    frames = list(zip(clip.get("keyframes") or [], clip.get("keyframe_paths") or [], strict=False))
    if frames:
        parts.append('<div class="v2c-strip">')
        for index, path in frames:
            url = media_url(ws, path)
            if not url:
                continue
            boxes = "".join(
                f'<div class="v2c-box {role}" style="{style}" title="{_e(role)}"></div>'
                for role, sel in selections
                if sel.get("frame_index") == index and (style := _box_style(sel.get("xyxy"), width, height))
            )
            parts.append(
                f'<figure><div class="v2c-frame"><img src="{_e(url)}" alt="frame {index}">{boxes}</div>'
                f"<figcaption>frame {index}</figcaption></figure>"
            )
        parts.append("</div>")
    crops = [(role, sel, media_url(ws, sel.get("crop_path"))) for role, sel in selections]
    if any(url for _, _, url in crops):
        parts.append('<div class="v2c-strip">')
        for role, sel, url in crops:
            if url:
                said = f" (“{_e(sel.get('answer'))}”)" if sel.get("answer") else ""
                parts.append(
                    f'<figure><div class="v2c-frame"><img src="{_e(url)}" alt="{_e(role)} crop"></div>'
                    f"<figcaption>{_e(role)}: {_e(sel.get('name'))}{said} · frame "
                    f"{_e(sel.get('frame_index'))}</figcaption></figure>"
                )
        parts.append("</div>")
    parts.append("</div>")
    return "".join(parts)


def suggestion(clip: dict, prediction: dict | None) -> dict:
    """What the fields start from without a decision: the prediction when it has a command, else the label."""
    if prediction and prediction.get("command"):
        return {k: prediction.get(k) for k in ("action", "object", "preposition", "target", "command")} | {
            "source": "prediction"
        }
    if clip.get("command"):
        fields = {
            "action": clip.get("primitive"),
            "object": clip.get("object"),
            "preposition": clip.get("preposition"),
            "target": clip.get("target"),
        }
        return fields | {"command": clip["command"], "source": "label"}
    action = (prediction or {}).get("action") or clip.get("primitive")
    return {"action": action, "object": None, "preposition": None, "target": None, "command": None, "source": "none"}


def render_info(clip: dict, prediction: dict | None, history: list, status: str) -> str:
    """Prediction (top-5), label, current status and the decision history, as escaped HTML."""
    out = ['<div class="v2c-info">']
    out.append(
        f"<p><b>{_e(clip['clip_id'])}</b> · split {_e(clip.get('split'))} · "
        f"object set {_e(clip.get('object_set'))} · status <b>{_e(status)}</b></p>"
    )
    if prediction:
        detail = f": {prediction['detail']}" if prediction.get("detail") else ""
        out.append(
            f"<p>Predicted: <b>{_e(prediction.get('command') or '—')}</b> "
            f"({_e(prediction.get('status'))}{_e(detail)})</p>"
        )
        topk = (prediction.get("action_topk") or [])[:5]
        if topk:
            out.append("<table><tr><th>action</th><th>score</th><th></th></tr>")
            for item in topk:
                score = float(item.get("score") or 0)
                out.append(
                    f"<tr><td>{_e(item.get('action'))}</td><td>{score:.3f}</td>"
                    f'<td><span class="v2c-bar" style="width:{round(120 * score)}px"></span></td></tr>'
                )
            out.append("</table>")
    else:
        out.append("<p>Predicted: — (no prediction run for this clip)</p>")
    out.append(
        f"<p>Label: <b>{_e(clip.get('command') or '—')}</b> · “{_e(clip.get('label'))}”"
        f"{' · excluded: ' + _e(clip.get('excluded_reason')) if clip.get('excluded_reason') else ''}</p>"
    )
    if history:
        out.append(
            "<p>History (newest first):</p><table><tr><th>rev</th><th>time (UTC)</th><th>reviewer</th>"
            "<th>status</th><th>command</th><th>note</th><th></th></tr>"
        )
        for d in reversed(history):
            flag = '<span class="v2c-conflict">conflict: saved from a stale view</span>' if d.conflict else ""
            out.append(
                f"<tr><td>{d.revision}</td><td>{_e(d.created_at)}</td><td>{_e(d.reviewer)}</td>"
                f"<td>{_e(d.status)}</td><td>{_e(d.command)}</td><td>{_e(d.note)}</td><td>{flag}</td></tr>"
            )
        out.append("</table>")
    out.append("</div>")
    return "".join(out)


def render_progress(progress: dict, reviewer: str | None) -> str:
    """``reviewed / total`` with counts per status and per reviewer (escaped)."""
    by_status = " · ".join(f"{_e(s)} {n:,}" for s, n in progress["by_status"].items() if s != "unreviewed")
    people = " · ".join(f"{_e(name)} {n:,}" for name, n in sorted(progress["by_reviewer"].items()))
    mine = progress["by_reviewer"].get(reviewer or "", 0)
    return (
        f'<div id="v2c-progress">Reviewed <b>{progress["reviewed"]:,} / {progress["total"]:,}</b> '
        f"({by_status or 'none yet'}) · you ({_e(reviewer or '?')}): {mine:,} · by reviewer: {people or '—'}</div>"
    )


def _selected_clip(evt: gr.SelectData) -> str | None:
    """The clip id of the queue row the reviewer clicked."""
    row = evt.row_value or []
    return str(row[0]) if row else None


def keys_html() -> str:
    rows = "".join(f"<tr><td><kbd>{_e(k)}</kbd></td><td>{_e(v)}</td></tr>" for k, v in KEYS)
    return f'<table class="v2c-keys">{rows}</table>'


def vocabulary_datalist() -> str:
    options = "".join(f'<option value="{_e(n)}"></option>' for n in vocabulary().names)
    return f'<datalist id="v2c-vocabulary">{options}</datalist>'


# ---- the app -----------------------------------------------------------------------------------------
class ReviewApp:
    """The review UI of one workspace: builds the Gradio Blocks and holds the store and queue.

    Not a store and not a queue: every decision goes through :meth:`ReviewStore.record`, and what is
    shown comes from :class:`ReviewQueue`. ``auth`` (``{"name": "password"}``) makes the login the reviewer.
    """

    def __init__(self, ws: Workspace, *, run: str | os.PathLike | None = None, auth: dict[str, str] | None = None):
        self.ws = ws
        ws.media_dir.mkdir(parents=True, exist_ok=True)
        self.store = ReviewStore.open(ws)
        self.queue = ReviewQueue(ws, self.store, run=run)
        self.auth = auth

    def close(self) -> None:
        self.store.close()

    # ---- helpers ---------------------------------------------------------------------------------
    def _reviewer(self, typed: str | None, request: gr.Request | None) -> str:
        login = getattr(request, "username", None) if request is not None else None
        if self.auth is not None:
            if not login:
                raise gr.Error("not logged in")
            return login
        name = (typed or "").strip()
        if not name:
            raise gr.Error("type your name in the Reviewer field first")
        return name

    @staticmethod
    def _filter(split, primitive, object_set, status, disagree, order) -> QueueFilter:
        def pick(value, allowed, what):
            if value in (None, "", ANY):
                return None
            if value not in allowed:
                raise gr.Error(f"{what} filter {value!r} is not one of {', '.join(allowed)}")
            return value

        return QueueFilter(
            split=pick(split, schema.SPLITS, "split"),
            primitive=pick(primitive, schema.PRIMITIVES, "primitive"),
            object_set=pick(object_set, schema.OBJECT_SETS, "object set"),
            status=pick(status, QUEUE_STATUSES, "status"),
            disagree=bool(disagree),
            order=pick(order, ORDERS, "order") or "uncertainty",
        )

    def _check_clip(self, clip_id: str | None) -> str:
        if not isinstance(clip_id, str) or not self.queue.has_clip(clip_id.strip()):
            raise gr.Error(f"clip {str(clip_id)[:80]!r} is not in this workspace")
        return clip_id.strip()

    # ---- views -----------------------------------------------------------------------------------
    def view(self, clip_id: str | None, f: QueueFilter, message: str = "") -> tuple:
        """Outputs of :data:`VIEW`: everything shown for one clip (or an empty view for None)."""
        if clip_id is None:
            empty = "<p>No clip matches this queue.</p>"
            return ("", None, empty, "", None, "", None, "", "", "", message or "queue is empty", "")
        clip = self.queue.clip_row(clip_id)
        prediction = self.queue.prediction(clip_id)
        status, revision = self.queue.status_of(clip_id)
        history = self.store.history(clip_id)
        effective = next((d for d in reversed(history) if d.status != "skipped"), None)
        fields = suggestion(clip, prediction)
        if effective is not None and effective.action:
            fields = {k: getattr(effective, k) for k in ("action", "object", "preposition", "target", "command")}
        place, total = self.queue.position(f, clip_id)
        where = f"{place:,} of {total:,} in this queue" if place else f"not in this queue ({total:,} clips)"
        return (
            clip_id,
            revision,
            render_media(self.ws, clip, prediction),
            render_info(clip, prediction, history, status),
            fields["action"] if fields["action"] in schema.PRIMITIVES else None,
            fields["object"] or "",
            fields["preposition"] if fields["preposition"] in PREPOSITIONS else None,
            fields["target"] or "",
            fields["command"] or "",
            "",
            message,
            where,
        )

    def open_clip(self, clip_id, split, primitive, object_set, status, disagree, order):
        return self.view(self._check_clip(clip_id), self._filter(split, primitive, object_set, status, disagree, order))

    def first(self, split, primitive, object_set, status, disagree, order):
        """The first unreviewed clip of the queue (where a reviewer left off), else its first clip."""
        f = self._filter(split, primitive, object_set, status, disagree, order)
        pending = QueueFilter(**{**f.__dict__, "status": f.status or "unreviewed"})
        clip_id = self.queue.neighbour(pending, None, +1) or self.queue.neighbour(f, None, +1)
        return self.view(clip_id, f)

    def _step(self, clip_id, step, filters):
        f = self._filter(*filters)
        current = clip_id if isinstance(clip_id, str) and self.queue.has_clip(clip_id) else None
        found = self.queue.neighbour(f, current, step)
        if found is None:
            if current is None:
                return self.view(None, f)
            return self.view(current, f, "end of the queue" if step > 0 else "start of the queue")
        return self.view(found, f)

    def next_clip(self, clip_id, split, primitive, object_set, status, disagree, order):
        """The clip after ``clip_id`` in the queue."""
        return self._step(clip_id, +1, (split, primitive, object_set, status, disagree, order))

    def previous_clip(self, clip_id, split, primitive, object_set, status, disagree, order):
        """The clip before ``clip_id`` in the queue."""
        return self._step(clip_id, -1, (split, primitive, object_set, status, disagree, order))

    def compose(self, clip_id, action, object_text, preposition, target_text) -> str:
        """The command the fields give, normalised by the grammar; the reason when they give none."""
        try:
            return normalize_fields(str(clip_id or "?"), "corrected", action, object_text, preposition, target_text)[
                "command"
            ]
        except V2CError as err:
            return f"— ({err})"

    def decide(
        self,
        status: str,
        clip_id,
        base_revision,
        action,
        object_text,
        preposition,
        target_text,
        note,
        reviewer,
        request: gr.Request | None = None,
    ):
        """Record one decision; return (status message, new revision). Raises gr.Error when refused."""
        clip_id = self._check_clip(clip_id)
        who = self._reviewer(reviewer, request)
        if action not in (None, "") and action not in schema.PRIMITIVES:
            raise gr.Error(f"clip {clip_id}: action {str(action)[:40]!r} is not one of the ten primitives")
        base = None if base_revision in (None, "", 0) else int(base_revision)
        fields = {
            "action": action or None,
            "object": object_text,
            "preposition": preposition or None,
            "target": target_text,
        }
        if status == "accepted":
            clip = self.queue.clip_row(clip_id)
            shown = suggestion(clip, self.queue.prediction(clip_id))["command"]
            try:
                composed = normalize_fields(clip_id, "corrected", action, object_text, preposition, target_text)
            except V2CError as err:
                raise gr.Error(str(err)) from err
            status = "accepted" if composed["command"] == shown else "corrected"
        if status in ("rejected", "skipped") and not fields["action"]:
            fields = {"action": None, "object": None, "preposition": None, "target": None}
        started = time.perf_counter()
        try:
            decision = self.store.record(clip_id, who, status, note=note or None, base_revision=base, **fields)
        except V2CError as err:
            raise gr.Error(str(err)) from err
        elapsed_ms = 1000 * (time.perf_counter() - started)
        self.queue.refresh()
        what = f"{decision.status} {decision.command}" if decision.command else decision.status
        text = (
            f'<span class="v2c-status-ok" id="v2c-saved" data-revision="{decision.revision}">Saved</span> '
            f"{_e(clip_id)}: {_e(what)} (revision {decision.revision}, committed in {elapsed_ms:.1f} ms)"
        )
        if decision.conflict:
            text += (
                ' <span class="v2c-conflict">conflict: someone saved this clip after you opened it; '
                "both decisions are kept (see its history), yours is the latest</span>"
            )
        return text, decision.revision

    def _decision_handler(self, name: str, status: str, doc: str, keep_fields: bool = True):
        """One Gradio event handler per decision button (``/accept``, ``/correct`` ...), all over :meth:`decide`."""

        def handler(
            clip_id, base_revision, action, object_text, preposition, target_text, note, reviewer, request: gr.Request
        ):
            fields = (action, object_text, preposition, target_text) if keep_fields else (None,) * 4
            return self.decide(status, clip_id, base_revision, *fields, note, reviewer, request)

        handler.__name__ = handler.__qualname__ = name
        handler.__doc__ = doc
        return handler

    def undo(self, reviewer, split, primitive, object_set, status, disagree, order, request: gr.Request | None = None):
        who = self._reviewer(reviewer, request)
        try:
            decision = self.store.undo_last(who)
        except V2CError as err:
            raise gr.Error(str(err)) from err
        self.queue.refresh()
        message = (
            f'<span class="v2c-status-ok">Undone</span> revision {decision.undoes} on '
            f"{_e(decision.clip_id)}: now {_e(decision.status)} (revision {decision.revision})"
        )
        return self.view(decision.clip_id, self._filter(split, primitive, object_set, status, disagree, order), message)

    def queue_page(self, page, split, primitive, object_set, status, disagree, order):
        f = self._filter(split, primitive, object_set, status, disagree, order)
        page = max(1, int(page or 1))
        rows, total = self.queue.page(f, (page - 1) * PAGE_SIZE, PAGE_SIZE)
        pages = max(1, -(-total // PAGE_SIZE))
        table = [
            [
                r["clip_id"],
                r["split"],
                r["primitive"] or "",
                "" if r["score"] is None else r["score"],
                r["status"],
                r["reviewer"] or "",
            ]
            for r in rows
        ]
        return table, f"page {min(page, pages)} of {pages:,} · {total:,} clips"

    def progress(self, reviewer, request: gr.Request | None = None) -> str:
        login = getattr(request, "username", None) if request is not None else None
        return render_progress(self.queue.progress(), login or (reviewer or "").strip())

    def sidebar(self, reviewer, page, split, primitive, object_set, status, disagree, order,
                request: gr.Request | None = None):  # fmt: skip
        """The progress line and the queue page in one answer (one round trip after every change)."""
        return self.progress(reviewer, request), *self.queue_page(page, split, primitive, object_set, status,
                                                                   disagree, order)  # fmt: skip

    @staticmethod
    def ping() -> str:
        """A no-op: tells a client the app answers, and is the benchmark's baseline round trip."""
        return "ok"

    def export(self, name, request: gr.Request | None = None) -> str:
        from v2c_data.export import export_workspace

        try:
            result = export_workspace(self.ws, str(name or "").strip(), force=True)
        except V2CError as err:
            raise gr.Error(str(err)) from err
        rows = ", ".join(f"{split} {n:,}" for split, n in result.rows.items())
        return f'<span class="v2c-status-ok" id="v2c-exported">Exported</span> {_e(result.path)}: {_e(rows)}'

    def login_name(self, reviewer, request: gr.Request | None = None):
        login = getattr(request, "username", None) if request is not None else None
        return login or reviewer

    # ---- layout ----------------------------------------------------------------------------------
    def build(self) -> gr.Blocks:  # noqa: PLR0915 - one layout, read top to bottom
        """The Blocks: queue on the left, the clip and its edit fields on the right."""
        any_of = [ANY]
        with gr.Blocks(title=f"v2c review · {self.ws.root.name}", analytics_enabled=False) as demo:
            gr.HTML(vocabulary_datalist(), elem_classes="v2c-hidden")
            progress = gr.HTML(elem_id="v2c-progress-box")
            with gr.Row():
                with gr.Column(scale=2, min_width=320):
                    reviewer = gr.Textbox(
                        label="Reviewer",
                        value="" if self.auth else os.environ.get("USER", ""),
                        interactive=self.auth is None,
                        elem_id="v2c-reviewer",
                        max_lines=1,
                    )
                    split = gr.Dropdown(any_of + list(schema.SPLITS), value=ANY, label="Split")
                    primitive = gr.Dropdown(any_of + list(schema.PRIMITIVES), value=ANY, label="Primitive")
                    object_set = gr.Dropdown(any_of + list(schema.OBJECT_SETS), value=ANY, label="Object set")
                    status = gr.Dropdown(any_of + list(QUEUE_STATUSES), value=ANY, label="Status")
                    disagree = gr.Checkbox(label="prediction disagrees with label", value=False)
                    order = gr.Radio(list(ORDERS), value="uncertainty", label="Order (uncertainty: lowest top-1 first)")
                    filters = [split, primitive, object_set, status, disagree, order]
                    page = gr.Number(value=1, precision=0, minimum=1, label="Page")
                    page_info = gr.Markdown()
                    table = gr.Dataframe(
                        headers=["clip", "split", "primitive", "score", "status", "reviewer"],
                        datatype=["str", "str", "str", "str", "str", "str"],
                        interactive=False,
                        elem_id="v2c-queue",
                        wrap=True,
                    )
                    with gr.Row():
                        jump = gr.Textbox(label="Open clip id", max_lines=1, elem_id="v2c-jump")
                        open_btn = gr.Button("Open", elem_id="v2c-open", size="sm")
                    with gr.Accordion("Keyboard", open=True):
                        gr.HTML(keys_html())
                    with gr.Accordion("Export", open=True):
                        export_name = gr.Textbox(label="Export name", value="review", max_lines=1)
                        export_btn = gr.Button("Export ground truth", elem_id="v2c-export")
                        export_out = gr.HTML(elem_id="v2c-export-result")
                with gr.Column(scale=5):
                    with gr.Row():
                        clip_id = gr.Textbox(label="Clip", interactive=False, elem_id="v2c-clip", scale=2)
                        where = gr.Textbox(label="Queue", interactive=False, elem_id="v2c-where", scale=2)
                    base_revision = gr.Number(visible=False, precision=0)
                    with gr.Row():
                        media = gr.HTML(elem_id="v2c-media")
                        info = gr.HTML(elem_id="v2c-info")
                    action = gr.Radio(
                        [(f"{(i + 1) % 10} {a}", a) for i, a in enumerate(schema.PRIMITIVES)],
                        label="Action",
                        elem_id="v2c-action",
                    )
                    with gr.Row():
                        object_box = gr.Textbox(label="Object", elem_id="v2c-object", max_lines=1)
                        preposition = gr.Dropdown(list(PREPOSITIONS), label="Preposition", elem_id="v2c-preposition")
                        target = gr.Textbox(label="Target (transfer actions)", elem_id="v2c-target", max_lines=1)
                    command = gr.Textbox(
                        label="Command (composed by the grammar)", interactive=False, elem_id="v2c-command"
                    )
                    note = gr.Textbox(label="Note (flag reason; Enter flags)", elem_id="v2c-note", lines=1)
                    with gr.Row():
                        accept = gr.Button("Accept (Enter)", variant="primary", elem_id="v2c-accept")
                        correct = gr.Button("Save correction (Ctrl+S)", elem_id="v2c-correct")
                        reject = gr.Button("Reject (R)", variant="stop", elem_id="v2c-reject")
                        flag = gr.Button("Flag (F)", elem_id="v2c-flag")
                        skip = gr.Button("Skip (S)", elem_id="v2c-skip")
                    with gr.Row():
                        previous = gr.Button("◀ Previous (K)", elem_id="v2c-previous")
                        nxt = gr.Button("Next (J) ▶", elem_id="v2c-next")
                        undo = gr.Button("Undo (Ctrl+Z)", elem_id="v2c-undo")
                    saved = gr.HTML(elem_id="v2c-status")

            view = [
                clip_id,
                base_revision,
                media,
                info,
                action,
                object_box,
                preposition,
                target,
                command,
                note,
                saved,
                where,
            ]
            fields = [clip_id, base_revision, action, object_box, preposition, target, note, reviewer]
            # Every event but the export skips Gradio's queue: the browser then sends one HTTP POST
            # (/gradio_api/run/NAME, behind the same login) and gets the answer in its response, instead of
            # joining the queue and waiting for the result on the event stream. The handlers are short and
            # thread-safe (the store serialises writes), so they need no queue to limit their concurrency.
            # Inputs are always preprocessed (that checks choices such as the action); outputs that are
            # plain text and numbers skip postprocessing, which would only copy them, one thread hop each.
            fast = {"queue": False, "show_progress": "hidden"}
            plain = {**fast, "postprocess": False}
            private, private_plain = {"api_visibility": "private", **fast}, {"api_visibility": "private", **plain}

            def then_refresh(event):
                """Chain the progress line and the queue page after ``event`` (one round trip)."""
                event.then(self.sidebar, [reviewer, page, *filters], [progress, table, page_info], **private)

            load = demo.load(self.login_name, [reviewer], reviewer, **private_plain)
            then_refresh(load.then(self.first, filters, view, api_name="first", **plain))
            for component in filters:
                reset = component.input(lambda: 1, None, page, **private_plain)
                then_refresh(reset.then(self.first, filters, view, **private_plain))
            page.submit(self.queue_page, [page, *filters], [table, page_info], api_name="queue", **fast)
            table.select(_selected_clip, None, jump, **private_plain).then(
                self.open_clip, [jump, *filters], view, **private_plain
            )
            open_btn.click(self.open_clip, [jump, *filters], view, api_name="open", **plain)
            nxt.click(self.next_clip, [clip_id, *filters], view, api_name="next", **plain)
            previous.click(self.previous_clip, [clip_id, *filters], view, api_name="previous", **plain)
            for button, fn in (
                (accept, self._decision_handler("accept", "accepted", "Accept the fields shown (a correction when "
                                                "they differ from the suggestion).")),
                (correct, self._decision_handler("correct", "accepted", "Save the edited fields (an acceptance "
                                                 "when they equal the suggestion).")),
                (reject, self._decision_handler("reject", "rejected", "Reject the clip (unusable); the fields are "
                                                "kept for the record when given.")),
                (flag, self._decision_handler("flag", "flagged", "Flag the clip for a second look, with the note.")),
                (skip, self._decision_handler("skip", "skipped", "Skip: recorded for the audit trail; the clip's "
                                              "status does not change.", keep_fields=False)),
            ):  # fmt: skip
                saving = button.click(fn, fields, [saved, base_revision], api_name=fn.__name__, **plain)
                then_refresh(saving.success(self._advance, [clip_id, saved, *filters], view, **private_plain))
            then_refresh(undo.click(self.undo, [reviewer, *filters], view, api_name="undo", **plain))
            for i, box in enumerate((action, object_box, preposition, target)):
                box.input(
                    self.compose,
                    [clip_id, action, object_box, preposition, target],
                    command,
                    trigger_mode="always_last",
                    **({"api_name": "compose", **plain} if i == 0 else private_plain),
                )
            # The export stays on the queue (seconds long, one at a time) and shows its progress.
            export_btn.click(self.export, [export_name], export_out, api_name="export", concurrency_limit=1)
            gr.api(self.ping, api_name="ping", queue=False)
        return demo

    def _advance(self, clip_id, message, *filters):
        """After a saved decision: the next clip of the queue, keeping the "Saved" message."""
        shown = self._step(clip_id, +1, filters)
        return (*shown[:10], message, shown[11])


def launch(
    workspace: str | os.PathLike,
    *,
    host: str = "127.0.0.1",
    port: int = 7860,
    auth_file: str | os.PathLike | None = None,
    run: str | os.PathLike | None = None,
    block: bool = True,
) -> tuple[gr.Blocks, ReviewApp]:
    """Start the review UI of ``workspace`` on ``host:port`` (127.0.0.1 by default: this machine only).

    With ``block`` False it returns at once (tests, benchmarks); close with ``demo.close()``.
    """
    users = load_users(auth_file) if auth_file else None
    app = ReviewApp(Workspace.open(workspace), run=run, auth=users)
    demo = app.build()
    # Gradio's queue recomputes a pandas summary of its last 10,000 events after every queued event (for
    # its monitoring page, which this app does not use): tens of ms of CPU per call, in the server, while
    # the next request waits. Keep a short history and (practically) never recompute it, unless the user
    # set these themselves.
    os.environ.setdefault("GRADIO_ANALYTICS_MAX_EVENTS", "100")
    os.environ.setdefault("GRADIO_ANALYTICS_CACHE_FREQUENCY", "1000000")
    demo.queue(default_concurrency_limit=4)
    # Gradio also serves its upload folder and examples cache: this app uses neither, so block both.
    upload_dir = os.environ.get("GRADIO_TEMP_DIR") or str(Path(tempfile.gettempdir()) / "gradio")
    cache_dir = os.environ.get("GRADIO_EXAMPLES_CACHE") or ".gradio"
    demo.launch(
        server_name=host,
        server_port=port,
        auth=check_login(users) if users else None,
        allowed_paths=[str(app.ws.media_dir.resolve())],
        blocked_paths=[str(Path(upload_dir).resolve()), str(Path(cache_dir).resolve())],
        prevent_thread_lock=not block,
        quiet=not block,
        head=KEYBOARD_JS,
        css=CSS,
        footer_links=["api"],
    )
    return demo, app
