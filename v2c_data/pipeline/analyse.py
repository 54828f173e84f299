"""Stage 1 of ``v2c predict``, one clip in a worker process: decode, keyframes, detect, track, select, crops.

This module is what a worker imports (the function it runs and the classes it unpickles: :class:`ClipTask`,
:class:`PredictSettings`, :class:`ClipAnalysis`), so it imports only numpy, OpenCV, PyAV and the pipeline's
light modules (no pyarrow, no label grammar, no rich): a fresh worker, or the forkserver that forks the
workers, pays little more than those three. OpenCV and PyAV (:mod:`v2c_data.video`) are imported where a
clip is decoded (:data:`WORKER_IMPORTS`, which the forkserver imports once), not at load: the main process
needs this module's classes only. The run around it (stage 2, the tables) is
:mod:`v2c_data.pipeline.predict`, which re-exports these names.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from v2c_data.errors import V2CError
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
from v2c_data.pipeline.select import SelectionParams, select, with_blur
from v2c_data.pipeline.track import DEFAULT_MAX_GAP, DEFAULT_MIN_IOU, DEFAULT_STITCH_GAP, track
from v2c_data.pipeline.tracks import Tracks

WORKER_IMPORTS = ("v2c_data.video",)
"""What a worker imports at its first clip (PyAV, OpenCV): a forkserver imports it once
(``v2c_data.run.preload_worker_modules``); the main process of ``v2c predict`` does not."""


@dataclass(frozen=True)
class PredictSettings:
    """What a run does; stored with its predictions. The :data:`SPEED_KNOBS` only change speed."""

    run: str = "default"
    detector: str = "auto"  # hands+oid on self-recorded clips, motion on the others (pipeline.detect)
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
    decode_threads: bool = True  # FFmpeg's threads: for a worker alone on the machine; busy workers decode on one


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
    ``originals`` are the decoded (PyAV) source frames of the keyframes, by source frame number, when the
    analysis frames are scaled: crops are cut from them without decoding the video again. ``gray`` (T, H, W) are
    the analysis frames in grayscale as keyframe scoring saw them (None when keyframes are not scored): the
    crops' sharpness B(o) is measured on them (the same pixels as converting each crop). ``downscaled`` are the
    analysis frames area-downscaled to the detector's working size while decoding (None unless it has one).
    """

    frames: FrameList
    source_index: np.ndarray
    num_frames: int
    width: int
    height: int
    scale: tuple[float, float]
    keyframes: np.ndarray
    rotation: int = 0
    originals: dict = field(default_factory=dict)
    gray: np.ndarray | None = None
    downscaled: np.ndarray | None = None

    def positions(self, source_frames) -> np.ndarray:
        """Analysis positions of source frame numbers (each must be an analysis frame)."""
        return np.searchsorted(self.source_index, np.asarray(source_frames, dtype=np.int64))

    @property
    def scaled(self) -> bool:
        return self.scale != (1.0, 1.0)


class FrameList(list):
    """The analysis frames, one upright (H, W, 3) BGR array each as the decoder's converter made them (not
    copied into one (T, H, W, 3) array: ~1 ms of a 30-frame 426x240 clip); ``np.asarray`` stacks them, and
    ``shape``, ``ndim`` and ``dtype`` are the stacked array's."""

    ndim = 4

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self), *self[0].shape) if self else (0,)

    @property
    def dtype(self):
        return self[0].dtype if self else np.dtype(np.uint8)

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        stacked = np.stack(self) if self else np.empty((0, 0, 0, 3), np.uint8)
        return stacked if dtype is None else stacked.astype(dtype, copy=False)


