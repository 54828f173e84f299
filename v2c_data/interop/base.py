"""What every outside format shares: the clips it is given, and the one door its decisions come back through.

A writer (Label Studio tasks, CVAT XML, a FiftyOne dataset) takes :func:`load_clip_records`: one
:class:`ClipRecord` per reviewable clip with a video, holding the clip's proposal (the review page's rule,
:func:`v2c_data.review.queue.suggestion`, over the newest run: the closed loop's newest ``v2c learn`` run first,
as the queue takes it), that run's boxes as :class:`BoxTrack` (object, target, hands) and the clip's
effective review decision. A reader turns a file into :class:`ImportedDecision` rows and hands them all to
:func:`store_decisions`, which stores them through :meth:`ReviewStore.record_many` as one transaction: the
journal's own rules check every one under its write lock, and the file is stored whole or not at all (the
decision ids make a second import of the same file store nothing). A file with one bad entry stores nothing and
says which entries are bad, and why.

>>> import tempfile
>>> from v2c_data.testing import make_clips
>>> from v2c_data.workspace import Workspace
>>> ws = Workspace.create(tempfile.mkdtemp())
>>> ws.write_clips(make_clips({"clip_id": "ssv2:1"}))
>>> good = ImportedDecision("task 1", "ssv2:1", "ana", "accepted", "pick", "cup", decision_id="t:1")
>>> bad = ImportedDecision("task 2", "ssv2:2", "ana", "accepted", "pick", "cup", decision_id="t:2")
>>> store_decisions(ws, [good, bad], source="tasks.json")
Traceback (most recent call last):
...
v2c_data.interop.base.InteropError: tasks.json: 1 of 2 decisions refused, nothing stored:
  task 2: clip 'ssv2:2' is not in this workspace
>>> store_decisions(ws, [good], source="tasks.json").stored, store_decisions(ws, [good], source="x").unchanged
(1, 1)
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from v2c_data.errors import V2CError
from v2c_data.review.store import NOT_GIVEN, BatchRefusedError, NewNameError, ReviewError, ReviewStore
from v2c_data.workspace import Workspace

ROLES: tuple[str, ...] = ("object", "target", "hand")
"""The box labels every format uses: the selected object (P1), the target (P2) and each hand track."""
COLOURS: dict[str, str] = {"object": "#1f77b4", "target": "#ff7f0e", "hand": "#2ca02c"}
"""The colour of each role's boxes in the tools' label specs."""


class InteropError(V2CError, ValueError):
    """A file of an outside tool that cannot be read or stored; the message names the file, entry and field."""


@dataclass(frozen=True)
class BoxTrack:
    """One trajectory of a clip in pixels of its decoded frames: ``frame_index`` (0-based, ascending) and one
    ``xyxy`` box (and detector ``score``) per frame. ``role`` is one of :data:`ROLES`."""

    role: str
    track_id: int
    frame_index: tuple[int, ...]
    xyxy: tuple[tuple[float, float, float, float], ...]
    score: tuple[float, ...] = ()


@dataclass(frozen=True)
class ClipRecord:
    """A clip as an outside tool is shown it. Built by :func:`load_clip_records`; never changed in place.

    ``proposal`` is the clip's proposal (action, object, preposition, target, command, source), ``score`` its
    confidence when a model gave one (None otherwise: a score copied from the label is no confidence),
    ``decision`` the clip's effective journal row as a dict (None when unreviewed).
    """

    clip_id: str
    split: str
    video: Path
    width: int | None
    height: int | None
    num_frames: int | None
    fps: float | None
    label_command: str | None
    proposal: dict
    run: str | None
    score: float | None
    tracks: tuple[BoxTrack, ...] = ()
    decision: dict | None = None


@dataclass(frozen=True)
class ImportedDecision:
    """One decision read from an outside tool's file, before it is stored. ``where`` names its entry in the
    file (``task 12 annotation 5``); ``decision_id`` is stable for the same entry, so a re-import stores
    nothing twice; ``proposed`` is the command the annotator was shown (None: none)."""

    where: str
    clip_id: str
    reviewer: str
    status: str
    action: str | None = None
    object: str | None = None
    preposition: str | None = None
    target: str | None = None
    note: str | None = None
    decision_id: str | None = None
    proposed: str | None = None
    base_revision: int | None = None


@dataclass(frozen=True)
class ImportReport:
    """What :func:`store_decisions` did: rows ``stored``, entries already in the journal (``unchanged``), and
    the stored rows' statuses."""

    source: str
    stored: int
    unchanged: int
    by_status: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        statuses = ", ".join(f"{status} {n}" for status, n in sorted(self.by_status.items())) or "none"
        return f"{self.source}: {self.stored} decisions stored ({statuses}), {self.unchanged} already in the journal"


