"""``v2c predict``: pre-annotate every clip of a workspace with the object-centric pipeline.

Per clip: decode the video, pick keyframes (or uniform frames with ``keyframes=False``), detect hands and
objects, link them into tracks, select the object (P1) and the target (P2) with their crops, name the
crops (VLM or CLIP), take the action (the ``--action`` predictions, else the clip's label primitive), and
compose the command. With ``dense_tracking`` (the default) detection and tracking run on every decoded
frame, so an object keeps one trajectory while it moves fast or is briefly hidden (keyframes can be many
frames apart, and a carried object split at release would otherwise come back as its own target); D(o)
and V(o) use the whole trajectory and the chosen instances (crops, B, hand IoU) are still keyframe boxes.
``dense_tracking=False`` detects on the keyframes only, as the paper describes. One row per clip lands in
``WS/predictions/RUN.parquet`` (:data:`schema.PREDICTIONS`) whatever happens, with
``status``/``reason``/``detail`` saying what it has and why.

Work is resumable: rows are written in part files (``predictions/.RUN.parts/``) every ``flush_every``
clips and merged atomically into ``RUN.parquet`` at the end (:mod:`v2c_data.pipeline.runs` owns these
files); a rerun skips clips already in either. Clip analysis runs on the run's executor (:mod:`v2c_data.run`:
``jobs`` local processes, or Ray Data tasks), each clip under ``timeout_s``; naming is the executor's model
stage (in the main process locally, an actor on Ray), batched over ``batch_size`` clips' crops.
The run's settings are kept in ``RUN.json`` and in the Parquet metadata (``b"v2c.run"``); resuming a run
with other settings is an error.

The preposition of a transfer command is the clip's template preposition when the predicted action is the
clip's own primitive, else :data:`v2c_data.commands.DEFAULT_PREPOSITIONS` (the one policy of
:func:`v2c_data.commands.from_fields`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa

from v2c_data import commands, schema
from v2c_data.errors import V2CError
from v2c_data.objects import normalize
from v2c_data.pipeline.boxes import crop as crop_box
from v2c_data.pipeline.detect import load_detector
from v2c_data.pipeline.keyframes import (
    DEFAULT_TAU,
    DEFAULT_TOP_M,
    KEYFRAME_FPS,
    WORKING_SHORT_SIDE,
    StreamingSelector,
    keyframes_of,
    to_gray,
)
from v2c_data.pipeline.runs import (
    RunPaths,
    RunSettingsError,
    finish_run,
    load_predictions,
    run_lock,
    start_run,
    write_part,
)
from v2c_data.pipeline.select import SelectionParams, select, with_blur
from v2c_data.pipeline.track import DEFAULT_MAX_GAP, DEFAULT_MIN_IOU, DEFAULT_STITCH_GAP, track
from v2c_data.pipeline.tracks import Tracks
from v2c_data.workspace import Workspace, WorkspaceError, read_parquet


class PredictError(V2CError, RuntimeError):
    """A run cannot start or resume."""


@dataclass(frozen=True)
class PredictSettings:
    """What a run does; stored with its predictions. The :data:`SPEED_KNOBS` only change speed."""

    run: str = "default"
    detector: str = "motion"
    namer: str | None = None  # vlm model / folder, ``clip:MODEL``, or None
    action: str | None = None  # TSM checkpoint, or ACTION_PREDICTIONS Parquet written by `v2c test-action`
    keyframes: bool = True
    tau: float = DEFAULT_TAU
    top_m: int = DEFAULT_TOP_M
    selection: bool = True
    selection_params: SelectionParams = field(default_factory=SelectionParams)
    dense_tracking: bool = True
    working_size: int = WORKING_SHORT_SIDE  # short side (px) of the analysis frames; crops come from the source
    min_iou: float = DEFAULT_MIN_IOU
    max_gap: int = DEFAULT_MAX_GAP
    stitch_gap: int = DEFAULT_STITCH_GAP
    jobs: int | None = None  # None: the machine's cores locally, the cluster's CPUs on Ray
    flush_every: int = 32
    executor: str = "local"  # local | ray (v2c_data.run)
    ray_address: str | None = None
    batch_size: int = 8  # clips per namer call (per actor batch on Ray)
    timeout_s: float | None = 300.0  # per clip, as ingest's; the clip is recorded as failed past it

    def identity(self) -> dict:
        """The settings that define the run's results (everything but speed knobs)."""
        data = asdict(self)
        for knob in SPEED_KNOBS:
            data.pop(knob)
        return data