def _decode(path: str, settings: PredictSettings, threads: bool = True, detection_size=None) -> Decoded:
    """One streaming pass over ``path``: every frame decoded, the sampled ones converted once, small, and
    scored for keyframes on the way; of the full-size frames only the keyframe candidates' are held (at most
    ``top_m``, as decoded: 3 MB each at 1080p), when the analysis frames are smaller than the source.

    ``detection_size(height, width)`` (a detector's: ``MotionDetector.detection_size``), when given, is the
    (width, height) the detector works at for analysis frames of that size, or None: the analysis frames
    are area-downscaled to it on the way, cache-hot (:attr:`Decoded.downscaled`).

    The converter's own arrays are held (:class:`FrameList`, no copy into one array)."""
    import cv2

    from v2c_data.video import SlotSampler, VideoReader, frame_bgr_sized, upright_short_size

    selector = StreamingSelector(tau=settings.tau, top_m=settings.top_m)
    indices = []
    frames = FrameList()  # the analysis frames, each the converter's own array (no copy)
    grays = None  # (capacity, H, W): their gray pictures, for keyframe scoring and the crops' sharpness
    small = None  # (capacity, h, w, 3): the analysis frames at the detector's size, when it asked
    scaled = None  # known at the first frame: whether the analysis frames are smaller than the source
    with VideoReader(path, threads=threads) as reader:
        slots = SlotSampler(min(KEYFRAME_FPS, reader.fps))
        for index, time_s, raw in reader.decoded():
            if slots.take(time_s) is None:
                continue
            position = len(indices)
            if scaled is None:
                width, height = upright_short_size(raw, reader.rotation, settings.working_size)
                capacity = _capacity(reader, width * height * 3)
                grays = np.empty((capacity, height, width), np.uint8) if settings.keyframes else None
                small_wh = detection_size(height, width) if detection_size is not None else None
                small = np.empty((capacity, small_wh[1], small_wh[0], 3), np.uint8) if small_wh else None
                scaled = (width, height) != (raw.width, raw.height)[:: 1 if reader.rotation in (0, 180) else -1]
            elif position == capacity:
                capacity *= 2
                grays = np.concatenate([grays, np.empty_like(grays)]) if grays is not None else None
                small = np.concatenate([small, np.empty_like(small)]) if small is not None else None
            frame = frame_bgr_sized(raw, reader.rotation, (width, height))  # the first's size
            frames.append(frame)
            if small is not None:
                cv2.resize(frame, small_wh, dst=small[position], interpolation=cv2.INTER_AREA)
            if settings.keyframes:
                selector.add(index, to_gray(frame, out=grays[position]), payload=raw if scaled else None)
            indices.append(index)
        size = reader.upright_size()
        num_frames = reader.num_decoded
        rotation = reader.rotation
    if not indices:
        raise OSError(f"{path}: no frames could be decoded")
    width, height = size
    scale = (width / frames[0].shape[1], height / frames[0].shape[0])
    source_index = np.asarray(indices, np.int64)
    originals = {}
    if settings.keyframes:
        chosen, payloads, _ = selector.result()
        keyframes = np.asarray(chosen, np.int64)
        originals = {int(i): raw for i, raw in zip(chosen, payloads, strict=True) if raw is not None}
    else:
        keyframes = source_index[_uniform(len(source_index), settings.top_m)]
    return Decoded(frames, source_index, int(num_frames), int(width), int(height), scale, keyframes, rotation,
                   originals, grays[: len(indices)] if grays is not None else None,
                   small[: len(indices)] if small is not None else None)  # fmt: skip


INITIAL_FRAMES_BYTES = 64 << 20
"""The most the analysis frames' gray and small arrays start with, counted at the analysis frames' size (they
double when a clip has more frames)."""


def _capacity(reader, frame_bytes: int) -> int:
    """Analysis frames to make room for first: the frames the container declares, at :data:`KEYFRAME_FPS`,
    at most :data:`INITIAL_FRAMES_BYTES` (a damaged header may declare hours); the array grows when needed."""
    ratio = min(1.0, KEYFRAME_FPS / reader.fps) if reader.fps else 1.0
    wanted = max(16, int(reader.declared_frames * ratio) + 2)
    return max(1, min(wanted, INITIAL_FRAMES_BYTES // max(1, frame_bytes)))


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
    the source's size, else the source frames at full resolution: the keyframes' as held from the decode
    (:attr:`Decoded.originals`), any other (a track with no keyframe box) decoded once more, up to the last."""
    if decoded is None or not positions:
        return {}
    if not decoded.scaled:
        return {p: decoded.frames[p] for p in positions}
    from v2c_data.video import VideoReader, frame_bgr_short

    wanted = {int(decoded.source_index[p]): p for p in positions}
    found = {p: frame_bgr_short(decoded.originals[i], decoded.rotation, None) for i, p in wanted.items()
             if i in decoded.originals}  # fmt: skip
    rest = set(wanted) - set(decoded.originals)
    if rest:
        with VideoReader(task.video_path) as reader:
            for index, frame in reader.frames(only=rest):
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
    if hasattr(detector, "for_clip"):  # auto: the clip's own detector, so that only its needs shape the decode
        detector = detector.for_clip(task.clip_id)
    decoded = frames = None
    if task.video_path is None or not Path(task.video_path).is_file():
        result.reason = "no_video"
        result.detail.append(f"no video file ({task.video_path or 'video_path is null'})")
        if detector.needs_frames:
            return result
    else:
        try:
            decoded = _decode(task.video_path, settings, task.decode_threads,
                              getattr(detector, "detection_size", None))  # fmt: skip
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
            if decoded is not None and decoded.downscaled is not None:
                hint["downscaled"] = decoded.downscaled
            boxes = detector.detect(frames, detect_at, task.clip_id, **hint)
    except V2CError as err:
        result.reason = result.reason or "detector_error"
        result.detail.append(f"detector {settings.detector}: {err}")
        return result
    if frames is not None:  # a detector's padded, carried or interpolated boxes end at the frame's edges
        boxes = boxes.clipped(frames.shape[2], frames.shape[1])
    tracks = track(boxes, settings.min_iou, settings.max_gap, settings.stitch_gap, frames)
    if frames is not None:
        tracks = with_blur(tracks, decoded.gray if decoded.gray is not None else frames, objects_only=True)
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