def _track_of(track: dict, role: str) -> BoxTrack:
    return BoxTrack(role, int(track["track_id"]), tuple(track["frame_index"] or ()),
                    tuple(tuple(box) for box in track["xyxy"] or ()), tuple(track["score"] or ()))  # fmt: skip


def box_tracks(prediction: dict | None) -> tuple[BoxTrack, ...]:
    """The object, target and hand tracks of one PREDICTIONS row (object and target as its selections name
    them), object first; () without a prediction.

    >>> row = {"tracks": [{"track_id": 0, "kind": "hand", "frame_index": [0], "xyxy": [[0, 0, 5, 5]],
    ...        "score": [0.9]}, {"track_id": 1, "kind": "object", "frame_index": [0, 1],
    ...        "xyxy": [[1, 1, 4, 4], [2, 2, 5, 5]], "score": [1.0, 1.0]}],
    ...        "object_selection": {"track_id": 1}, "target_selection": None}
    >>> [(t.role, t.track_id, t.frame_index) for t in box_tracks(row)]
    [('object', 1, (0, 1)), ('hand', 0, (0,))]
    """
    if not prediction:
        return ()
    by_id = {t["track_id"]: t for t in prediction.get("tracks") or ()}
    out = []
    for role in ("object", "target"):
        selection = prediction.get(f"{role}_selection")
        if selection and selection.get("track_id") in by_id:
            out.append(_track_of(by_id[selection["track_id"]], role))
    out += [_track_of(t, "hand") for t in by_id.values() if t["kind"] == "hand"]
    return tuple(out)


def _model_score(prediction: dict | None) -> float | None:
    """The proposal's confidence (:func:`v2c_data.learn.proposal_confidence`) when an action model scored it."""
    import numpy as np

    from v2c_data.learn import proposal_confidence

    if not prediction or prediction.get("action_source") != "model" or prediction.get("action_score") is None:
        return None
    names = [(prediction.get(f"{role}_selection") or {}).get("score") for role in ("object", "target")]
    parts = [np.array([np.nan if s is None else s], float) for s in names]
    uses_target = bool(prediction.get("target")) if "target" in prediction else None
    value = proposal_confidence(np.array([prediction["action_score"]], float), *parts,
                                np.array([bool(prediction.get("command"))]),
                                None if uses_target is None else np.array([uses_target]))[0]  # fmt: skip
    return None if np.isnan(value) else float(value)


def newest_run(ws: Workspace):
    """The run the review queue proposes from: the newest ``v2c learn`` run, else the newest run (or None)."""
    from v2c_data.learn import latest_learned_run
    from v2c_data.pipeline.runs import latest_run

    return latest_learned_run(ws) or latest_run(ws)


def _video_header(video: Path) -> tuple[int, int, float, int] | None:
    """(width, height, fps, frames) as the container declares them, without decoding (a probe decodes every frame,
    seconds a clip); None when FFmpeg cannot open the file."""
    from v2c_data.video import VideoError, VideoReader

    try:
        with VideoReader(video, threads=False) as reader:
            return reader.stream.codec_context.width, reader.stream.codec_context.height, reader.fps, \
                reader.declared_frames  # fmt: skip
    except VideoError:
        return None