SPEED_KNOBS = ("jobs", "flush_every", "executor", "ray_address", "batch_size", "timeout_s")


@dataclass
class ClipTask:
    """What a worker needs to analyse one clip."""

    clip_id: str
    video_path: str | None
    media_dir: str
    crop_prefix: str  # relative to WS/media


@dataclass
class ClipAnalysis:
    """A worker's result: everything but the names."""

    clip_id: str
    reason: str | None = None
    detail: list[str] = field(default_factory=list)
    num_frames: int | None = None
    width: int | None = None
    height: int | None = None
    keyframes: list[int] = field(default_factory=list)
    tracks: list[dict] = field(default_factory=list)
    selections: dict[str, dict | None] = field(default_factory=dict)  # object, target
    candidates: list[dict] = field(default_factory=list)
    crops: dict[str, np.ndarray] = field(default_factory=dict)  # selection key -> BGR crop to name


# ---- stage 1: one clip, in a worker ---------------------------------------------------------------
@dataclass
class Decoded:
    """A clip as the pipeline sees it: the analysis frames (sampled at :data:`KEYFRAME_FPS`, upright BGR
    with the short side at most ``working_size`` px) and how they map to the source video.

    ``source_index[p]`` is the source frame number of analysis frame ``p``; ``scale`` turns working pixels
    into source pixels (1.0 when the source is no larger); ``keyframes`` are source frame numbers, chosen
    while decoding by the one keyframe rule (:class:`StreamingSelector`, as ingest and ``v2c keyframes``).
    """

    frames: np.ndarray
    source_index: np.ndarray
    num_frames: int
    width: int
    height: int
    scale: tuple[float, float]
    keyframes: np.ndarray

    def positions(self, source_frames) -> np.ndarray:
        """Analysis positions of source frame numbers (each must be an analysis frame)."""
        return np.searchsorted(self.source_index, np.asarray(source_frames, dtype=np.int64))

    @property
    def scaled(self) -> bool:
        return self.scale != (1.0, 1.0)


def _decode(path: str, settings: PredictSettings) -> Decoded:
    """One streaming pass over ``path``: every frame decoded, the sampled ones converted once, small, and
    scored for keyframes on the way; the full-size frames are never kept."""
    from v2c_data.video import VideoReader

    selector = StreamingSelector(tau=settings.tau, top_m=settings.top_m)
    frames, indices = [], []
    with VideoReader(path) as reader:
        for index, frame in reader.frames(sample_fps=KEYFRAME_FPS, short_side=settings.working_size):
            if settings.keyframes:
                selector.add(index, to_gray(frame))
            frames.append(frame)
            indices.append(index)
        size = reader.upright_size()
        num_frames = reader.num_decoded
    if not frames:
        raise OSError(f"{path}: no frames could be decoded")
    stacked = np.stack(frames)
    del frames
    width, height = size
    scale = (width / stacked.shape[2], height / stacked.shape[1])
    source_index = np.asarray(indices, np.int64)
    if settings.keyframes:
        keyframes = np.asarray(selector.result()[0], np.int64)
    else:
        keyframes = source_index[_uniform(len(source_index), settings.top_m)]
    return Decoded(stacked, source_index, int(num_frames), int(width), int(height), scale, keyframes)


def _uniform(count: int, top_m: int) -> np.ndarray:
    return np.unique(np.linspace(0, count - 1, min(top_m, count)).round().astype(np.int64))


def _frame_indices(frames: np.ndarray, settings: PredictSettings) -> np.ndarray:
    """Keyframes (or uniform frames) of already decoded analysis ``frames``: positions into them."""
    if settings.keyframes:
        return keyframes_of(frames, settings.tau, settings.top_m).indices
    return _uniform(len(frames), settings.top_m)


