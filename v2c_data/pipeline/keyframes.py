"""Keyframe extraction, the method's rule: grayscale frame differences, a threshold, the top M.

For (downsampled) frames ``f_1 .. f_m`` the motion saliency of frame ``i`` is the mean absolute change
of its grayscale image against the previous frame::

    Delta_i = 1 / (H W) * sum_{u,v} | gray(f_i)(u, v) - gray(f_{i-1})(u, v) |      (Delta_0 = 0)

and the keyframes are the ``M`` frames with the largest ``Delta_i`` among those with ``Delta_i > tau``,
returned in time order. Frames caught in fast motion are blurred and frames of static periods add
nothing new, so the frames of strongest *change* tend to show the interaction.

When no frame passes ``tau`` (a static clip, or a very low-contrast one), :func:`select_keyframes`
falls back to the single highest-scoring frame (frame 0 for a one-frame clip), so every readable clip has
at least one keyframe; :func:`keyframes_of` reports whether that happened (``fallback``).

>>> gray = np.zeros((5, 4, 4), np.uint8)
>>> gray[3:] = 200                      # the scene changes at frame 3
>>> motion_scores(gray).tolist()
[0.0, 0.0, 0.0, 200.0, 0.0]
>>> select_keyframes(motion_scores(gray), tau=1.0, top_m=2).tolist()
[3]
>>> select_keyframes(np.zeros(4), tau=1.0, top_m=2).tolist()   # nothing passes tau: best frame
[0]
"""

from __future__ import annotations

import heapq
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from v2c_data.errors import V2CError
from v2c_data.video_files import DEFAULT_MEDIA_HEIGHT

if TYPE_CHECKING:
    from v2c_data import video

WORKER_IMPORTS = ("v2c_data.video",)
"""What a worker of this module's scans imports at its first file (PyAV, OpenCV): a forkserver imports it once
(``v2c_data.run.preload_worker_modules``)."""

# pyarrow, rich, run and workspace are imported in fill_keyframes: the worker processes that scan videos
# (scan_video here, ingest's scan_recording) import only this module, numpy, OpenCV and PyAV. OpenCV and
# v2c_data.video (PyAV) are imported in the functions that use them, so a process that only needs the
# constants (the main process of `v2c predict`, whose workers decode) imports neither.

DEFAULT_TAU = 0.75
"""Threshold on ``Delta_i`` (mean absolute grey change, 0-255), used by ingest, ``v2c keyframes`` and
``v2c predict`` alike. A hand moving a small object on a still table changes few pixels: the sample's
clips peak at 1-2.3, static ones stay under 0.7 (compression flicker). Raising it keeps only frames of
strong change (fewer keyframes, more often the single-frame fallback on calm clips); lowering it lets
near-static frames compete for the top M."""

KEYFRAME_FPS = 12.0
"""The one sampling of keyframe scoring: ingest, ``v2c keyframes`` and ``v2c predict`` all score the first
frame of each 1/12 s slot (every frame of a 12 fps SSv2 video; 12 of a phone's 30 per second), so the review
page's marks (ingest's or ``v2c keyframes``') are the frames ``v2c predict`` cropped from."""

WORKING_SHORT_SIDE = 240
"""Short side in px of the analysis frames (keyframe scoring, and in ``v2c predict`` detection and tracking):
frames are scaled down in the decoder's converter, never up. SSv2's videos are 240 px high already. Raising
it (``v2c predict --working-size``, 240-360 is sensible) gives detectors more pixels for more decode time and
memory; keyframe scores change a little with it, so marks and predictions agree at the default."""

DEFAULT_TOP_M = 8
"""How many keyframes at most. Raising it gives the detector more views (slower, more redundant views of
one moment); lowering it keeps only the peaks of motion (faster, but one bad frame weighs more)."""


def frame_motion(previous_gray: np.ndarray, gray: np.ndarray) -> float:
    """``Delta`` of ``gray`` against ``previous_gray``: mean absolute grey-level change (float)."""
    if previous_gray.shape != gray.shape:
        raise ValueError(f"frame shapes differ: {previous_gray.shape} vs {gray.shape}")
    import cv2

    return cv2.norm(previous_gray, gray, cv2.NORM_L1) / gray.size  # sum |a - b| / (H W), in one pass


