"""The review queue: which clips to show, in which order, and how far the review has come.

The clips table is loaded once into a few numpy columns (150,000 clips are a few MB); every query is a
boolean mask over them plus a precomputed order, so filtering, paging and "next clip" cost milliseconds
and never render the whole table. The clips of a queue (and their ranks) are cached until the journal
changes, so "next" and "where am I" are binary searches. Review statuses come from the journal
(:mod:`v2c_data.review.store`): read in full once, then only the rows appended since
(:meth:`ReviewStore.changes_since`, by this app or by another process); progress counts are kept up to date
with them.

Order ``uncertainty`` puts the lowest proposal score of the newest prediction run first (clips with no score
last): the action score times the name scores where the run has them, 0 for a proposal without a command (it needs
a correction for sure). Only action scores of an action model or the trajectory prior count (``action_source``
model, prior or label_prior): a score copied from the label is no confidence, so a run without model scores falls
back to id order, and :meth:`ReviewQueue.order_note` says so. :func:`score_note` says in words which number the
review page shows above the proposed command, the one this order sorts by. Order ``id`` sorts by clip id.
"Disagrees" means the predicted command differs from the SSv2 label-derived one (both present).

The closed loop (:mod:`v2c_data.learn`): the newest run written by ``v2c learn`` is preferred to any other run,
and its score is the whole proposal's confidence (the action score times the learned namer's name scores).

The default queue (no split and no status filter) holds reviewable clips only: ``excluded`` clips and
``rejected`` ones are shown only when the split or status filter names them. Status ``conflict`` lists
clips whose effective decision was saved from a stale view. Two status filters are modes of team review
(:mod:`v2c_data.review.agreement` holds their rules): ``second_review`` is the reviewer's own blind double-review
queue (the deterministic share of clips sampled for a second review, judged once, by someone else), and
``adjudicate`` lists clips with a conflict or a double-review disagreement that no adjudicator has settled.
Both are computed from the journal once per journal revision (:meth:`ReviewQueue.team`), never per save.
:class:`Claims` keeps two reviewers from starting on the same clip: a clip shown to one reviewer is skipped
for the others for a few minutes.

>>> import tempfile
>>> from v2c_data import schema
>>> from v2c_data.review.store import ReviewStore
>>> from v2c_data.workspace import Workspace
>>> ws = Workspace.create(tempfile.mkdtemp())
>>> ws.write_clips(schema.from_rows([{"clip_id": f"ssv2:{i}", "source": "ssv2", "split": "train",
...     "primitive": "pick", "command": "pick cup", "object_set": "standard"} for i in (1, 2, 3)],
...     schema.CLIPS, "clips"))
>>> with ReviewStore.open(ws) as store:
...     queue = ReviewQueue(ws, store)
...     _ = store.record("ssv2:2", "ana", "rejected")
...     print(queue.ids(QueueFilter(status="unreviewed")), queue.neighbour(QueueFilter(), "ssv2:1", +1))
['ssv2:1', 'ssv2:3'] ssv2:3
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from v2c_data.errors import V2CError
from v2c_data.learn import latest_learned_run, proposal_confidence
from v2c_data.pipeline.names import UNKNOWN
from v2c_data.pipeline.runs import latest_run, load_run_file
from v2c_data.review.store import DECISIONS, ReviewStore
from v2c_data.review.team import adjudicate_set, double_review_sample, journal_frame, judgements, judges_in_order
from v2c_data.workspace import Workspace

QUEUE_STATUSES: tuple[str, ...] = ("unreviewed", "accepted", "corrected", "rejected", "flagged", "adjudicated")
"""A clip's queue status; ``undone`` clips count as unreviewed; ``skipped`` never changes a status."""

ADJUDICATION = "conflict"
SECOND_REVIEW = "second_review"
ADJUDICATE = "adjudicate"
TEAM_MODES: tuple[str, ...] = (SECOND_REVIEW, ADJUDICATE)
FILTER_STATUSES: tuple[str, ...] = (*QUEUE_STATUSES, ADJUDICATION, *TEAM_MODES)
"""What the status filter offers: a queue status, ``conflict`` (saved from a stale view), ``second_review``
(your blind double-review queue) or ``adjudicate`` (conflicts and double-review disagreements to settle)."""
CLAIM_SECONDS = 300.0  # how long a clip shown to one reviewer is skipped for the others

ORDERS: tuple[str, ...] = ("uncertainty", "id")

_CLIP_COLUMNS = ["clip_id", "split", "primitive", "object_set", "command"]
_PREDICTION_COLUMNS = ["clip_id", "action", "action_score", "command"]
MODEL_SCORE_SOURCE = "model"  # PREDICTIONS.action_source of a score that is a model's confidence
SCORED_SOURCES = (MODEL_SCORE_SOURCE, "prior", "label_prior")  # sources whose action_score is a confidence (the
# trajectory prior's, of its own proposal or of the label's action: pipeline.predict), not a copied label
_TEAM_REBUILD_CLIPS = 500  # more changed clips than this since the last look: read the whole journal again
_CACHED_QUEUES = 16  # filters whose clip positions are kept (the cache is emptied when the journal changes)
_CACHED_ROWS = 256  # clip and prediction rows kept as dicts (the tables never change while the queue lives)