def _track_rows(tracks: Tracks, stats, decoded: Decoded | None) -> list[dict]:
    roles = dict(zip(stats.track_id.tolist(), stats.role.tolist(), strict=True)) if stats is not None else {}
    disp = dict(zip(stats.track_id.tolist(), stats.displacement.tolist(), strict=True)) if stats is not None else {}
    vert = dict(zip(stats.track_id.tolist(), stats.vertical_variance.tolist(), strict=True)) if stats else {}
    rows = []
    ordered = tracks.sorted()
    frame_index, xyxy = _to_source(ordered.frame_index, ordered.xyxy, decoded)
    for tid in np.unique(ordered.track_id):
        mine = ordered.track_id == tid
        part = ordered[mine]
        kind = str(part.kind[0])
        labels = [v for v in (part.label.tolist() if part.label is not None else []) if v]
        rows.append(
            {
                "track_id": int(tid),
                "kind": kind,
                "label": max(set(labels), key=labels.count) if labels else None,
                "role": roles.get(int(tid)) if kind == "object" else None,
                "displacement": disp.get(int(tid)) if kind == "object" else None,
                "vertical_variance": vert.get(int(tid)) if kind == "object" else None,
                "frame_index": frame_index[mine].tolist(),
                "xyxy": xyxy[mine].tolist(),
                "score": part.score.tolist(),
                "contact": part.contact.tolist() if part.contact is not None else None,
                "side": part.side.tolist() if part.side is not None else None,
            }
        )
    return rows


def _to_source(positions: np.ndarray, xyxy: np.ndarray, decoded: Decoded | None) -> tuple[np.ndarray, np.ndarray]:
    """Analysis positions and working-pixel boxes as source frame numbers and source pixels."""
    if decoded is None:
        return np.asarray(positions), np.asarray(xyxy)
    frames = decoded.source_index[np.asarray(positions, np.int64)]
    if not decoded.scaled:
        return frames, np.asarray(xyxy)
    sx, sy = decoded.scale
    return frames, np.asarray(xyxy, np.float64) * np.array([sx, sy, sx, sy])


def _crop(frame: np.ndarray | None, xyxy) -> np.ndarray | None:
    """The box ``xyxy`` (pixels of ``frame``) cut from ``frame``, clamped; None if under 2 px a side."""
    if frame is None:
        return None
    pixels = crop_box(frame, xyxy)
    return None if pixels is None else np.ascontiguousarray(pixels)


def _source_frames(task: ClipTask, decoded: Decoded | None, positions: set[int]) -> dict[int, np.ndarray]:
    """The frames the crops are cut from, by analysis position: the analysis frames themselves when they are
    the source's size, else the source frames at full resolution, decoded once more up to the last of them."""
    if decoded is None or not positions:
        return {}
    if not decoded.scaled:
        return {p: decoded.frames[p] for p in positions}
    from v2c_data.video import VideoReader

    wanted = {int(decoded.source_index[p]): p for p in positions}
    found = {}
    with VideoReader(task.video_path) as reader:
        for index, frame in reader.frames(only=set(wanted)):
            found[wanted[index]] = frame
    return found


def _selection_row(choice, role: str, task: ClipTask, sources: dict, decoded, result: ClipAnalysis,
                   key: str) -> dict:  # fmt: skip
    from v2c_data.video import write_jpeg

    frame_index, xyxy = _to_source(np.array([choice.frame_index]), np.array([choice.xyxy], np.float64), decoded)
    frame_index, xyxy = int(frame_index[0]), [float(v) for v in xyxy[0]]
    row = {
        "role": role,
        "track_id": choice.track_id,
        "frame_index": frame_index,
        "xyxy": xyxy if decoded is not None and decoded.scaled else list(choice.xyxy),
        "blur": choice.blur,
        "hand_iou": choice.hand_iou,
        "quality": choice.quality,
        "crop_path": None,
    }
    crop = _crop(sources.get(choice.frame_index), row["xyxy"])
    if crop is not None:
        name = f"{task.crop_prefix}-{key}-t{frame_index}.jpg"
        write_jpeg(Path(task.media_dir) / name, crop)
        row["crop_path"] = name
        result.crops[key] = crop
    return row