def to_gray(frame_bgr: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Grayscale (H, W) uint8 of one BGR (H, W, 3) frame, written into ``out`` when given; a gray frame is
    returned as is."""
    import cv2

    if frame_bgr.ndim == 2:
        return frame_bgr
    return cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY, dst=out)


def motion_scores(gray: np.ndarray) -> np.ndarray:
    """``Delta_i`` of every frame of ``gray`` (T, H, W) uint8, as float64 (T,); ``Delta_0 = 0``."""
    gray = np.asarray(gray)
    if gray.ndim != 3 or gray.dtype != np.uint8:
        raise ValueError(f"gray frames must be (T, H, W) uint8, got shape {gray.shape} dtype {gray.dtype}")
    scores = np.zeros(len(gray), dtype=np.float64)
    for i in range(1, len(gray)):
        scores[i] = frame_motion(gray[i - 1], gray[i])
    return scores


class KeyframeError(V2CError, ValueError):
    """Keyframe settings out of range."""


def _check_params(tau: float, top_m: int) -> None:
    if top_m < 1:
        raise KeyframeError(f"top_m (--top-m) must be >= 1, got {top_m}")
    if not np.isfinite(tau):
        raise KeyframeError(f"tau (--tau) must be a finite number, got {tau}")


def select_keyframes(scores: np.ndarray, tau: float = DEFAULT_TAU, top_m: int = DEFAULT_TOP_M) -> np.ndarray:
    """Indices (int64, time order) of the ``top_m`` highest ``scores`` among those ``> tau``.

    Ties go to the earlier frame. If no score passes ``tau`` the single best frame is returned (the
    earliest of equals; frame 0 when all are 0); an empty ``scores`` gives an empty array.
    """
    _check_params(tau, top_m)
    scores = np.asarray(scores, dtype=np.float64)
    if scores.size == 0:
        return np.zeros(0, dtype=np.int64)
    ranked = np.argsort(-scores, kind="stable")
    passing = ranked[scores[ranked] > tau][:top_m]
    chosen = passing if passing.size else ranked[:1]
    return np.sort(chosen).astype(np.int64)


@dataclass(frozen=True)
class Keyframes:
    """Selected keyframes: ``indices`` (time order) into the frames scored, all ``scores``, ``fallback``.

    ``fallback`` is True when no frame passed ``tau`` and the best frame was taken instead.
    """

    indices: np.ndarray
    scores: np.ndarray
    fallback: bool


def keyframes_of(
    frames_bgr: np.ndarray | list[np.ndarray], tau: float = DEFAULT_TAU, top_m: int = DEFAULT_TOP_M
) -> Keyframes:
    """Score BGR (or gray) frames and select keyframes; indices refer to positions in ``frames_bgr``.

    >>> frames = np.zeros((6, 8, 8, 3), np.uint8); frames[4:] = 255
    >>> kf = keyframes_of(frames, tau=1.0, top_m=3)
    >>> kf.indices.tolist(), kf.fallback
    ([4], False)
    """
    if len(frames_bgr) == 0:
        return Keyframes(indices=np.zeros(0, np.int64), scores=np.zeros(0), fallback=False)
    scores = motion_scores(np.stack([to_gray(np.asarray(frame)) for frame in frames_bgr]))
    indices = select_keyframes(scores, tau, top_m)
    return Keyframes(indices=indices, scores=scores, fallback=not (scores[indices] > tau).any())


@dataclass
class StreamingSelector:
    """Keyframe selection over a stream of frames in bounded memory (keeps at most ``top_m`` frames).

    Feed frames in time order with :meth:`add`; :meth:`result` gives the same indices as
    :func:`select_keyframes` over all scores, plus the kept payloads (e.g. the frames to save as JPEG).
    ``index`` is the caller's frame number (it may skip frames, e.g. when sampling to a lower fps).

    >>> sel = StreamingSelector(tau=1.0, top_m=2)
    >>> for i, level in enumerate([0, 0, 50, 50, 90]):
    ...     _ = sel.add(i, np.full((2, 2), level, np.uint8), payload=f"frame{i}")
    >>> sel.result()
    ([2, 4], ['frame2', 'frame4'], False)
    """

    tau: float = DEFAULT_TAU
    top_m: int = DEFAULT_TOP_M
    _heap: list = field(default_factory=list)  # (score, -position, index, payload): min-heap of the best
    _previous: np.ndarray | None = None
    _position: int = 0
    scores: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        _check_params(self.tau, self.top_m)

    def add(self, index: int, gray: np.ndarray, payload: object = None) -> float:
        """Score frame ``index`` (gray (H, W) uint8) against the previous one; return its ``Delta``."""
        score = 0.0 if self._previous is None else frame_motion(self._previous, gray)
        self._previous = gray
        self.scores.append(score)
        item = (score, -self._position, index, payload)
        self._position += 1
        if len(self._heap) < self.top_m:
            heapq.heappush(self._heap, item)
        elif item[:2] > self._heap[0][:2]:
            heapq.heapreplace(self._heap, item)
        return score

    def result(self) -> tuple[list[int], list[object], bool]:
        """``(indices, payloads, fallback)`` in time order; see :func:`select_keyframes`."""
        if not self._heap:
            return [], [], False
        best = sorted(self._heap, key=lambda item: (-item[0], -item[1]))
        chosen = [item for item in best if item[0] > self.tau]
        fallback = not chosen
        chosen = sorted(chosen or best[:1], key=lambda item: -item[1])
        return [item[2] for item in chosen], [item[3] for item in chosen], fallback


# ---- one pass over a video file: probe, (hash), keyframes --------------------------------------------
KEYFRAME_DIR = "keyframes"
THUMBNAIL_NAME = "thumbnail.jpg"


@dataclass(frozen=True)
class VideoScan:
    """What one pass over a video produced; file names are relative to the ``out_dir`` it was given.

    ``keyframes`` are indices into the *original* video's decoded frames (scored on the frames sampled
    at ``sample_fps``); ``media_fps`` is the frame rate of the playable copy (None if none was written:
    :func:`scan_video` writes none, ingest's scan does).
    """

    info: video.VideoInfo
    keyframes: list[int]
    keyframe_files: list[str]
    fallback: bool
    sha256: str | None = None
    media_file: str | None = None
    media_fps: float | None = None
    thumbnail_file: str | None = None


def _write_keyframes(selector: StreamingSelector, out: Path, rotation: int = 0) -> tuple[np.ndarray, list, bool,
                                                                                      list[str]]:  # fmt: skip
    """The selector's keyframes written as ``out/keyframes/NNNNNN.jpg`` (stale ones removed): indices, frames,
    fallback and the file names relative to ``out``. ``rotation``: the kept frames' turn to upright (frames
    scored as stored, :func:`v2c_data.video.frame_bgr_stored`); the frames returned are upright."""
    from v2c_data import video

    indices, frames, fallback = selector.result()
    frames = [video.upright(frame, rotation) for frame in frames]
    keyframe_dir = out / KEYFRAME_DIR
    for stale in keyframe_dir.glob("*.jpg") if keyframe_dir.is_dir() else ():
        stale.unlink()
    names = [f"{KEYFRAME_DIR}/{index:06d}.jpg" for index in indices]
    for name, frame in zip(names, frames, strict=True):
        video.write_jpeg(out / name, frame)
    return indices, frames, fallback, names


def scan_video(
    path: str,
    out_dir: str,
    sample_fps: float = KEYFRAME_FPS,
    tau: float = DEFAULT_TAU,
    top_m: int = DEFAULT_TOP_M,
    hash_file: bool = False,
    short_side: int | None = WORKING_SHORT_SIDE,
) -> VideoScan:
    """Decode ``path`` once: count frames, score motion on the frames sampled at ``sample_fps`` (grayscale, at
    ``short_side`` px, as ``v2c predict``), keep the top-M as JPEGs under ``out_dir/keyframes/`` (and the sha256
    with ``hash_file``).

    Raises :class:`~v2c_data.video.VideoError` (with a ``reason``) for files that cannot be used.
    """
    from v2c_data import video

    out = Path(out_dir)
    selector = StreamingSelector(tau=tau, top_m=top_m)
    with video.VideoReader(path) as reader:
        for index, frame in reader.frames(sample_fps=sample_fps, short_side=short_side):
            selector.add(index, to_gray(frame), payload=frame)
        info = reader.info()
    indices, frames, fallback, names = _write_keyframes(selector, out)
    return VideoScan(
        info=info,
        keyframes=indices,
        keyframe_files=names,
        fallback=fallback,
        sha256=video.sha256_file(path) if hash_file else None,
    )


def scan_recording(
    path: str | Path, out_dir: str | Path, sample_fps: float = 12.0, height: int | None = DEFAULT_MEDIA_HEIGHT,
    tau: float = DEFAULT_TAU, top_m: int = DEFAULT_TOP_M, threads: bool = True,
) -> VideoScan:  # fmt: skip
    """Ingest's one pass over a recording: count its frames, score keyframes by the one rule of ingest,
    ``v2c keyframes`` and ``v2c predict`` (:data:`KEYFRAME_FPS`, gray at :data:`WORKING_SHORT_SIDE` px), keep
    the top-M as JPEGs of those frames under ``out_dir/keyframes/``, and write the playable copy (kept,
    remuxed while decoding, or transcoded at ``sample_fps`` with ``height`` px on the upright short side; see
    :mod:`v2c_data.ingest`) and a thumbnail. ``threads``: FFmpeg's decoder threads (for a worker alone on the
    machine, :meth:`v2c_data.run.Executor.alone`; the same frames either way).

    Raises :class:`~v2c_data.video.VideoError` (with a ``reason``) for files that cannot be used; nothing
    half-written is left behind then.
    """
    from v2c_data import video

    out = Path(out_dir)
    selector = StreamingSelector(tau=tau, top_m=top_m)
    with video.VideoReader(path, threads=threads) as reader:
        policy = video.playable_policy(reader)
        media_file = f"video.{video.media_format(reader, policy)}"
        media_fps = min(float(sample_fps), reader.fps) if policy == "transcode" else reader.fps
        media_slots = video.SlotSampler(media_fps) if policy == "transcode" else None
        key_slots = video.SlotSampler(min(KEYFRAME_FPS, reader.fps))
        remuxer = video.Remuxer(out / media_file, reader.stream, video.media_format(reader, policy)) if (
            policy == "remux") else None  # fmt: skip
        writer = media_wh = work_wh = None
        try:
            for index, time_s, frame in reader.decoded(on_packet=remuxer.add if remuxer else None):
                slot = media_slots.take(time_s) if media_slots else None
                if key_slots.take(time_s) is None and slot is None:
                    continue  # decoded, never converted
                if work_wh is None:
                    upright_wh = reader.upright_size()
                    work_wh = video.short_side_size(*upright_wh, WORKING_SHORT_SIDE)
                    media_wh = video.media_size(*upright_wh, height)
                stored = None  # scored as stored: a frame's score is a sum over its pixels, the same turned
                if key_slots.last_taken:
                    stored = video.frame_bgr_stored(frame, reader.rotation, work_wh)
                    selector.add(index, to_gray(stored), payload=stored)
                if slot is not None:
                    same = stored is not None and media_wh == work_wh
                    picture = (video.upright(stored, reader.rotation) if same else
                               video.frame_bgr_sized(frame, reader.rotation, media_wh))  # fmt: skip
                    if writer is None:
                        writer = video.H264Writer(out / media_file, media_fps, media_wh)
                    writer.write(picture, slot)
            info = reader.info()
            for output in (remuxer, writer):
                if output is not None:
                    output.close()
        except BaseException:
            for output in (remuxer, writer):
                if output is not None:
                    output.abort()
            raise
    if policy == "keep":
        video.link_or_copy(path, out / media_file)
    for stale in out.glob("video.*"):
        if stale.name != media_file:
            stale.unlink()
    indices, frames, fallback, names = _write_keyframes(selector, out, reader.rotation)
    video.write_jpeg(out / THUMBNAIL_NAME, frames[len(frames) // 2])
    return VideoScan(info=info, keyframes=indices, keyframe_files=names, fallback=fallback, media_file=media_file,
                     media_fps=media_fps, thumbnail_file=THUMBNAIL_NAME)  # fmt: skip


def scan_new_recording(path: str, out_dir: str, sha256: str, fps: float, height: int | None, tau: float,
                       top_m: int, threads: bool = True) -> VideoScan:  # fmt: skip
    """Ingest's worker task: :func:`scan_recording` of a new file whose hash is known already."""
    scan = scan_recording(path, out_dir, sample_fps=fps, height=height, tau=tau, top_m=top_m, threads=threads)
    return type(scan)(**{**scan.__dict__, "sha256": sha256})