class QueueError(V2CError, ValueError):
    """A queue query that names something the workspace does not have."""


@dataclass(frozen=True)
class QueueFilter:
    """Which clips the queue shows; None means "any". Not changed in place: build a new one."""

    split: str | None = None
    primitive: str | None = None
    object_set: str | None = None
    status: str | None = None
    disagree: bool = False
    order: str = "uncertainty"
    reviewer: str | None = None  # whose ``second_review`` queue (each reviewer's is their own)
    blind: bool = False  # the viewer is no adjudicator: a clip waiting for their blind review has no status for them
    blind_to: str | None = None  # that viewer (None: no name, so every clip judged once by someone is blind)


def _confidence(predictions: pa.Table, action_score: np.ndarray) -> np.ndarray:
    """A model's confidence in each proposed command: the action score times the namer's scores where it gives
    them (a learned run's ``object_selection.score``, ``target_selection.score``; see :mod:`v2c_data.learn`)."""
    parts = []
    for column in ("object_selection", "target_selection"):
        values = predictions[column] if column in predictions.column_names else None
        if values is None or "score" not in [f.name for f in values.type]:
            parts.append(np.full(len(action_score), np.nan))
            continue
        parts.append(pc.struct_field(values, "score").to_numpy(zero_copy_only=False).astype(float))
    has_command = pc.is_valid(predictions["command"]).to_numpy(zero_copy_only=False)
    target_used = (pc.is_valid(predictions["target"]).to_numpy(zero_copy_only=False)
                   if "target" in predictions.column_names else None)  # fmt: skip
    return proposal_confidence(action_score, *parts, has_command, target_used)


def suggestion(clip: dict, prediction: dict | None) -> dict:
    """What a clip proposes to its reviewer: the prediction when it has a command, else the label's fields.

    The one rule for a clip's proposal (the review page's fields start from it, an ``accepted`` decision is
    compared with its command, and the agreement statistics count corrections against it). ``source`` says
    where it came from: ``prediction``, ``label`` or ``none`` (then only the action, when there is one).

    >>> suggestion({"primitive": "pick", "object": "cup", "command": "pick cup"}, None)["source"]
    'label'
    """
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


UNKNOWN_NAME = UNKNOWN
"""What a namer answers for a crop below its threshold (:data:`v2c_data.pipeline.names.UNKNOWN`): shown as unknown,
never put in a field as a name."""