def _unselected(tracks: Tracks, instances: np.ndarray) -> list:
    """``--no-selection``: every object track, at its highest-scoring box (earliest on ties) among the
    ``instances`` (keyframe) boxes, or among all of them when none is one, by track id."""
    from v2c_data.pipeline.select import Choice, hand_overlap

    iou = hand_overlap(np.zeros(len(tracks), np.int64), tracks)
    choices = []
    for tid in np.unique(tracks.track_id[tracks.is_object]):
        rows = np.flatnonzero(tracks.is_object & (tracks.track_id == tid))
        rows = rows[instances[rows]] if instances[rows].any() else rows
        row = int(rows[np.argmax(tracks.score[rows])])
        blur = None if tracks.blur is None or np.isnan(tracks.blur[row]) else float(tracks.blur[row])
        choices.append(
            Choice("candidate", int(tid), int(tracks.frame_index[row]), tuple(tracks.xyxy[row].tolist()), blur,
                   float(iou[row]), float(tracks.score[row]))
        )  # fmt: skip
    return choices


def _to_analysis(boxes: Tracks, decoded: Decoded) -> Tracks:
    """Boxes of a detector that reads no frames (source frame numbers, source pixels) on the analysis frames
    (positions, working pixels); boxes on frames that are not analysis frames are dropped."""
    if len(boxes) == 0:
        return boxes
    at = np.searchsorted(decoded.source_index, boxes.frame_index)
    keep = (at < len(decoded.source_index)) & (decoded.source_index[np.minimum(at, len(decoded.source_index) - 1)]
                                                == boxes.frame_index)  # fmt: skip
    boxes = boxes[keep]
    sx, sy = decoded.scale
    xyxy = boxes.xyxy / np.array([sx, sy, sx, sy]) if decoded.scaled else boxes.xyxy
    return replace(boxes, frame_index=at[keep].astype(np.int64), xyxy=np.asarray(xyxy, np.float64))


def analyse_clip(task: ClipTask, settings: PredictSettings) -> ClipAnalysis:
    """Stage 1 of one clip (decode, keyframes, detect, track, select, crops); never raises for bad input.

    Detection, tracking and selection run on the analysis frames (:class:`Decoded`); what is stored (frame
    numbers, boxes, width and height) is in the source video's frames and pixels, and crops are cut from
    the source frames."""
    result = ClipAnalysis(clip_id=task.clip_id)
    detector = _detector(settings.detector)
    decoded = frames = None
    if task.video_path is None or not Path(task.video_path).is_file():
        result.reason = "no_video"
        result.detail.append(f"no video file ({task.video_path or 'video_path is null'})")
        if detector.needs_frames:
            return result
    else:
        try:
            decoded = _decode(task.video_path, settings)
        except OSError as err:
            result.reason = "unreadable_video"
            result.detail.append(str(err))
            return result
        frames = decoded.frames
        result.num_frames, result.height, result.width = decoded.num_frames, decoded.height, decoded.width
    if decoded is not None:
        indices = decoded.positions(decoded.keyframes)
        result.keyframes = [int(i) for i in decoded.keyframes]
    else:
        indices = detector.frame_indices(task.clip_id)
        result.num_frames = int(indices.max()) + 1 if indices.size else None
        result.keyframes = [int(i) for i in indices]
    detect_at = np.arange(len(frames)) if frames is not None and settings.dense_tracking else indices
    try:
        if decoded is not None and not detector.needs_frames:
            boxes = _to_analysis(detector.detect(frames, decoded.source_index[detect_at], task.clip_id), decoded)
        else:
            hint = {"keyframes": indices} if getattr(detector, "uses_keyframes", False) else {}
            boxes = detector.detect(frames, detect_at, task.clip_id, **hint)
    except V2CError as err:
        result.reason = result.reason or "detector_error"
        result.detail.append(f"detector {settings.detector}: {err}")
        return result
    tracks = track(boxes, settings.min_iou, settings.max_gap, settings.stitch_gap, frames)
    if frames is not None:
        tracks = with_blur(tracks, frames)
    instances = np.isin(tracks.frame_index, indices)
    if settings.selection:
        selection = select(tracks, settings.selection_params, instances)
        result.tracks = _track_rows(tracks, selection.stats, decoded)
        if selection.status != "ok":
            result.reason = result.reason or selection.status
            result.detail.append(f"selection: {selection.status.replace('_', ' ')}")
        chosen = {"object": selection.object, "target": selection.target}
        sources = _source_frames(task, decoded, {c.frame_index for c in chosen.values() if c is not None})
        for key, choice in chosen.items():
            result.selections[key] = (
                _selection_row(choice, key, task, sources, decoded, result, key) if choice else None
            )
    else:
        result.tracks = _track_rows(tracks, None, decoded)
        choices = _unselected(tracks, instances)
        if not choices:
            result.reason = result.reason or "no_detections"
            result.detail.append("selection: no detections")
        sources = _source_frames(task, decoded, {c.frame_index for c in choices})
        for position, choice in enumerate(choices):
            result.candidates.append(
                _selection_row(choice, "candidate", task, sources, decoded, result, f"c{position}")
            )
        for key, position in (("object", 0), ("target", 1)):
            if position < len(result.candidates):
                result.selections[key] = {**result.candidates[position], "role": key}
    return result