# ---- `v2c keyframes`: fill keyframes for every clip with a readable video -------------------------
PROBE_COLUMNS = ("num_frames", "fps", "width", "height", "duration_s", "codec", "rotation")


FLUSH_EVERY = 200  # clips; clips.parquet is rewritten this often, so an interrupted run loses little


def fill_keyframes(
    workspace: str | Path,
    tau: float = DEFAULT_TAU,
    top_m: int = DEFAULT_TOP_M,
    jobs: int | None = None,
    force: bool = False,
    sample_fps: float = KEYFRAME_FPS,
    timeout_s: float | None = 300.0,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> dict:
    """Compute keyframes (indices + JPEGs under ``WS/media/<source>/<id>/keyframes/``) for every clip whose
    ``video_path`` exists, SSv2 and self alike; probe columns and ``sha256`` are filled where null.

    Resumable: clips that already have keyframes are skipped unless ``force``. The videos are scanned on
    ``executor`` (:mod:`v2c_data.run`: ``local`` processes or ``ray``). Returns the report, also written to
    ``WS/reports/keyframes.json``.
    """
    import pyarrow.compute as pc
    from rich.progress import Progress

    from v2c_data.run import Executor, map_items
    from v2c_data.workspace import Workspace

    _check_params(tau, top_m)
    ws = Workspace.open(workspace)
    with ws.lock("keyframes"):
        clips = ws.load_clips()
        has_video = pc.invert(pc.is_null(clips["video_path"]))
        rows = clips.filter(has_video).to_pylist()
        counts, failures, tasks, todo = Counter(), [], [], []
        for row in rows:
            if row["keyframes"] and not force:
                counts["skipped"] += 1
                continue
            path = ws.resolve_video(row)
            if not path.is_file():
                counts["missing"] += 1
                continue
            out_dir = ws.clip_media_dir(row["clip_id"])
            tasks.append((str(path), str(out_dir), sample_fps, tau, top_m, row["sha256"] is None))
            todo.append(row)
        done: list[dict] = []
        with Progress(disable=not progress, transient=True) as bar:
            task_id = bar.add_task("keyframes", total=len(tasks))
            run_on = Executor(executor, jobs, ray_address)
            for index, result in map_items(scan_video, tasks, run_on, timeout_s=timeout_s):
                row = todo[index]
                bar.advance(task_id)
                if isinstance(result, BaseException):
                    reason = getattr(result, "reason", "decode_error")
                    counts["failed"] += 1
                    failures.append({"clip_id": row["clip_id"], "reason": reason, "detail": str(result)})
                    continue
                prefix = ws.clip_media_dir(row["clip_id"]).relative_to(ws.media_dir).as_posix()
                info = result.info.to_dict()
                row = {
                    **row,
                    **{c: info[c] if row[c] is None else row[c] for c in PROBE_COLUMNS},
                    "sha256": row["sha256"] or result.sha256,
                    "keyframes": result.keyframes,
                    "keyframe_paths": [f"{prefix}/{name}" for name in result.keyframe_files],
                }
                done.append(row)
                counts["done"] += 1
                counts["fallback"] += result.fallback
                if len(done) % FLUSH_EVERY == 0:
                    ws.update_clips(done[-FLUSH_EVERY:], "keyframes")
        if len(done) % FLUSH_EVERY:
            ws.update_clips(done[-(len(done) % FLUSH_EVERY) :], "keyframes")
        report = {
            "clips_with_video": len(rows),
            "done": counts["done"],
            "skipped": counts["skipped"],
            "missing": counts["missing"],
            "failed": counts["failed"],
            "fallback": counts["fallback"],
            "tau": tau,
            "top_m": top_m,
            "failures": failures,
        }
        ws.write_report("keyframes", report)
    return report