def _finite(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and np.isfinite(value) else None


def is_unknown(selection: dict | None) -> bool:
    """Whether a selection's namer gave no usable name (its name is :data:`UNKNOWN_NAME`, or its answer is)."""
    selection = selection or {}
    name, answer = selection.get("name"), selection.get("answer")
    return name == UNKNOWN_NAME or (name is None and isinstance(answer, str) and answer.strip().lower() == UNKNOWN_NAME)


def proposal_sources(prediction: dict | None) -> list[dict]:
    """Where each part of a prediction's proposal comes from, and its score, for the page.

    ``[{"role": "action" | "object" | "target", "name", "source", "score", "unknown"}]``: the action's
    ``action_source`` (model | label | prior | none) and ``action_score`` (a label's score is no confidence: none
    shown), each selection's ``name_source`` (imagenet, coco, openimages, learned, vlm, clip; absent from older
    runs) and ``score``. Read with ``get``: runs written before these columns existed give None for them.

    >>> proposal_sources({"action": "pick", "action_source": "prior", "action_score": 0.62,
    ...                   "object_selection": {"name": "cup", "name_source": "imagenet", "score": 0.81}})[1]
    {'role': 'object', 'name': 'cup', 'source': 'imagenet', 'score': 0.81, 'unknown': False}
    """
    if not prediction:
        return []
    out = []
    if prediction.get("action"):
        source = prediction.get("action_source") or MODEL_SCORE_SOURCE
        score = _finite(prediction.get("action_score")) if source != "label" else None
        out.append({"role": "action", "name": prediction["action"], "source": source, "score": score,
                    "unknown": False})  # fmt: skip
    for role in ("object", "target"):
        selection = prediction.get(f"{role}_selection") or {}
        name = selection.get("name") or prediction.get(role)
        if not selection and not name:
            continue
        unknown = is_unknown(selection) or name == UNKNOWN_NAME
        out.append({"role": role, "name": None if unknown else name, "source": selection.get("name_source"),
                    "score": _finite(selection.get("score")), "unknown": unknown})  # fmt: skip
    return out


SCORE_SOURCE_WORDS = {MODEL_SCORE_SOURCE: "model", "prior": "trajectory prior",
                      "label_prior": "trajectory prior of the label's action"}  # fmt: skip
"""What :func:`score_note` calls each of :data:`SCORED_SOURCES` (``pipeline.predict``'s ``action_source``)."""


def score_note(prediction: dict | None, score: float | None) -> str | None:
    """What the review page says above the proposed command: which number ``score`` is and where it came from.

    ``score`` is the clip's score in the uncertainty order (:meth:`ReviewQueue.score_of`), so the page and the
    order show one number: the action score of a model or the trajectory prior, times the name scores where the
    run has them; a proposal without a command sorts first (score 0), which the note says in words instead of a 0
    that reads as "sure of nothing". A score copied from the label, or no score, says so. None without a prediction.

    >>> score_note({"action_source": "label_prior", "action_score": 0.34, "command": "move cup"}, 0.34)
    "action score 0.34 (trajectory prior of the label's action)"
    >>> score_note({"action_source": "model", "action_score": 0.9, "command": "pick cup",
    ...             "object_selection": {"score": 0.5}}, 0.45)
    'command score 0.45 = action 0.90 (model) × object name 0.50'
    >>> score_note({"action_source": "prior", "action_score": 0.62, "command": None}, 0.0)
    'action score 0.62 (trajectory prior) · no command: first in uncertainty order'
    >>> score_note({"action_source": "label", "action_score": 1.0, "command": "pick cup"}, None)
    'score: label (copied from the label, not a confidence)'
    """
    if not prediction:
        return None
    source = prediction.get("action_source") or MODEL_SCORE_SOURCE
    if source == "label":
        return "score: label (copied from the label, not a confidence)"
    if source == "none":
        return "no score (no action was proposed)"
    if source not in SCORED_SOURCES:
        return f"no score (action source {source!r} gives no confidence)"
    action = _finite(prediction.get("action_score"))
    words = SCORE_SOURCE_WORDS[source]
    if action is None or score is None:
        return f"no score (the {words} gave no action score)"
    if not prediction.get("command"):
        return f"action score {action:.2f} ({words}) · no command: first in uncertainty order"
    roles = ("object", "target") if prediction.get("target") or "target" not in prediction else ("object",)
    names = [(role, _finite((prediction.get(f"{role}_selection") or {}).get("score"))) for role in roles]
    names = [f"{role} name {value:.2f}" for role, value in names if value is not None]  # those the command uses
    if not names:
        return f"action score {score:.2f} ({words})"
    return f"command score {score:.2f} = action {action:.2f} ({words}) × " + " × ".join(names)


def suggestions(clips: pa.Table, predictions: pa.Table | None) -> pa.Table:
    """:func:`suggestion` for many clips at once (the same rule, in Arrow; a test checks both agree).

    ``clips``: clip_id, primitive, object, preposition, target, command; ``predictions`` (or None): clip_id,
    action, object, preposition, target, command, one row per clip. Returns clip_id, action, object,
    preposition, target, command, source, one row per clip of ``clips``.
    """
    fields = ["action", "object", "preposition", "target", "command"]
    label = {"action": clips["primitive"], **{f: clips[f] for f in fields[1:]}}
    if predictions is not None and predictions.num_rows:
        at = pc.index_in(clips["clip_id"], value_set=predictions["clip_id"])
        predicted = {f: predictions[f].take(at) for f in fields}
    else:
        predicted = {f: pa.nulls(clips.num_rows, pa.string()) for f in fields}
    from_prediction = pc.fill_null(pc.greater(pc.utf8_length(predicted["command"]), 0), False)
    from_label = pc.fill_null(pc.greater(pc.utf8_length(label["command"]), 0), False)
    nothing = pa.nulls(clips.num_rows, pa.string())
    out = {"clip_id": clips["clip_id"]}
    for f in fields:
        otherwise = pc.coalesce(predicted["action"], label["action"]) if f == "action" else nothing
        out[f] = pc.if_else(from_prediction, predicted[f], pc.if_else(from_label, label[f], otherwise))
    out["source"] = pc.if_else(from_prediction, "prediction", pc.if_else(from_label, "label", "none"))
    return pa.table(out)


def _strings(column: pa.ChunkedArray) -> np.ndarray:
    return np.asarray(column.to_pylist(), dtype=object)


def _codes(column: pa.ChunkedArray) -> tuple[dict[str, int], np.ndarray]:
    """Small integer codes of a string column (None is a value too, as ""), for filters that compare integers.

    Arrow's hash encoding, not ``np.unique`` over Python strings: that sort holds the GIL for ~0.3 s per
    150,000-clip column, which a queue rebuilt after a background retrain would take from every save meanwhile.
    """
    encoded = pc.dictionary_encode(pc.fill_null(column.cast(pa.string()), "")).combine_chunks()
    names = encoded.dictionary.to_pylist()
    codes = encoded.indices.to_numpy(zero_copy_only=False).astype(np.int32)
    return {str(name): i for i, name in enumerate(names)}, codes


class ReviewQueue:
    """Filtered, ordered views of a workspace's clips with their review status. Thread-safe.

    It is not a cache of clip details: :meth:`clip_index` gives a row position, and the app reads the
    row it shows from ``clips`` / ``predictions`` (Arrow tables kept here).
    """

    def __init__(self, ws: Workspace, store: ReviewStore, run: str | Path | None = None, *,
                 double_review: float = 0.0, seed: int = 0):  # fmt: skip
        self.ws = ws
        self.store = store
        self._lock = threading.Lock()
        self.clips = ws.load_clips().sort_by("clip_id")
        ids = _strings(self.clips["clip_id"])
        self.clip_ids = ids
        self._row_of = {clip_id: i for i, clip_id in enumerate(ids)}
        self._split = _strings(self.clips["split"])
        self._primitive = _strings(self.clips["primitive"])
        self._object_set = _strings(self.clips["object_set"])
        self._filter_codes = {name: _codes(self.clips[name]) for name in ("split", "primitive", "object_set")}
        label_command = _strings(self.clips["command"])
        newest = latest_learned_run(ws) or latest_run(ws)  # the closed loop's newest model wins (v2c learn)
        self.run_path = Path(run) if run is not None else (newest.path if newest else None)
        self.predictions, pred_rows = self._load_predictions(ids)
        n = len(ids)
        self.prediction_row = pred_rows  # clip row -> prediction row, -1 when none
        has_pred = pred_rows >= 0
        self._score = np.full(n, np.nan)
        action_score = np.full(n, np.nan)  # breaks the ties of equal scores (the proposals without a command)
        self._score_source = np.full(n, None, dtype=object)  # action_source, per clip with a prediction
        pred_command = np.full(n, None, dtype=object)
        if has_pred.any():
            score = self.predictions["action_score"].to_numpy(zero_copy_only=False).astype(float)
            if "action_source" in self.predictions.column_names:
                source = _strings(self.predictions["action_source"])
            else:
                source = np.full(self.predictions.num_rows, MODEL_SCORE_SOURCE, dtype=object)
            self._score_source[has_pred] = source[pred_rows[has_pred]]
            from_model = has_pred.copy()
            from_model[has_pred] = np.isin(source[pred_rows[has_pred]], SCORED_SOURCES)
            self._score[from_model] = _confidence(self.predictions, score)[pred_rows[from_model]]
            action_score[from_model] = score[pred_rows[from_model]]
            pred_command[has_pred] = _strings(self.predictions["command"])[pred_rows[has_pred]]
        self._no_model_scores = None  # what order_note says when no clip has a model score
        if not np.isfinite(self._score).any():
            sources = sorted({str(s) for s in set(self._score_source.tolist()) if s is not None})
            why = f"scores come from {', '.join(sources)}" if sources else "no prediction run"
            self._no_model_scores = f"no model scores ({why}): uncertainty order falls back to id order"
        both = (pred_command != None) & (label_command != None)  # noqa: E711 - elementwise on objects
        self._disagree = both & (pred_command != label_command)
        self._no_command = np.isfinite(self._score) & (pred_command == None)  # noqa: E711 - scored 0: no command
        self._comparable = int(both.sum())  # clips with a predicted and a label command
        # Sort keys: NaN scores sort last; equal scores (all proposals without a command score 0) by their action
        # score, the least sure first; remaining ties keep clip-id order (lexsort is stable).
        last = lambda x: np.where(np.isnan(x), np.inf, x)  # noqa: E731
        by_score = np.lexsort((last(action_score), last(self._score)))
        self._orders = {"id": np.arange(n), "uncertainty": by_score}
        self._ranks = {name: np.argsort(order, kind="stable") for name, order in self._orders.items()}
        self._status = np.zeros(n, dtype=np.int8)  # index into QUEUE_STATUSES
        self._reviewer = np.full(n, None, dtype=object)
        self._revision = np.zeros(n, dtype=np.int64)  # effective revision, 0 when none
        self._conflict = np.zeros(n, dtype=bool)  # effective decision saved from a stale view
        self._status_counts = np.zeros(len(QUEUE_STATUSES), dtype=np.int64)
        self._status_counts[0] = n
        self._reviewed_by: Counter[str] = Counter()  # reviewer -> clips whose effective decision is theirs
        self._seen_revision = 0
        self._cache: dict[QueueFilter, tuple[np.ndarray, np.ndarray]] = {}
        self._rows: dict[tuple[int, int], dict] = {}
        self.double_review = double_review
        self._sampled = np.zeros(n, dtype=bool)  # clips queued for a second review
        if double_review:
            sample = double_review_sample(self.clips, double_review, seed)
            self._sampled[[self._row_of[c] for c in sample]] = True
        self._team: TeamState | None = None
        self._team_lock = threading.Lock()
        self._load_statuses()

    # ---- loading -------------------------------------------------------------------------------
    def _load_predictions(self, ids: np.ndarray) -> tuple[pa.Table, np.ndarray]:
        rows = np.full(len(ids), -1, dtype=np.int64)
        if self.run_path is None:
            return pa.table({name: pa.array([], pa.string()) for name in _PREDICTION_COLUMNS}), rows
        table, _ = load_run_file(self.run_path)  # a run in progress is read with its part files
        table = table.drop_columns([c for c in ("tracks",) if c in table.column_names])
        position = pc.fill_null(pc.index_in(table["clip_id"], value_set=pa.array(ids, pa.string())), -1)
        position = position.to_numpy()
        known = position >= 0
        rows[position[known]] = np.nonzero(known)[0]
        return table, rows

    def _load_statuses(self) -> None:
        # Head first: a row appended while latest() runs is then taken in again by refresh().
        head = self.store.head_revision()
        self._apply(self.store.latest())
        self._seen_revision = head

    def _apply(self, latest: pa.Table) -> None:
        """Take in effective decisions (rows of :meth:`ReviewStore.latest`, which owns the rule)."""
        rows = zip(_strings(latest["clip_id"]), _strings(latest["status"]), _strings(latest["reviewer"]),
                   latest["revision"].to_numpy(), latest["conflict"].to_numpy(zero_copy_only=False), strict=True)
        for clip_id, status, reviewer, revision, conflict in rows:
            row = self._row_of.get(clip_id)
            if row is None:
                continue
            new = QUEUE_STATUSES.index(status) if status in QUEUE_STATUSES else 0
            old, old_reviewer = self._status[row], self._reviewer[row]
            self._status_counts[old] -= 1
            self._status_counts[new] += 1
            if old > 0:
                self._reviewed_by[old_reviewer] -= 1
            if new > 0:
                self._reviewed_by[reviewer] += 1
            self._status[row] = new
            self._reviewer[row] = reviewer if new > 0 else None
            self._revision[row] = revision
            self._conflict[row] = bool(conflict)

    def refresh(self) -> None:
        """Take in journal rows appended since the last look (by anyone); cheap when there are none.

        Every query calls it, so the queue reflects other reviewers' saves without a reload.
        """
        with self._lock:
            rows = self.store.changes_since(self._seen_revision)
            if rows:
                changed = {row[0] for row in rows}
                # the changed clips' effective decisions (an adjudication outlives later rows), read again
                self._apply(self.store.latest(changed) if len(changed) <= _TEAM_REBUILD_CLIPS else self.store.latest())
                self._seen_revision = rows[-1][3]
                self._cache.clear()

    # ---- team review ---------------------------------------------------------------------------
    def team(self) -> TeamState:
        """Second-review and adjudicate state at the journal's head revision: read in full once, then only the
        clips of rows appended since are recomputed (one save costs one clip's history, not the journal)."""
        with self._team_lock:
            team = self._team
            rows = self.store.changes_since(team.head) if team is not None else []
            changed = {row[0] for row in rows}
            if team is None or len(changed) > _TEAM_REBUILD_CLIPS:
                self._team = TeamState.of(self.store, self.store.head_revision(), self._sampled, self.clip_ids,
                                          self._row_of)  # fmt: skip
            elif rows:
                team.update(self.store, changed, rows[-1][3], self._sampled, self._row_of)
            return self._team

    def blind_for(self, clip_id: str, reviewer: str | None) -> str | None:
        """The first reviewer of ``clip_id`` when ``reviewer`` may only see it blind (a pending second review
        of someone else's judgement; no name counts as someone else), else None."""
        if not self.double_review or not self.has_clip(clip_id) or not self._sampled[self._row_of[clip_id]]:
            return None
        first = self.team().first[self._row_of[clip_id]]
        return first if first is not None and first != reviewer else None

    def hidden_from(self, clip_id: str, reviewer: str | None) -> bool:
        """Whether the other judgements of ``clip_id`` are hidden from ``reviewer`` (not an adjudicator): a clip
        sampled for double review that someone else judged first, which ``reviewer`` is to judge blind
        (:meth:`blind_for`) or judged blind. After their judgement it stays so, or a look at the clip (or at
        counts that involve it) would tell them how it compared, and undo would let them change it."""
        if not self.double_review or not self.has_clip(clip_id) or not self._sampled[self._row_of[clip_id]]:
            return False
        judges = self.team().judges.get(self._row_of[clip_id])
        if not judges or judges[0] == reviewer:
            return False
        return len(judges) == 1 or reviewer in judges[1:]

    def blind_judged(self, reviewer: str | None) -> set[int]:
        """Rows of the clips ``reviewer`` judged after someone else (their blind judgements, sampled clips only)."""
        if not self.double_review:
            return set()
        return {row for row, judges in self.team().judges.items() if reviewer in judges[1:] and self._sampled[row]}

    # ---- queries -------------------------------------------------------------------------------
    def _mask(self, f: QueueFilter, team: TeamState | None = None) -> np.ndarray:
        """Which rows match ``f`` now (the caller holds the lock, after :meth:`refresh`)."""
        mask = np.ones(len(self.clip_ids), dtype=bool)
        for name, (code_of, codes) in self._filter_codes.items():
            value = getattr(f, name)
            if value:
                mask &= codes == code_of.get(value, -1)
        if not f.split:  # excluded clips only on purpose
            split_codes, codes = self._filter_codes["split"]
            mask &= codes != split_codes.get("excluded", -1)
        if f.status == ADJUDICATION:
            mask &= self._conflict
        elif f.status == SECOND_REVIEW:  # sampled, judged once, by someone else than f.reviewer
            mask &= self._waiting_for(team, f.reviewer)
        elif f.status == ADJUDICATE:
            mask &= team.to_adjudicate
            if f.reviewer is not None:  # not an adjudicator: never the clips they judged blind (see hidden_from)
                mask[list(self.blind_judged(f.reviewer))] = False
        elif f.status:
            if f.status not in QUEUE_STATUSES:
                raise QueueError(f"status filter {f.status!r} is not one of {', '.join(FILTER_STATUSES)}")
            mask &= self._status == QUEUE_STATUSES.index(f.status)
            if f.blind:  # a clip waiting for the viewer's blind review is in no status list (that would tell the
                mask &= ~self._waiting_for(team, f.blind_to)  # first judgement): in the default one and second_review
        else:  # rejected clips only on purpose
            keep = self._status != QUEUE_STATUSES.index("rejected")
            if f.blind:
                keep |= self._waiting_for(team, f.blind_to)
            mask &= keep
        if f.disagree:
            mask &= self._disagree
        return mask

    @staticmethod
    def _waiting_for(team: TeamState, viewer: str | None) -> np.ndarray:
        """Rows of the sampled clips judged once, by someone other than ``viewer``: their blind second review."""
        return (team.first != None) & (team.first != viewer)  # noqa: E711 - elementwise on objects

    def _queue(self, f: QueueFilter) -> tuple[np.ndarray, np.ndarray]:
        """Rows matching ``f`` in queue order, and their ranks in the full order (ascending); cached.

        :meth:`refresh` empties the cache whenever the journal changed, so an entry is never stale.
        """
        if f.order not in self._orders:
            raise QueueError(f"order {f.order!r} is not one of {', '.join(ORDERS)}")
        self.refresh()
        team = self.team() if f.status in TEAM_MODES or f.blind else None
        with self._lock:
            cached = self._cache.get(f)
            if cached is None:
                order = self._orders[f.order]
                positions = order[self._mask(f, team)[order]]
                cached = (positions, self._ranks[f.order][positions])
                if len(self._cache) >= _CACHED_QUEUES:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[f] = cached
            return cached

    def _positions(self, f: QueueFilter) -> np.ndarray:
        """Rows matching ``f``, in queue order."""
        return self._queue(f)[0]

    def count(self, f: QueueFilter) -> int:
        return len(self._positions(f))

    def ids(self, f: QueueFilter, offset: int = 0, limit: int | None = None) -> list[str]:
        """Clip ids of one page of the queue."""
        positions = self._positions(f)
        end = None if limit is None else offset + limit
        return [str(x) for x in self.clip_ids[positions[offset:end]]]

    def page(self, f: QueueFilter, offset: int, limit: int, viewer: str | None = None) -> tuple[list[dict], int]:
        """One page of queue rows (clip id, split, label command, prediction, score, status) and the total.

        ``no_command``: the score is 0 because the proposal has no command (it sorts first; see :func:`score_note`).

        A clip ``viewer`` may only see blind (:meth:`blind_for`) shows status ``second_review`` and no reviewer.
        """
        positions = self._positions(f)
        rows = []
        for row in positions[offset : offset + limit]:
            score = self._score[row]
            if self.hidden_from(str(self.clip_ids[row]), viewer) and self._reviewer[row] != viewer:
                rows.append({"clip_id": str(self.clip_ids[row]), "split": self._split[row],
                             "primitive": self._primitive[row], "score": None if np.isnan(score) else
                             round(float(score), 3), "score_source": self._score_source[row],
                             "no_command": bool(self._no_command[row]), "status": SECOND_REVIEW, "reviewer": None,
                             "conflict": False})  # fmt: skip
                continue
            rows.append({
                "clip_id": str(self.clip_ids[row]),
                "split": self._split[row],
                "primitive": self._primitive[row],
                "score": None if np.isnan(score) else round(float(score), 3),
                "score_source": self._score_source[row],
                "no_command": bool(self._no_command[row]),  # score 0: a proposal without a command (score_note)
                "status": QUEUE_STATUSES[self._status[row]],
                "reviewer": self._reviewer[row],
                "conflict": bool(self._conflict[row]),
            })  # fmt: skip
        return rows, len(positions)

    def neighbour(self, f: QueueFilter, clip_id: str | None, step: int,
                  skip: Callable[[str], bool] | None = None) -> str | None:  # fmt: skip
        """The clip ``step`` places after (+) or before (-) ``clip_id`` in the queue ``f``.

        ``clip_id`` need not match ``f`` (it may just have been decided out of an "unreviewed" queue): its
        place is its rank in the full order. With ``clip_id`` None, the queue's first clip. None at the end.
        Clips for which ``skip`` is true (claimed by another reviewer) are passed over.
        """
        positions, queue_ranks = self._queue(f)
        if not len(positions):
            return None
        direction = 1 if step > 0 else -1
        if clip_id is None or clip_id not in self._row_of:
            at, direction = 0, 1
        else:
            here = self._ranks[f.order][self._row_of[clip_id]]
            if step > 0:
                at = int(np.searchsorted(queue_ranks, here, side="right")) + step - 1
            else:
                at = int(np.searchsorted(queue_ranks, here, side="left")) + step
        while 0 <= at < len(positions):
            found = str(self.clip_ids[positions[at]])
            if skip is None or not skip(found):
                return found
            at += direction
        return None

    def order_note(self, f: QueueFilter) -> str | None:
        """What the reviewer must know about the order and filters of ``f``: None when they are what they say."""
        notes = [self._no_model_scores if f.order == "uncertainty" else None]
        if f.disagree and not self._comparable:
            notes.append("no clip has both a predicted and a label command (name objects with v2c predict --vlm "
                         "or --namer): the disagreement filter cannot match")  # fmt: skip
        return " · ".join(n for n in notes if n) or None

    def position(self, f: QueueFilter, clip_id: str) -> tuple[int | None, int]:
        """1-based place of ``clip_id`` in queue ``f`` (None when it is not in it) and the queue's length."""
        positions, queue_ranks = self._queue(f)
        row = self._row_of.get(clip_id)
        if row is None:
            return None, len(positions)
        at = int(np.searchsorted(queue_ranks, self._ranks[f.order][row]))
        found = at < len(positions) and positions[at] == row
        return (at + 1 if found else None), len(positions)

    # ---- one clip --------------------------------------------------------------------------------
    def row_of(self, clip_id: str) -> int | None:
        """The clip's row in :attr:`clips` (None for an unknown id)."""
        return self._row_of.get(clip_id)

    def has_clip(self, clip_id: str) -> bool:
        return isinstance(clip_id, str) and clip_id in self._row_of

    def clip_row(self, clip_id: str) -> dict:
        """The clips.parquet row of ``clip_id`` as a dict (a copy); :class:`QueueError` for an unknown id."""
        if not self.has_clip(clip_id):
            raise QueueError(f"clip {clip_id!r} is not in this workspace")
        return dict(self._row(self.clips, self._row_of[clip_id]))

    def prediction(self, clip_id: str) -> dict | None:
        """The prediction row of ``clip_id`` in the current run (a copy), or None."""
        row = self.prediction_row[self._row_of[clip_id]] if self.has_clip(clip_id) else -1
        return dict(self._row(self.predictions, int(row))) if row >= 0 else None

    def _row(self, table: pa.Table, row: int) -> dict:
        """One row of the clips or predictions table (both fixed for the queue's life), kept for a while: a save
        and the views around it read the same few rows several times, ~2 ms each on a wide 150,000-row table."""
        key = (id(table), row)
        found = self._rows.get(key)
        if found is None:
            found = table.slice(row, 1).to_pylist()[0]
            if len(self._rows) >= _CACHED_ROWS:
                self._rows.pop(next(iter(self._rows)))
            self._rows[key] = found
        return found

    def proposal(self, clip_id: str) -> dict:
        """The clip's proposal (:func:`suggestion`) with its score: the one place both are built for a clip.

        Keys: action, object, preposition, target, command, source (prediction | label | none), score (its
        score in the uncertainty order, or None), score_source, score_note (:func:`score_note`: that score in
        words), run (the prediction run's name, None without one).
        """
        score, score_source = self.score_of(clip_id)
        prediction = self.prediction(clip_id)
        run = self.run_path.stem if self.run_path is not None else None
        return suggestion(self.clip_row(clip_id), prediction) | {
            "score": score, "score_source": score_source, "score_note": score_note(prediction, score),
            "run": run}  # fmt: skip

    def score_of(self, clip_id: str) -> tuple[float | None, str | None]:
        """The clip's score in the uncertainty order (None when no model's or prior's) and its ``action_source``."""
        row = self._row_of[clip_id]
        score = self._score[row]
        return (None if np.isnan(score) else float(score)), self._score_source[row]

    def status_of(self, clip_id: str) -> tuple[str, int | None]:
        """Queue status and effective revision (None when never decided) of ``clip_id``."""
        self.refresh()
        row = self._row_of[clip_id]
        revision = int(self._revision[row])
        return QUEUE_STATUSES[self._status[row]], (revision or None)

    def progress(self) -> dict:
        """``total`` clips, ``reviewed`` (any status but unreviewed), ``by_status`` and ``by_reviewer``."""
        self.refresh()
        with self._lock:
            counts = self._status_counts.tolist()
            people = {name: n for name, n in self._reviewed_by.items() if n > 0}
        return {
            "total": len(self.clip_ids),
            "reviewed": len(self.clip_ids) - counts[0],
            "by_status": dict(zip(QUEUE_STATUSES, counts, strict=True)),
            "by_reviewer": dict(sorted(people.items())),
        }


@dataclass
class TeamState:
    """What double review and adjudication need from the journal at revision ``head``, per clip row.

    ``first``: the one reviewer who judged a sampled clip (None when the clip is not sampled, or judged by
    nobody or by two or more); ``judges``: clip row -> its judges in order (:func:`judges_in_order`);
    ``to_adjudicate``: clips of :func:`adjudicate_set`; ``adjudicate``: its entries (every judgement side by
    side) by clip id. Every rule is per clip (undo rows undo rows of their own clip),
    so :meth:`update` recomputes only the clips that changed.
    """

    head: int
    first: np.ndarray
    to_adjudicate: np.ndarray
    adjudicate: dict[str, dict]
    judges: dict[int, tuple[str, ...]]

    @classmethod
    def of(cls, store: ReviewStore, head: int, sampled: np.ndarray, clip_ids: np.ndarray,
           row_of: dict[str, int]) -> TeamState:  # fmt: skip
        n = len(clip_ids)
        first = np.full(n, None, dtype=object)
        to_adjudicate = np.zeros(n, dtype=bool)
        if head == 0:
            return cls(head, first, to_adjudicate, {}, {})
        frame = journal_frame(store.to_table())
        marks = judgements(frame)
        judges = {row_of[c]: names for c, names in judges_in_order(frame).items() if c in row_of}
        for row, names in judges.items():
            if sampled[row] and len(names) == 1:
                first[row] = names[0]
        entries = {e["clip_id"]: e for e in adjudicate_set(frame, marks) if e["clip_id"] in row_of}
        to_adjudicate[[row_of[c] for c in entries]] = True
        return cls(head, first, to_adjudicate, entries, judges)

    def update(self, store: ReviewStore, clip_ids: set[str], head: int, sampled: np.ndarray,
               row_of: dict[str, int]) -> None:  # fmt: skip
        """Recompute the state of ``clip_ids`` from their histories; the state is then that of ``head``."""
        for clip_id in clip_ids:
            row = row_of.get(clip_id)
            if row is None:
                continue
            history = pa.Table.from_pylist([d.to_dict() for d in store.history(clip_id)], schema=DECISIONS)
            frame = journal_frame(history)
            marks = judgements(frame)
            self.first[row] = marks["reviewer"].iloc[0] if sampled[row] and len(marks) == 1 else None
            names = judges_in_order(frame).get(clip_id)
            if names:
                self.judges[row] = names
            else:
                self.judges.pop(row, None)
            entry = adjudicate_set(frame, marks)
            self.to_adjudicate[row] = bool(entry)
            if entry:
                self.adjudicate[clip_id] = entry[0]
            else:
                self.adjudicate.pop(clip_id, None)
        self.head = head


class Claims:
    """Which reviewer has which clip on screen, so two reviewers do not start on (or step onto) the same clip.

    In memory (one app process); a claim lapses after ``seconds`` or when its reviewer moves on.

    >>> claims = Claims()
    >>> claims.claim("ssv2:1", "ana"); claims.held_by_other("ssv2:1", "ben"), claims.held_by_other("ssv2:1", "ana")
    (True, False)
    """

    def __init__(self, seconds: float = CLAIM_SECONDS, clock: Callable[[], float] = time.monotonic):
        self.seconds = seconds
        self._clock = clock
        self._lock = threading.Lock()
        self._by_clip: dict[str, tuple[str, float]] = {}
        self._by_reviewer: dict[str, str] = {}

    def claim(self, clip_id: str, reviewer: str) -> None:
        """``reviewer`` now has ``clip_id`` on screen (their previous claim ends)."""
        with self._lock:
            old = self._by_reviewer.get(reviewer)
            if old is not None and self._by_clip.get(old, ("",))[0] == reviewer:
                del self._by_clip[old]
            self._by_clip[clip_id] = (reviewer, self._clock())
            self._by_reviewer[reviewer] = clip_id

    def held_by_other(self, clip_id: str, reviewer: str) -> bool:
        with self._lock:
            holder = self._by_clip.get(clip_id)
            return holder is not None and holder[0] != reviewer and self._clock() - holder[1] < self.seconds