_DETECTORS: dict[str, object] = {}


def _detector(spec: str):
    """One detector per process (the Something-Else file is parsed once)."""
    if spec not in _DETECTORS:
        _DETECTORS[spec] = load_detector(spec)
    return _DETECTORS[spec]


class NameStage:
    """The namer as a model stage of the executor: loaded once (per actor on Ray), names batches of analyses."""

    def __init__(self, spec: str):
        from v2c_data.pipeline.vlm import load_namer

        self.namer = load_namer(spec)

    def __call__(self, analyses: list[ClipAnalysis]) -> list[ClipAnalysis]:
        name_analyses(analyses, self.namer)
        return analyses


def _failed_analysis(task: ClipTask, err: BaseException) -> ClipAnalysis:
    """The analysis of a clip whose worker timed out, crashed or hit bad input (``run.is_bad_input``)."""
    return ClipAnalysis(clip_id=task.clip_id, reason=getattr(err, "reason", "unreadable_video"), detail=[str(err)])


# ---- stage 2: names, action, command, in the main process ------------------------------------------
@dataclass(frozen=True)
class ClipContext:
    """What the clips table says about a clip: its label primitive and template preposition."""

    primitive: str | None
    preposition: str | None


def _action_of(clip_id: str, context: ClipContext, actions: dict[str, dict] | None) -> dict:
    if actions is not None:
        found = actions.get(clip_id)
        if found is not None:
            return {**found, "action_source": "model"}
        return {"action": None, "action_score": None, "action_topk": None, "action_source": "none"}
    if context.primitive:
        topk = [{"action": context.primitive, "score": 1.0}]
        return {"action": context.primitive, "action_score": 1.0, "action_topk": topk, "action_source": "label"}
    return {"action": None, "action_score": None, "action_topk": None, "action_source": "none"}


def compose_row(analysis: ClipAnalysis, context: ClipContext, actions: dict | None, run: str, named: bool) -> dict:
    """The PREDICTIONS row of one analysed (and named) clip."""
    reason, detail = analysis.reason, list(analysis.detail)
    action = _action_of(analysis.clip_id, context, actions)
    object_sel, target_sel = analysis.selections.get("object"), analysis.selections.get("target")
    if object_sel is not None and not named and reason is None:
        reason = "no_namer" if analysis.crops else "no_video"
        detail.append("no namer given (--vlm or --namer)" if analysis.crops else "no crop to name")
    object_name = object_sel.get("name") if object_sel else None
    if object_sel is not None and named and object_name is None and reason is None:
        reason = "unnamed"
        detail.append(f"the namer's answer {object_sel.get('answer')!r} names no object")
    if action["action"] is None and reason is None:
        reason = "no_action"
        detail.append("no action: give --action, or the clip has no label primitive")
    command = preposition = target = None
    if action["action"] and object_name:
        target_name = target_sel.get("name") if target_sel else None
        same = action["action"] == context.primitive
        composed = commands.from_fields(action["action"], object_name, context.preposition if same else None,
                                        target_name)  # fmt: skip
        command, preposition, target = composed.text, composed.preposition, composed.target
    if command is not None:
        status = "ok" if reason is None else "partial"
    else:
        status = "partial" if object_sel is not None else "failed"
    return {
        "clip_id": analysis.clip_id,
        "run": run,
        "status": status,
        "reason": reason,
        "detail": "; ".join(detail) or None,
        "num_frames": analysis.num_frames,
        "width": analysis.width,
        "height": analysis.height,
        "keyframes": analysis.keyframes,
        "tracks": analysis.tracks,
        "object_selection": object_sel,
        "target_selection": target_sel,
        "candidates": analysis.candidates,
        **action,
        "object": object_name,
        "preposition": preposition,
        "target": target,
        "command": command,
    }


