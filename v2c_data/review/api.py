"""The review UI's JSON API: what the page asks (a clip, a decision, the queue...), answered from the queue
(:mod:`v2c_data.review.queue`) and the journal (:mod:`v2c_data.review.store`). :mod:`v2c_data.review.app`
hosts it and the page on Gradio; nothing here knows Gradio.

The page's JS calls the JSON API under ``/v2c/api/`` (mounted on the FastAPI app before Gradio's page
is); every route re-checks its input on the server, whoever calls it:

======================= ==========================================================================
``GET  /v2c/api/config`` reviewer (when fixed by ``--auth`` or ``--reviewer``), vocabulary, choices
``GET  /v2c/api/ping``   a no-op: the page's (and the benchmark's) baseline round trip
``POST /v2c/api/view``   ``{clip_id?, step: -1|0|1, filters}``: a clip (the first of the queue without id)
``POST /v2c/api/decide`` ``{kind, clip_id, base_revision, decision_id, action, object, preposition,
                        target, note, confirm_new, filters}``: record, then the next clip of the queue
``POST /v2c/api/decision`` ``{decision_id}``: whether that decision is stored (``saved`` as ``/decide``
                        answers it, or null): what a page asks after a reconnect before it resends
``POST /v2c/api/undo``   ``{decision_id, filters}``: undo the reviewer's last decision
``POST /v2c/api/queue``  ``{filters, page}``: one page of the queue list
``POST /v2c/api/compose`` ``{clip_id, action, object, preposition, target}``: the command the grammar gives
``POST /v2c/api/export`` ``{name, replace}``: export; an existing name is refused unless ``replace``
``GET  /v2c/api/agreement`` the team-review summary (double-reviewed clips, kappa, exact match, clips
                        waiting for adjudication), computed once per journal revision; ``?reviewer=``: with
                        double review, kappa and exact match only for an adjudicator, and the viewer's blind
                        clips left out of the count (see :meth:`ReviewApp.agreement`)
``POST /v2c/api/progress`` ``{reviewer}``: the progress line alone (with ``--learn-every`` the idle page polls it,
                        so a background retrain's end shows when it happens)
======================= ==========================================================================

Every answer carries a ``Server-Timing: app;dur=MS`` header: the handler's own time, which the page's
Resource Timing shows beside the round trip.

Every answer carries ``notices`` (conflicts that overrode the caller's decisions since the newest one they
were shown, which the journal remembers per reviewer, so a fresh browser does not show old ones again) and
``progress`` (``total``, ``reviewed``, ``you``; ``by_status`` only without double review: counts that move
when a second reviewer saves would tell them the first judgement, so a blind reviewer gets none). A refusal
is a 4xx with ``{"error": "..."}`` in words that say what to do (409 with ``new_names`` and ``reduced`` for
names outside the vocabulary or typed text the stored name leaves words out of, 409 with ``exists`` for an
export name in use).

What is served: the workspace's ``media/`` folder only, through Gradio's ``/gradio_api/file=`` route
(``allowed_paths``); Gradio's upload route is removed (the app takes no uploads) and its upload and cache
folders are blocked. SSv2 videos outside ``media/`` are hard-linked (or copied) into
``ws.clip_media_dir(clip_id)`` the first time their clip is shown; the source path comes from
``clips.parquet``, never from a request.

With ``auth`` (the users file, :mod:`v2c_data.review.auth`) every page and API call needs a login and the
reviewer name is the login; ``reviewer`` fixes the name without a login; otherwise the page asks for a name and keeps it
in the browser.

Team review (rules in :mod:`v2c_data.review.team`): with ``double_review`` (a share, 0.1 = one clip in
ten) the sampled clips judged once wait in each other reviewer's ``second_review`` queue, and whoever is not
their first reviewer sees them **blind**: the view holds no decision (no history, revision, status, reviewer,
note; the fields start from the prediction or label), and the server saves the second judgement with the
revision it hid as ``base_revision``, so it is no stale-view conflict. An adjudicator (role ``adjudicator`` in
the users file, or every user of an app started with ``adjudicator=True`` without a login) sees every
judgement of a clip of the ``adjudicate`` queue side by side and records the final one (kind ``adjudicate``,
status ``adjudicated``); anyone else is refused with a 403.

>>> import tempfile
>>> from v2c_data.workspace import Workspace
>>> ReviewApp(Workspace.create(tempfile.mkdtemp())).queue.progress()["total"]
0
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import quote

from fastapi import Request

from v2c_data import schema
from v2c_data.commands import DEFAULT_PREPOSITIONS, PREPOSITIONS
from v2c_data.errors import V2CError
from v2c_data.objects import vocabulary
from v2c_data.review.queue import (
    ADJUDICATE,
    FILTER_STATUSES,
    ORDERS,
    SECOND_REVIEW,
    TEAM_MODES,
    UNKNOWN_NAME,
    Claims,
    QueueFilter,
    ReviewQueue,
    is_unknown,
    proposal_sources,
)
from v2c_data.review.store import NewNameError, ReviewStore, dropped_words, normalize_fields
from v2c_data.review.team import blind_view
from v2c_data.workspace import Workspace, atomic_path

STATIC = Path(__file__).parent / "static"
STATIC_FILES = {"review.js": "text/javascript", "review.css": "text/css"}
API = "/v2c/api"
PAGE_SIZE = 25
DECISION_KINDS = {"accept": "accepted", "correct": "accepted", "reject": "rejected", "flag": "flagged",
                  "skip": "skipped", "adjudicate": "adjudicated"}  # fmt: skip
"""Decision buttons (API ``kind``) and the status they store (accept/correct: ``corrected`` when edited)."""
KEYS: tuple[tuple[str, str], ...] = (
    ("Enter", "accept the fields shown (stored as a correction when you changed them)"),
    ("Ctrl+S", "save the correction (works inside text fields too)"),
    ("R", "reject the clip (unusable; left out of exports)"),
    ("F", "flag: type a note, then Enter"),
    ("S", "skip (recorded, status unchanged)"),
    ("J / →", "next clip"),
    ("K / ←", "previous clip"),
    ("1 … 0", "action: " + ", ".join(f"{(i + 1) % 10} {a}" for i, a in enumerate(schema.PRIMITIVES))),
    ("O / T / N", "edit the object / target / note"),
    ("Esc", "leave a text field (the keys above work again)"),
    ("A", "adjudicate: record the fields shown as the final decision (adjudicators only)"),
    ("Ctrl+Z", "undo your last decision"),
    ("Space", "play / pause"),
    (", / .", "one frame back / forward"),
    ("[ / ]", "slower / faster (kept across clips)"),
    ("/", "filters and export (Esc closes)"),
)
SPEEDS = (0.25, 0.5, 1.0, 1.5, 2.0, 4.0)
POLL_MS = 2000  # with --learn-every: how often an idle page asks for the progress line (a retrain's end shows then)
LEARN_NICENESS = 15  # the background retrain's niceness: saves keep the CPU they need while it trains
MAX_INT = 2**63 - 1


class ApiError(V2CError):
    """A request the API refuses: ``status`` (HTTP) and a message saying what to do; ``extra`` for the page."""

    def __init__(self, message: str, status: int = 400, **extra: object):
        super().__init__(message)
        self.status = status
        self.extra = extra



# ---- media -------------------------------------------------------------------------------------------
def playable_video(ws: Workspace, clip: dict) -> Path | None:
    """The clip's browser-playable video under ``WS/media`` (linked there on first use), or None.

    ``media_path`` (relative to media) wins; otherwise the original video (``Workspace.resolve_video``, the
    one rule for a clip's video) is hard-linked (copied across file systems) to
    ``clip_media_dir/video<suffix>``.
    """
    media = ws.media_dir.resolve()
    if clip.get("media_path"):
        path = (media / clip["media_path"]).resolve()
        return path if path.is_relative_to(media) and path.is_file() else None
    if not clip.get("video_path"):
        return None
    source = ws.resolve_video(clip)
    if not source.is_file():
        return None
    if source.resolve().is_relative_to(media):
        return source.resolve()
    target = ws.clip_media_dir(clip["clip_id"]) / f"video{source.suffix.lower()}"
    if not target.is_file():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.{threading.get_ident()}.link")
        try:  # a hard link names the source's own (durable) data: renamed into place, no fsync on a save's path
            tmp.unlink(missing_ok=True)
            os.link(source, tmp)
            os.replace(tmp, target)
        except OSError:
            tmp.unlink(missing_ok=True)
            with atomic_path(target) as copy:  # another file system: a real copy, written atomically
                shutil.copyfile(source, copy)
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


def _selections(prediction: dict | None) -> list[dict]:
    """Selected object/target boxes (frame, xyxy in decoded-frame pixels) and their names, for the overlay."""
    out = []
    for role in ("object", "target"):
        sel = (prediction or {}).get(f"{role}_selection")
        if sel and sel.get("xyxy"):
            unknown = is_unknown(sel)
            out.append({"role": role, "frame": sel.get("frame_index"), "xyxy": list(sel["xyxy"]),
                        "name": None if unknown else sel.get("name"), "answer": sel.get("answer"),
                        "unknown": unknown, "crop": sel.get("crop_path")})  # fmt: skip
    return out


# ---- the app -----------------------------------------------------------------------------------------
class ReviewApp:
    """The review UI of one workspace: its JSON API handlers (plain dicts in, dicts out) and the page.

    Not a store and not a queue: every decision goes through :meth:`ReviewStore.record`, and what is
    shown comes from :class:`ReviewQueue`. ``auth`` (``{"name": "password"}``) makes the login the reviewer;
    ``reviewer`` fixes the name without a login.
    """

    def __init__(self, ws: Workspace, *, run: str | os.PathLike | None = None, auth: dict[str, str] | None = None,
                 reviewer: str | None = None, roles: dict[str, frozenset[str]] | None = None,
                 adjudicator: bool = False, double_review: float = 0.0, learn_every: int | None = None):  # fmt: skip
        self.ws = ws
        ws.media_dir.mkdir(parents=True, exist_ok=True)
        self.store = ReviewStore.open(ws)
        self.queue = ReviewQueue(ws, self.store, run=run, double_review=double_review)
        self.learner = self._learner(learn_every, run, double_review)
        self.claims = Claims()
        self.auth = auth
        self.roles = roles or {}
        self.everyone_adjudicates = adjudicator and auth is None
        self.fixed_reviewer = reviewer.strip() if reviewer and reviewer.strip() else None
        self._blind_base: dict[tuple[str, str], int | None] = {}  # (reviewer, clip) -> the revision hidden from them
        self._agreement: tuple[int, dict] | None = None
        self._videos: dict[str, str] = {}  # clip id -> URL of its playable video
        self._card: tuple[ReviewQueue, dict | None] | None = None  # the queue's run's model card
        self._agreement_lock = threading.Lock()

    # ---- the closed loop (v2c_data.learn) -------------------------------------------------------------
    def _learner(self, every: int | None, run, double_review: float):
        """``--learn-every N``: retrain in the background after every N new journal rows; when a training ends,
        the queue is rebuilt on the new learned run (re-ranked) and swapped in whole."""
        if not every:
            return None
        from v2c_data.learn import BackgroundLearner

        class NiceLearner(BackgroundLearner):  # the child runs at a low priority (coreutils' nice)
            def _command(self) -> list[str]:
                command = super()._command()
                return ["nice", "-n", str(LEARN_NICENESS), *command] if shutil.which("nice") else command

        def reranked(card: dict) -> None:
            self.queue = ReviewQueue(self.ws, self.store, run=run, double_review=double_review)

        return NiceLearner(self.ws, every, on_done=reranked, head_revision=self.store.head_revision)

    def model_info(self, prediction: dict | None) -> dict | None:
        """Which learned model proposed the clip, its scores, and whether it predates the journal's head."""
        from v2c_data.learn import model_card, proposal_info
        from v2c_data.pipeline.runs import run_of_file

        queue = self.queue
        if self._card is None or self._card[0] is not queue:  # read once per queue (a retrain swaps it)
            found = run_of_file(queue.run_path) if queue.run_path else None
            self._card = (queue, model_card(self.ws, found[1]) if found else None)
        card = self._card[1]
        return proposal_info(card, prediction, self.store.head_revision()) if card else None

    def is_adjudicator(self, reviewer: str | None) -> bool:
        """Whether ``reviewer`` may record ``adjudicated`` decisions (and sees every judgement side by side)."""
        if self.auth is not None:
            return reviewer is not None and "adjudicator" in self.roles.get(reviewer, ())
        return self.everyone_adjudicates

    def close(self) -> None:
        self.store.close()

    # ---- inputs ----------------------------------------------------------------------------------
    def reviewer_of(self, typed: object, login: str | None) -> str:
        """Who acts: the login, else ``--reviewer``, else the name the page sent."""
        if self.auth is not None:
            if not login:
                raise ApiError("not logged in: reload the page and log in", 401)
            return login
        if self.fixed_reviewer:
            return self.fixed_reviewer
        name = typed.strip() if isinstance(typed, str) else ""
        if not name:
            raise ApiError("type your name in the Reviewer field (top left) first")
        return name

    def filter_of(self, raw: object, reviewer: str | None = None) -> QueueFilter:
        """A :class:`QueueFilter` from the page's ``filters`` object; a refusal names the bad value.

        ``reviewer`` is kept only for the ``second_review`` mode (each reviewer's queue is their own) and for the
        ``adjudicate`` list of a reviewer who is not an adjudicator (it leaves out the clips they judged blind).
        With double review, a reviewer who is not an adjudicator never finds a clip waiting for their blind review
        under a status filter (``blind``): that would tell them its first judgement."""
        raw = raw if isinstance(raw, dict) else {}

        def pick(name, allowed):
            value = raw.get(name)
            if value in (None, "", "any"):
                return None
            if value not in allowed:
                raise ApiError(f"{name} filter {str(value)[:40]!r} is not one of {', '.join(allowed)}")
            return value

        status = pick("status", FILTER_STATUSES)
        blind = bool(self.queue.double_review) and status not in TEAM_MODES and not self.is_adjudicator(reviewer)
        return QueueFilter(
            split=pick("split", schema.SPLITS),
            primitive=pick("primitive", schema.PRIMITIVES),
            object_set=pick("object_set", schema.OBJECT_SETS),
            status=status,
            disagree=raw.get("disagree") is True,
            order=pick("order", ORDERS) or "uncertainty",
            reviewer=reviewer if status == SECOND_REVIEW or (status == ADJUDICATE and not self.is_adjudicator(reviewer))
            else None,
            blind=blind,
            blind_to=reviewer if blind else None,
        )

    def _check_clip(self, clip_id: object) -> str:
        if not isinstance(clip_id, str) or not self.queue.has_clip(clip_id.strip()):
            raise ApiError(f"clip {str(clip_id)[:80]!r} is not in this workspace: pick one from the queue", 404)
        return clip_id.strip()

    @staticmethod
    def _revision(value: object, what: str) -> int | None:
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_INT:
            raise ApiError(f"{what} must be a revision number (1-{MAX_INT}) or null, got {str(value)[:40]}")
        return value

    # ---- views -----------------------------------------------------------------------------------
    def view(self, clip_id: str | None, f: QueueFilter, reviewer: str | None = None, message: str = "", *,
             ahead: bool = True, peek: bool = False) -> dict:  # fmt: skip
        """Everything the page shows for one clip (``clip`` None: the queue is empty).

        With ``ahead``, ``ahead`` holds the view of the clip after it (a peek: it claims nothing), which the page
        shows at once when this clip is decided, while the save is confirmed; the save's answer replaces it.
        """
        note = self.queue.order_note(f)
        if clip_id is None:
            return {"clip": None, "message": message or "no clip matches this queue", "order_note": note}
        if reviewer and not peek:
            self.claims.claim(clip_id, reviewer)
        clip = self.queue.clip_row(clip_id)
        prediction = self.queue.prediction(clip_id)
        status, revision = self.queue.status_of(clip_id)
        history = self.store.history(clip_id)
        # the fields start from the effective decision (what the export takes), else the clip's proposal
        effective = self.store.latest_decision(clip_id) if history else None
        proposal = self.queue.proposal(clip_id)
        fields = {k: proposal[k] for k in ("action", "object", "preposition", "target", "command", "source")}
        if fields["source"] == "prediction" and UNKNOWN_NAME in (fields["object"], fields["target"]):
            # a namer's "unknown" is no name: the field starts empty, for the reviewer to name
            fields = {**fields, "command": None, **{r: None for r in ("object", "target") if fields[r] == UNKNOWN_NAME}}
        adjudicator = self.is_adjudicator(reviewer)
        adjudicate = self.queue.team().adjudicate.get(clip_id) if adjudicator else None
        if adjudicator:  # an adjudicator sees every judgement, except of a second review still to be made
            hidden = adjudicate is None and self.queue.blind_for(clip_id, reviewer) is not None
        else:
            hidden = self.queue.hidden_from(clip_id, reviewer)
        own: list = []
        if hidden:  # blind: nothing of another reviewer's judgement goes to the page, before or after one's own
            if reviewer:
                self._blind_base[(reviewer, clip_id)] = revision
            own = [d for d in history if d.reviewer == reviewer and (d.author or d.reviewer) == reviewer]
            mine = [d for d in own if d.status != "skipped"]
            history, status, revision = own, SECOND_REVIEW, None
            effective = mine[-1] if mine and mine[-1].status != "undone" else None
        if effective is not None and effective.action:
            fields = {k: getattr(effective, k) for k in ("action", "object", "preposition", "target", "command")}
            fields["source"] = f"decision {effective.revision}"
        place, total = self.queue.position(f, clip_id)
        score, score_source = proposal["score"], proposal["score_source"]
        following = self.queue.neighbour(f, clip_id, +1, skip=self._held_for(reviewer))
        keyframes = [{"frame": int(i), "url": media_url(self.ws, p)}
                     for i, p in zip(clip.get("keyframes") or [], clip.get("keyframe_paths") or [], strict=False)]
        selections = _selections(prediction)
        for sel in selections:
            sel["crop"] = media_url(self.ws, sel["crop"])
        shown = {
            "clip": clip_id,
            "revision": revision,
            "status": status,
            "split": clip.get("split"),
            "object_set": clip.get("object_set"),
            "excluded_reason": clip.get("excluded_reason"),
            "where": f"{place:,} of {total:,} in this queue" if place else f"not in this queue ({total:,} clips)",
            "video": self._video_url(clip),
            "video_path": clip.get("video_path"),
            "next_video": self._video_url(self.queue.clip_row(following)) if following else None,
            "fps": float(clip.get("fps") or 12),
            "num_frames": (prediction or {}).get("num_frames") or clip.get("num_frames"),
            "width": (prediction or {}).get("width") or clip.get("width"),
            "height": (prediction or {}).get("height") or clip.get("height"),
            "keyframes": keyframes,
            "selections": selections,
            "predicted": None if prediction is None else {
                "command": prediction.get("command"), "status": prediction.get("status"),
                "detail": prediction.get("detail"), "score": score, "score_source": score_source,
                "score_note": proposal["score_note"],
                "topk": [{"action": t.get("action"), "score": t.get("score")}
                         for t in (prediction.get("action_topk") or [])[:5]] if score is not None else [],
                "model": self.model_info(prediction),
                "sources": proposal_sources(prediction),
            },  # fmt: skip
            "label": {"command": clip.get("command"), "text": clip.get("label")},
            "fields": fields,
            "history": [d.to_dict() for d in reversed(history)],
            "order_note": note,
            "message": message,
            "adjudicate": adjudicate,
        }
        if hidden:
            shown = self._blind(shown, prediction)
            if own:  # the reviewer's own rows (their blind judgement and what followed it) are theirs to see
                shown["history"] = [d.to_dict() for d in reversed(own)]
                if effective is not None:
                    shown["status"] = effective.status
        if ahead:
            shown["ahead"] = self.view(following, f, reviewer, ahead=False, peek=True) if following else None
        return shown

    def _video_url(self, clip: dict) -> str | None:
        """The URL of the clip's playable video (:func:`playable_video`); found ones are kept (they stay put)."""
        url = self._videos.get(clip["clip_id"])
        if url is None:
            video = playable_video(self.ws, clip)
            url = media_url(self.ws, video) if video else None
            if url is not None:
                if len(self._videos) > 10_000:
                    self._videos.clear()
                self._videos[clip["clip_id"]] = url
        return url

    @staticmethod
    def _blind(shown: dict, prediction: dict | None) -> dict:
        """``shown`` with no decision key at any depth (:func:`blind_view`; built without the decisions already).

        Not checked with :func:`leaked_fields` here: a first decision's note or reviewer may equal a word of the
        clip's own label by chance, which must not stop the page; the tests check the API's answers with it.
        """
        blind = blind_view(shown)
        predicted = blind.get("predicted")
        if predicted is not None and prediction is not None:
            predicted["status"] = prediction.get("status")  # the prediction's own status, not a decision's
        return {**blind, "status": SECOND_REVIEW, "revision": None, "history": [], "blind": True}

    def _held_for(self, reviewer: str | None) -> Callable[[str], bool] | None:
        return (lambda clip_id: self.claims.held_by_other(clip_id, reviewer)) if reviewer else None

    def first(self, f: QueueFilter, reviewer: str | None = None) -> dict:
        """The first unreviewed clip of the queue no other reviewer has on screen, else its first clip."""
        pending = QueueFilter(**{**f.__dict__, "status": f.status or "unreviewed"})
        skip = self._held_for(reviewer)
        clip_id = (self.queue.neighbour(pending, None, +1, skip=skip) or self.queue.neighbour(f, None, +1, skip=skip)
                   or self.queue.neighbour(f, None, +1))  # fmt: skip
        return self.view(clip_id, f, reviewer)

    def step(self, clip_id: str | None, step: int, f: QueueFilter, reviewer: str | None = None,
             message: str = "") -> dict:  # fmt: skip
        """The clip ``step`` places from ``clip_id`` (0: that clip; None: the queue's first)."""
        if clip_id is None:
            return self.first(f, reviewer)
        clip_id = self._check_clip(clip_id)
        if step == 0:
            return self.view(clip_id, f, reviewer, message)
        found = self.queue.neighbour(f, clip_id, step, skip=self._held_for(reviewer))
        if found is None:
            end = "end of the queue: change the filters (/) for more" if step > 0 else "start of the queue"
            return self.view(clip_id, f, reviewer, " · ".join(m for m in (message, end) if m))
        return self.view(found, f, reviewer, message)

    def compose(self, clip_id, action, object_text, preposition, target_text) -> dict:
        """The command the fields give, normalised by the grammar, or the reason they give none; with the
        preposition and target that would be stored (a transfer without a preposition takes its default, a
        single-object action drops both) and ``unused``: a typed target the action cannot take."""
        try:  # "accepted": what Enter (and Ctrl+S) send; the store makes it "corrected" when the fields were edited
            parts = normalize_fields(str(clip_id or "?"), "accepted", action or None, object_text, preposition or None,
                                     target_text)  # fmt: skip
        except V2CError as err:
            return {"command": None, "error": str(err), "new_names": {}, "reduced": {}, "unused": {},
                    "preposition": None, "target": None}  # fmt: skip
        reduced = {role: {"typed": " ".join(typed.split()), "stored": parts[role], "dropped": dropped}
                   for role, typed in (("object", object_text), ("target", target_text))
                   if isinstance(typed, str) and (dropped := dropped_words(typed, parts[role]))}  # fmt: skip
        unused = {}
        if isinstance(target_text, str) and target_text.strip() and parts["target"] is None \
                and parts["action"] not in schema.TRANSFER_PRIMITIVES:  # fmt: skip
            unused["target"] = {"typed": " ".join(target_text.split()), "action": parts["action"]}
        return {"command": parts["command"], "error": None, "new_names": parts["new_names"], "reduced": reduced,
                "unused": unused, "preposition": parts["preposition"], "target": parts["target"]}  # fmt: skip

    # ---- decisions -------------------------------------------------------------------------------
    def decide(self, body: dict, reviewer: str) -> dict:
        """Record one decision (``body`` as ``POST /v2c/api/decide``), then show the next clip of the queue."""
        kind = body.get("kind")
        if kind not in DECISION_KINDS:
            raise ApiError(f"kind {str(kind)[:40]!r} is not one of {', '.join(DECISION_KINDS)}")
        clip_id = self._check_clip(body.get("clip_id"))
        f = self.filter_of(body.get("filters"), reviewer)
        base = self._revision(body.get("base_revision"), "base_revision")
        status = DECISION_KINDS[kind]
        if status == "adjudicated" and not self.is_adjudicator(reviewer):
            how = ("give your user the role in the --auth file ({\"name\": {\"password\": ..., \"roles\": "
                   "[\"adjudicator\"]}})" if self.auth is not None else "start v2c review with --adjudicator")
            raise ApiError(f"{reviewer} is not an adjudicator: only the adjudicator role records the final decision "
                           f"of a clip ({how}); accept, correct, reject or flag it instead", 403)  # fmt: skip
        if base is None and (reviewer, clip_id) in self._blind_base:
            # a blind second review saw no decision on purpose: it is saved on the revision its view hid, so
            # only a save by someone else since then makes it a stale-view conflict
            base = self._blind_base[(reviewer, clip_id)]
        texts = {}
        for name in ("action", "object", "preposition", "target", "note", "decision_id"):
            value = body.get(name)
            if value is not None and not isinstance(value, str):
                raise ApiError(f"{name} must be text or null, got {type(value).__name__}")
            texts[name] = value or None
        if texts["action"] is not None and texts["action"] not in schema.PRIMITIVES:
            raise ApiError(f"clip {clip_id}: action {texts['action'][:40]!r} is not one of the ten primitives "
                           f"({', '.join(schema.PRIMITIVES)})")  # fmt: skip
        if not texts["decision_id"]:
            raise ApiError("decision_id is missing: the page sends one per decision (reload the page)")
        fields = {k: texts[k] for k in ("action", "object", "preposition", "target")}
        clip = self.queue.clip_row(clip_id)
        proposal = self.queue.proposal(clip_id)
        own_names = {clip.get("object"), clip.get("target"), proposal["object"], proposal["target"]} - {None}
        repeat = self.store.by_decision_id(texts["decision_id"]) is not None  # a resend of a stored decision
        try:  # the store holds the decision rules (accepted or corrected, which fields a status keeps, names)
            decision = self.store.record(clip_id, reviewer, status, note=texts["note"], base_revision=base,
                                         decision_id=texts["decision_id"], confirm_new=body.get("confirm_new") is True,
                                         shown_names=own_names, proposed=proposal["command"], check_dropped=True,
                                         **fields)  # fmt: skip
        except NewNameError as err:
            raise ApiError(str(err), 409, new_names=err.names, reduced=err.reduced, unused=err.unused) from err
        except V2CError as err:
            raise ApiError(str(err)) from err
        self._blind_base.pop((reviewer, clip_id), None)
        self.queue.refresh()
        if self.learner is not None:  # after the save returned: it only compares revisions, may start a thread
            self.learner.notice(decision.revision)
        shown = self.step(clip_id, +1, f, reviewer)
        saved = self.saved(decision)
        if repeat and decision.reviewer == reviewer:
            saved["repeat"] = True
            saved["text"] += " · stored from the first send, once"
        return {"saved": saved, "view": shown}

    def saved(self, decision) -> dict:
        """What the page is told of a stored decision (``/decide``'s and ``/decision``'s ``saved``)."""
        what = f"{decision.status} {decision.command}" if decision.command else decision.status
        saved = {"clip": decision.clip_id, "revision": decision.revision, "status": decision.status,
                 "command": decision.command, "decision_id": decision.decision_id,
                 "text": f"Saved {decision.clip_id}: {what} (revision {decision.revision})", "conflict": None,
                 "new_names": decision.new_names}  # fmt: skip
        if decision.conflict:
            saved["conflict"] = self._conflict_text(decision)
        if decision.status != "adjudicated" and not self.queue.hidden_from(decision.clip_id, decision.reviewer):
            effective = self.store.latest_decision(decision.clip_id)
            if effective is not None and effective.status == "adjudicated" and effective.revision != decision.revision:
                saved["adjudicated"] = effective.revision
                saved["text"] += (f" · kept in the history, but the adjudication (revision {effective.revision}) still "
                                  "decides this clip's export")  # fmt: skip
        return saved

    def decision(self, body: dict, reviewer: str) -> dict:
        """Whether ``reviewer``'s decision ``decision_id`` is stored: ``{"saved": ... | None}``."""
        decision_id = body.get("decision_id")
        if not isinstance(decision_id, str) or not decision_id:
            raise ApiError("decision_id is missing")
        stored = self.store.by_decision_id(decision_id)
        if stored is not None and stored.reviewer != reviewer:
            stored = None  # another reviewer's id: not theirs to know about
        return {"saved": self.saved(stored) if stored is not None else None}

    def _conflict_text(self, decision) -> str:
        overridden = next((d for d in self.store.history(decision.clip_id) if d.revision == decision.overrides), None)
        other = f"{overridden.reviewer} saved it ({overridden.status}, revision {overridden.revision})" \
            if overridden else "it was decided"  # fmt: skip
        return (f"conflict on {decision.clip_id}: {other} after you opened it; both are kept, yours is the latest. "
                "It waits in the 'conflict' queue for adjudication.")  # fmt: skip

    def notices(self, reviewer: str, after: object) -> list[dict]:
        """Conflicts that overrode ``reviewer``'s decisions after revision ``after``: told on their next action."""
        after = self._revision(after, "seen_notice") if after not in (None, 0) else 0
        after = max(after, self.store.seen_notice(reviewer))
        found = [{"revision": theirs.revision, "clip": theirs.clip_id,
                 "text": f"{theirs.reviewer} saved {theirs.clip_id} ({theirs.status}"
                         f"{' ' + theirs.command if theirs.command else ''}, revision {theirs.revision}) over your "
                         f"{yours.status} (revision {yours.revision}) from a stale view: both are kept; check it in "
                         "the 'conflict' queue"}
                for theirs, yours in self.store.overridden(reviewer, after)]  # fmt: skip
        if found:
            self.store.mark_seen(reviewer, found[-1]["revision"])
        return found

    def undo(self, body: dict, reviewer: str) -> dict:
        """Undo ``reviewer``'s last decision; show that clip."""
        decision_id = body.get("decision_id")
        if not isinstance(decision_id, str) or not decision_id:
            raise ApiError("decision_id is missing: the page sends one per decision (reload the page)")
        f = self.filter_of(body.get("filters"), reviewer)
        try:
            decision = self.store.undo_last(reviewer, decision_id=decision_id)
        except V2CError as err:
            raise ApiError(f"{err}") from err
        self.queue.refresh()
        text = f"Undone revision {decision.undoes} on {decision.clip_id}: now {decision.status} " \
               f"(revision {decision.revision})"  # fmt: skip
        saved = {"clip": decision.clip_id, "revision": decision.revision, "status": decision.status,
                 "command": decision.command, "text": text, "conflict": None, "new_names": None}  # fmt: skip
        return {"saved": saved, "view": self.view(decision.clip_id, f, reviewer)}

    # ---- lists and export ------------------------------------------------------------------------
    def queue_page(self, f: QueueFilter, page: object, viewer: str | None = None) -> dict:
        if isinstance(page, bool) or not isinstance(page, int) or not 1 <= page <= MAX_INT:
            raise ApiError(f"page must be a number from 1, got {str(page)[:40]}")
        rows, total = self.queue.page(f, (page - 1) * PAGE_SIZE, PAGE_SIZE, viewer=viewer)
        pages = max(1, -(-total // PAGE_SIZE))
        return {"rows": rows, "total": total, "page": min(page, pages), "pages": pages,
                "order_note": self.queue.order_note(f)}  # fmt: skip

    def agreement(self, viewer: str | None = None) -> dict:
        """The progress panel's team-review summary; computed once per journal revision (never on a save).

        With double review, only an adjudicator gets kappa and exact match: they move with the first judgement a
        blind second reviewer must not learn (nor probe by saving and undoing). Anyone else gets the
        double-reviewed count and the clips to adjudicate less the ones they judged blind: no figure of theirs
        changes with a judgement hidden from them."""
        if not self.queue.double_review or self.is_adjudicator(viewer):
            return self._team_summary()
        blind = self.queue.blind_judged(viewer)
        team = self.queue.team()  # kept up to date per save: no journal read here
        waiting = sum(1 for clip_id in team.adjudicate if self.queue.row_of(clip_id) not in blind)
        return {"double_reviewed": sum(1 for judges in team.judges.values() if len(judges) >= 2), "kappa": None,
                "kappa_low": None, "kappa_high": None, "exact_match": None, "adjudicate": waiting,
                "double_review_share": self.queue.double_review, "revision": team.head,
                "withheld": "kappa and exact match are shown to adjudicators (blind review)"}  # fmt: skip

    def _team_summary(self) -> dict:
        from v2c_data.review.agreement import team_review

        with self._agreement_lock:  # one computation at a time; requests meanwhile wait and reuse it
            head = self.store.head_revision()
            if self._agreement is None or self._agreement[0] != head:
                result = team_review(self.ws, per_reviewer=False)  # the summary: the journal only
                o = result.overall
                summary = {"double_reviewed": result.double_reviewed, "kappa": o.kappa, "kappa_low": o.kappa_low,
                           "kappa_high": o.kappa_high, "exact_match": o.exact_match, "adjudicate": result.adjudicate,
                           "double_review_share": self.queue.double_review, "revision": head}  # fmt: skip
                self._agreement = (head, summary)
            return self._agreement[1]

    def progress(self, reviewer: str | None) -> dict:
        """The page's progress counts: ``total``, ``reviewed``, ``you`` (clips whose effective decision is yours),
        and ``by_status`` only without double review (see the module docstring: nothing tells a blind
        reviewer the first judgement). Never who decided what."""
        progress = self.queue.progress()
        out = {"total": progress["total"], "reviewed": progress["reviewed"],
               "you": progress["by_reviewer"].get(reviewer or "", 0)}  # fmt: skip
        if not self.queue.double_review:
            out["by_status"] = progress["by_status"]
        if self.learner is not None:
            out["learn"] = self.learner.status()
        return out

    def export(self, name: object, replace: bool = False) -> dict:
        """Export the ground truth as ``name``; an existing export is replaced only with ``replace``."""
        from v2c_data.export import ExportError, export_workspace

        name = name.strip() if isinstance(name, str) else ""
        if not name:
            raise ApiError("type an export name first")
        if (self.ws.exports_dir / name).exists() and not replace:
            raise ApiError(f"export {name!r} exists: type another name, or confirm to replace it", 409, exists=True)
        try:
            result = export_workspace(self.ws, name, force=replace)
        except ExportError as err:
            raise ApiError(str(err), 409, exists=True) from err
        except V2CError as err:
            raise ApiError(str(err)) from err
        rows = ", ".join(f"{split} {n:,}" for split, n in result.rows.items())
        return {"path": str(result.path), "rows": result.rows,
                "text": f"Exported {result.path}: {rows}{' (replaced the old one)' if replace else ''}"}  # fmt: skip

    def config(self, login: str | None) -> dict:
        return {
            "reviewer": login if self.auth is not None else self.fixed_reviewer,
            "reviewer_fixed": self.auth is not None or self.fixed_reviewer is not None,
            "workspace": self.ws.root.name,
            "primitives": list(schema.PRIMITIVES),
            "prepositions": list(PREPOSITIONS),
            "splits": list(schema.SPLITS),
            "object_sets": list(schema.OBJECT_SETS),
            "statuses": list(FILTER_STATUSES),
            "orders": list(ORDERS),
            "vocabulary": vocabulary().names,
            "keys": [list(k) for k in KEYS],
            "adjudicator": self.is_adjudicator(login if self.auth is not None else self.fixed_reviewer),
            "double_review": self.queue.double_review,
            "speeds": list(SPEEDS),
            "transfer_primitives": list(schema.TRANSFER_PRIMITIVES),
            "default_prepositions": dict(DEFAULT_PREPOSITIONS),
            "learn": self.learner is not None,
            "poll_ms": POLL_MS,
        }

    # ---- HTTP ------------------------------------------------------------------------------------
    def mount(self, app, user_of: Callable[[Request], str | None] | None = None) -> None:
        """Add the JSON API and the page's static files to the FastAPI ``app`` (before Gradio's page is mounted
        on it: matched first, and the page never meets a 404 from a route still to come); close Gradio's upload
        route. ``user_of`` gives a request's login (:meth:`~v2c_data.review.auth.Sessions.user_of`)."""
        from fastapi.concurrency import run_in_threadpool
        from fastapi.responses import FileResponse, JSONResponse, Response
        from starlette.routing import Route

        def no_uploads(request):
            return JSONResponse({"error": "this app takes no uploads"}, 404)

        # Matched before Gradio's own routes (the router tries them in order): its upload route is closed.
        for path in ("/gradio_api/upload", "/gradio_api/upload/", "/gradio_api/upload_progress"):
            app.router.routes.insert(0, Route(path, no_uploads, methods=["GET", "POST", "PUT"]))

        methods: dict[str, str] = {}  # each API path's method

        def route(path: str, handler: Callable[[dict, str | None], dict], method: str = "POST") -> None:
            async def endpoint(request: Request):
                login = user_of(request) if user_of is not None and self.auth is not None else None
                if self.auth is not None and login is None:
                    return JSONResponse({"error": "not logged in: reload the page and log in"}, 401)
                body: object = dict(request.query_params)  # a GET's (the viewer's name: ?reviewer=)
                if method == "POST":
                    try:
                        body = json.loads(await request.body() or b"{}")
                    except (ValueError, UnicodeDecodeError) as err:
                        return JSONResponse({"error": f"request body is not JSON ({err})"}, 400)
                    if not isinstance(body, dict):
                        return JSONResponse({"error": "request body must be a JSON object"}, 400)
                started = time.perf_counter()
                try:
                    answer = await run_in_threadpool(handler, body, login)
                except ApiError as err:
                    return JSONResponse({"error": str(err), **err.extra}, err.status)
                except V2CError as err:
                    return JSONResponse({"error": str(err)}, 400)
                # the handler's own time (thread pool included), which the page's Resource Timing shows beside the
                # round trip: where a slow save's time went (benchmarks/bench_review_browser.py reports it)
                timing = {"Server-Timing": f"app;dur={1000 * (time.perf_counter() - started):.1f}"}
                return JSONResponse(answer, headers=timing)

            app.add_api_route(API + path, endpoint, methods=[method], include_in_schema=False)
            methods[API + path] = method

        def with_extras(reviewer: str | None, body: dict, answer: dict) -> dict:
            return {**answer, "reviewer": reviewer, "progress": self.progress(reviewer),
                    "notices": self.notices(reviewer, body.get("seen_notice")) if reviewer else []}  # fmt: skip

        def viewer(body, login) -> str | None:  # looking needs no name (a decision does)
            typed = body.get("reviewer")
            named = self.auth is not None or self.fixed_reviewer or (isinstance(typed, str) and typed.strip())
            return self.reviewer_of(typed, login) if named else None

        def view(body, login):
            reviewer = viewer(body, login)
            step = body.get("step", 0)
            if step not in (-1, 0, 1):
                raise ApiError(f"step must be -1, 0 or 1, got {str(step)[:20]}")
            shown = self.step(body.get("clip_id"), step, self.filter_of(body.get("filters"), reviewer), reviewer)
            return with_extras(reviewer, body, {"view": shown})

        def decide(body, login):
            reviewer = self.reviewer_of(body.get("reviewer"), login)
            return with_extras(reviewer, body, self.decide(body, reviewer))

        def undo(body, login):
            reviewer = self.reviewer_of(body.get("reviewer"), login)
            return with_extras(reviewer, body, self.undo(body, reviewer))

        def decision(body, login):
            return self.decision(body, self.reviewer_of(body.get("reviewer"), login))

        def queue(body, login):
            reviewer = viewer(body, login)
            return self.queue_page(self.filter_of(body.get("filters"), reviewer), body.get("page", 1), reviewer)

        def compose(body, login):
            return self.compose(*(body.get(k) for k in ("clip_id", "action", "object", "preposition", "target")))

        def export(body, login):
            self.reviewer_of(body.get("reviewer"), login)
            return self.export(body.get("name"), replace=body.get("replace") is True)

        route("/view", view)
        route("/decide", decide)
        route("/undo", undo)
        route("/decision", decision)
        route("/queue", queue)
        route("/compose", compose)
        route("/export", export)
        route("/config", lambda body, login: self.config(login), "GET")
        route("/ping", lambda body, login: {"ok": True}, "GET")
        route("/agreement", lambda body, login: self.agreement(viewer(body, login)), "GET")
        route("/progress", lambda body, login: {"progress": self.progress(viewer(body, login))})

        async def static(name: str):
            if name not in STATIC_FILES:
                return Response(status_code=404)
            return FileResponse(STATIC / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"})

        app.add_api_route("/v2c/static/{name}", static, methods=["GET"], include_in_schema=False)

        def elsewhere(request):  # the rest of /v2c/: answered here, never by the page's routes mounted after these
            path = request.url.path
            if path in methods:
                return JSONResponse({"error": f"{path} takes {methods[path]}"}, 405, headers={"Allow": methods[path]})
            return JSONResponse({"error": f"no such route: {path}"}, 404)

        app.router.routes.append(Route("/v2c/{rest:path}", elsewhere, methods=["GET", "HEAD", "POST", "PUT", "DELETE"]))