def load_clip_records(workspace: str | os.PathLike | Workspace,
                      clip_ids: Iterable[str] | None = None) -> list[ClipRecord]:  # fmt: skip
    """Every clip of the workspace that a reviewer could decide (not ``excluded``) and that has a video file,
    sorted by clip id, with its proposal from the newest run (:func:`newest_run`), that run's boxes and its
    effective decision. ``clip_ids`` limits them to those."""
    from v2c_data.pipeline.runs import load_predictions
    from v2c_data.review.queue import suggestion

    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    wanted = None if clip_ids is None else set(clip_ids)
    info = newest_run(ws)
    predictions = {}
    if info is not None:
        predictions = {row["clip_id"]: row for row in load_predictions(ws, info.name).to_pylist()}
    with ReviewStore.open(ws) as store:
        decisions = {row["clip_id"]: row for row in store.latest().to_pylist()}
    records = []
    for clip in sorted(ws.load_clips().to_pylist(), key=lambda c: c["clip_id"]):
        if clip["split"] == "excluded" or (wanted is not None and clip["clip_id"] not in wanted):
            continue
        video = ws.resolve_video(clip)
        if video is None or not video.is_file():
            continue
        prediction = predictions.get(clip["clip_id"])
        width, height, num_frames = (prediction or {}).get("width"), (prediction or {}).get("height"), None
        num_frames = (prediction or {}).get("num_frames") or clip.get("num_frames")
        fps = clip.get("fps")
        if not (width and height and fps and num_frames):
            header = _video_header(video)
            if header is None:  # a video FFmpeg cannot open: nothing to show in another tool either
                continue
            width, height = width or header[0], height or header[1]
            fps, num_frames = fps or header[2], num_frames or header[3]
        decision = decisions.get(clip["clip_id"])
        records.append(ClipRecord(
            clip_id=clip["clip_id"], split=clip["split"], video=video, width=width, height=height,
            num_frames=num_frames, fps=fps, label_command=clip["command"], proposal=suggestion(clip, prediction),
            run=info.name if info is not None and prediction else None, score=_model_score(prediction),
            tracks=box_tracks(prediction), decision=None if decision is None or decision["status"] == "undone"
            else decision,
        ))  # fmt: skip
    return records


def _entry(d: ImportedDecision, confirm_new: bool) -> dict:
    """``d`` as an entry of :meth:`ReviewStore.record_many`: the names its proposal showed are only kept, as on
    the page, and an ``accepted`` entry whose fields give another command than the one shown is ``corrected``."""
    return {"clip_id": d.clip_id, "reviewer": d.reviewer, "status": d.status, "action": d.action, "object": d.object,
            "preposition": d.preposition, "target": d.target, "note": d.note, "base_revision": d.base_revision,
            "decision_id": d.decision_id, "confirm_new": confirm_new, "shown_names": _names(d.proposed),
            "proposed": d.proposed if d.status == "accepted" else NOT_GIVEN}  # fmt: skip


def _reason(err: ReviewError, d: ImportedDecision) -> str:
    """The journal's refusal of ``d`` as the importer is told it: for a new name, how to add it on the command line."""
    if isinstance(err, NewNameError) and err.names and not (err.reduced or err.unused):
        said = "; ".join(f"{role} {name!r} is not in annotations/objects.yaml" for role, name in err.names.items())
        return f"clip {d.clip_id}: {said}: type a known name, or import with --confirm-new to add it"
    return str(err)


def store_decisions(workspace: str | os.PathLike | Workspace, decisions: list[ImportedDecision], *, source: str,
                    confirm_new: bool = False) -> ImportReport:  # fmt: skip
    """Store ``decisions`` (read from the file ``source``) in the workspace's journal, all of them or none.

    They go to :meth:`ReviewStore.record_many` as one batch: one transaction, checked by the journal's rules
    under its write lock, so another writer (a reviewer saving, a second import) cannot change the journal
    between the check and the write. When any entry is refused, :class:`InteropError` lists each refused entry
    with its reason and nothing is stored; so it is when another writer holds the journal too long. Each entry
    carries its ``decision_id``: one already imported is not stored again (``unchanged``). Names outside the
    vocabulary need ``confirm_new``, as on the review page, unless the proposal the annotator was shown named
    them.
    """
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    with ReviewStore.open(ws) as store:
        try:
            rows = store.record_many(_entry(d, confirm_new) for d in decisions)
        except BatchRefusedError as err:
            lines = "\n".join(f"  {decisions[i].where}: {_reason(why, decisions[i])}" for i, why in err.refused)
            raise InteropError(f"{source}: {len(err.refused)} of {len(decisions)} decisions refused, nothing stored:\n"
                               f"{lines}") from err  # fmt: skip
        except ReviewError as err:  # the journal itself: busy past its timeout
            raise InteropError(f"{source}: {err}; nothing of this file was stored, import it again") from err
    by_status: dict[str, int] = {}
    for row in rows:
        by_status[row.status] = by_status.get(row.status, 0) + 1
    return ImportReport(source, len(rows), len(decisions) - len(rows), by_status)


def _names(command: str | None) -> tuple[str, ...]:
    """Object and target names of a proposed command (the names the annotator was shown)."""
    if not command:
        return ()
    from v2c_data.commands import CommandError, parse_command

    try:
        parsed = parse_command(command)
    except CommandError:
        return ()
    return tuple(n for n in (parsed.object, parsed.target) if n)