def name_analyses(analyses: list[ClipAnalysis], namer) -> None:
    """Fill ``answer``/``name``/``name_set`` of every selection with a crop, in one batched namer call."""
    if namer is None:
        return
    keys = [(a, key) for a in analyses for key in a.crops]
    answers = namer.name_crops([a.crops[key] for a, key in keys]) if keys else []
    for (analysis, key), answer in zip(keys, answers, strict=True):
        normal = normalize(answer)
        names = {"answer": answer, "name": normal.name, "name_set": normal.set}
        if key in ("object", "target") and analysis.selections.get(key) is not None:
            analysis.selections[key].update(names)
        elif key.startswith("c"):
            position = int(key[1:])
            analysis.candidates[position].update(names)
            selection_key = {0: "object", 1: "target"}.get(position)
            if selection_key and analysis.selections.get(selection_key) is not None:
                analysis.selections[selection_key].update(names)


# ---- the run ---------------------------------------------------------------------------------------
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def _load_actions(spec: str, ws: Workspace, run: str) -> dict[str, dict]:
    """Action top-k per clip from ``--action``: a ``v2c test-action`` Parquet, or a TSM checkpoint, which is
    first run over every labelled-or-not split of the workspace into ``predictions/RUN.actions.parquet``
    (resumable, like ``v2c test-action WS``)."""
    path = Path(spec)
    if path.suffix in CHECKPOINT_SUFFIXES:
        from v2c_data.action.test import run_action_test  # torch: only when a checkpoint is given

        present = set(ws.load_clips()["split"].to_pylist()) - {"excluded"}
        path = RunPaths.of(ws, run).actions
        splits = tuple(s for s in (*schema.EXPORT_SPLITS, "unlabelled") if s in present)
        run_action_test(spec, ws.root, out=path, splits=splits, workers=min(4, os.cpu_count() or 1))
    if path.suffix == ".parquet":
        table = read_parquet(path, schema.ACTION_PREDICTIONS)
        return {
            row["clip_id"]: {k: row[k] for k in ("action", "action_score", "action_topk")} for row in table.to_pylist()
        }
    raise PredictError(
        f"--action {spec}: expected a TSM checkpoint ({', '.join(CHECKPOINT_SUFFIXES)}, `v2c train`) or the action "
        f"predictions Parquet written by `v2c test-action` (schema ACTION_PREDICTIONS)"
    )


def _tasks(ws: Workspace, clips: pa.Table, done: set[str], run: str) -> Iterator[tuple[ClipTask, ClipContext]]:
    for row in clips.select(["clip_id", "video_path", "primitive", "preposition"]).to_pylist():
        if row["clip_id"] in done:
            continue
        video = ws.resolve_video(row)
        video = str(video) if video is not None else None
        media = ws.clip_media_dir(row["clip_id"])
        task = ClipTask(row["clip_id"], video, str(ws.media_dir), f"{media.relative_to(ws.media_dir)}/crops/{run}")
        yield task, ClipContext(row["primitive"], row["preposition"])


def _executor(settings: PredictSettings):
    from v2c_data.run import Executor

    return Executor(settings.executor, settings.jobs, settings.ray_address)


def _analyses(tasks: list[ClipTask], settings: PredictSettings, stats) -> Iterable[ClipAnalysis]:
    """Stage 1 of every task on the run's executor, then the namer (a model stage) on the analyses."""
    from v2c_data.run import ModelStage, map_items

    executor = _executor(settings)
    named = settings.namer is not None and settings.namer != "none"
    models = [ModelStage("name", NameStage, (settings.namer,), settings.batch_size)] if named else []
    items = [(task, settings) for task in tasks]
    for index, result in map_items(analyse_clip, items, executor, timeout_s=settings.timeout_s, models=models,
                                   stage="analyse", stats=stats):  # fmt: skip
        yield _failed_analysis(tasks[index], result) if isinstance(result, BaseException) else result


def predict(
    workspace: str | Path,
    settings: PredictSettings = PredictSettings(),
    clip_ids: list[str] | None = None,
    progress: bool = True,
) -> dict:
    """Run the pipeline over the workspace's clips (or ``clip_ids``); return a report dict.

    Clips already in the run are skipped. Raises :class:`PredictError` when the run exists with other
    settings or is being written by another process.
    """
    ws = Workspace.open(workspace)
    paths = RunPaths.of(ws, settings.run)
    if settings.namer == "learned":  # the closed loop's newest namer (v2c learn), by its file
        from dataclasses import replace

        from v2c_data.learn import learned_namer_path

        settings = replace(settings, namer=f"learned:{learned_namer_path(ws)}")
    if _executor(settings).kind == "ray":  # a wrong --executor / --ray-address is refused before anything is written
        from v2c_data.run import connect_ray

        connect_ray(settings.ray_address)
    with run_lock(paths, "v2c predict"):
        return _predict_locked(ws, paths, settings, clip_ids, progress)


def _run_settings(settings: PredictSettings) -> dict:
    detector = load_detector(settings.detector)
    from v2c_data import __version__

    return {
        **settings.identity(),
        "detector_settings": detector.settings(),
        "prompt": None if settings.namer is None or settings.namer.startswith(("clip:", "learned:")) else _prompt(),
        "v2c_version": __version__,
        "schema_version": schema.SCHEMA_VERSION,
    }


def _prompt() -> str:
    from v2c_data.pipeline.vlm import PROMPT

    return PROMPT


def _predict_locked(ws, paths: RunPaths, settings: PredictSettings, clip_ids, progress: bool) -> dict:
    run_settings = _run_settings(settings)
    try:
        start_run(paths, run_settings, settings.identity())
    except RunSettingsError as err:
        raise PredictError(str(err)) from err
    actions = _load_actions(settings.action, ws, settings.run) if settings.action else None
    named = settings.namer is not None and settings.namer != "none"
    clips = ws.load_clips()
    if clip_ids is not None:
        unknown = sorted(set(clip_ids) - set(clips["clip_id"].to_pylist()))
        if unknown:
            raise WorkspaceError(f"{ws.clips_path}: no clips {unknown[:5]}")
        clips = clips.filter(pa.compute.is_in(clips["clip_id"], value_set=pa.array(clip_ids)))
    done = set(load_predictions(ws, settings.run)["clip_id"].to_pylist())
    pending = list(_tasks(ws, clips, done, settings.run))
    contexts = {task.clip_id: context for task, context in pending}
    part_number = len(paths.part_files())
    batch: list[ClipAnalysis] = []
    from v2c_data.run import RunStats, progress_bar, stage_counts

    stats = RunStats()

    def flush() -> None:
        nonlocal part_number
        if not batch:
            return
        started = time.perf_counter()
        rows = [compose_row(a, contexts[a.clip_id], actions, settings.run, named) for a in batch]
        write_part(paths, rows, part_number)
        stats.add("write", items=len(rows), failed=sum(r["status"] == "failed" for r in rows),
                  seconds=time.perf_counter() - started)  # fmt: skip
        part_number += 1
        batch.clear()

    with progress_bar(progress) as bar:
        job = bar.add_task(f"predict {settings.run}", total=len(pending), counts="")
        for analysis in _analyses([task for task, _ in pending], settings, stats):
            batch.append(analysis)
            if len(batch) >= settings.flush_every:
                flush()
            bar.update(job, advance=1, counts=stage_counts(stats))
        flush()
    table = finish_run(paths, run_settings, stats.run_keys())
    statuses = table["status"].to_pylist()
    reasons = [r for r in table["reason"].to_pylist() if r]
    return {
        "run": settings.run,
        "path": str(paths.table),
        "clips": table.num_rows,
        "new": len(pending),
        "skipped": len(done),
        "statuses": {s: statuses.count(s) for s in schema.PREDICTION_STATUSES if s in statuses},
        "reasons": {r: reasons.count(r) for r in sorted(set(reasons))},
    }
