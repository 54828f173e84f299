"""Whole ingest (probe + sha256 + keyframes + playable copy) against a plain PyAV decode of the same files.

Targets (issue 13): <= 1.5x the plain decode on H.264 phone-like files (the copy is a remux) and <= 4x on
HEVC ones (the copy is transcoded to 240 px H.264). Two generated sets of ``--clips`` files, the same
frames in both: ``h264`` (libx264 MP4, 30 fps, ``--width`` x ``--height`` stored with a 90-degree display
matrix, an AAC track, index at the end, as phones write them) and ``hevc`` (the same in libx265). Per set,
in this run, interleaved, best of ``--repeats``:

- plain decode: PyAV decodes every frame (threaded, as the ingest does), nothing else - the baseline;
- whole ingest, warm: :func:`v2c_data.ingest.ingest_recorded` into a fresh workspace, in this process
  (``timeout_s=None``: no worker process, whose start is a fixed cost per run, not per file), after one
  untimed warm-up run (imports are a cost per process, not per file);
- whole ingest, fresh: ``v2c ingest FOLDER --workspace WS`` as a user runs it (a new process, default
  ``--jobs``, worker processes under the timeout), against the same in-process decode and against a plain
  decode in a new process (``python -c``: interpreter start and ``import av`` included);
- the fresh runs load v2c's bytecode, compiled first as ``pip install`` compiles it (an editable checkout under
  ``PYTHONDONTWRITEBYTECODE=1`` has none, and every new process would compile v2c's modules from source:
  ``--no-bytecode`` measures that);
- old OpenCV path: what ingest did before (OpenCV decode, keyframes, a 12 fps / 240 px VP8 WebM with
  OpenCV, thumbnail, sha256), for comparison;
- plain OpenCV decode, for information.

    .venv/bin/python benchmarks/bench_ingest.py [--clips 4] [--frames 90] [--width 1920 --height 1080] [--sets h264]
        [--no-bytecode]
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser, prepare_bytecode  # noqa: E402

from v2c_data import video  # noqa: E402
from v2c_data.ingest import ingest_recorded  # noqa: E402
from v2c_data.pipeline.keyframes import StreamingSelector, to_gray  # noqa: E402

TARGETS = {"h264": "<= 1.5x", "hevc": "<= 4x"}


def make_clip(num_frames: int, height: int, width: int, seed: int) -> np.ndarray:
    """A textured static scene with a block moving through the middle of the clip (compresses like video)."""
    rng = np.random.default_rng(seed)
    background = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (0, 0), 3)
    frames = np.repeat(background[None], num_frames, axis=0)
    block_h, block_w = max(height // 6, 4), max(width // 8, 4)
    for i in range(num_frames):
        x = int((width - block_w) * min(max((i - num_frames / 3) / (num_frames / 3), 0), 1))
        frames[i, height // 3 : height // 3 + block_h, x : x + block_w] = (40, 200, 240)
    return frames


def plain_pyav_decode(paths: list[Path]) -> int:
    """The baseline: PyAV decodes every frame of every file (threaded), nothing else."""
    total = 0
    for path in paths:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            total += sum(1 for _ in container.decode(stream))
    return total


def plain_opencv_decode(paths: list[Path]) -> int:
    total = 0
    for path in paths:
        capture = cv2.VideoCapture(str(path))
        while capture.grab():
            total += 1
        capture.release()
    return total


def whole_ingest(folder: Path, workspace: Path) -> int:
    shutil.rmtree(workspace, ignore_errors=True)
    report = ingest_recorded(folder, workspace, progress=False, timeout_s=None)
    return report["ingested"]


def old_opencv_path(paths: list[Path], out: Path, sample_fps: float = 12.0, height: int = 240) -> int:
    """The ingest analysis before PyAV: OpenCV decode, keyframes at 12 fps, a VP8 WebM copy, thumbnail, hash."""
    done = 0
    for i, path in enumerate(paths):
        target = out / str(i)
        capture = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
        capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
        fps = capture.get(cv2.CAP_PROP_FPS)
        step, next_slot, index = fps / sample_fps, 0.0, 0
        selector, writer = StreamingSelector(), None
        while capture.grab():
            index += 1
            if index - 1 + 1e-6 < next_slot:
                continue
            ok, frame = capture.retrieve()
            next_slot += step
            small = video.resize_to_height(frame, height)
            if writer is None:
                writer = video.WebmWriter(target / "video.webm", min(sample_fps, fps), small.shape[1::-1], "VP80")
            writer.write(small)
            selector.add(index - 1, to_gray(frame), payload=frame)
        capture.release()
        writer.close()
        indices, frames, _ = selector.result()
        for k, frame in zip(indices, frames, strict=True):
            video.write_jpeg(target / "keyframes" / f"{k:06d}.jpg", frame)
        video.write_jpeg(target / "thumbnail.jpg", video.resize_to_height(frames[len(frames) // 2], height))
        video.sha256_file(path)
        done += 1
    return done


def fresh_ingest(folder: Path, workspace: Path) -> int:
    """``v2c ingest`` in a new process, as a user runs it."""
    shutil.rmtree(workspace, ignore_errors=True)
    v2c = str(Path(sys.executable).with_name("v2c"))
    subprocess.run([v2c, "ingest", str(folder), "--workspace", str(workspace)], check=True, capture_output=True)
    return json.loads((workspace / "reports" / "ingest.json").read_text(encoding="utf-8"))["ingested"]


FRESH_DECODE = """
import sys, av
for path in sys.argv[1:]:
    with av.open(path) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for _ in container.decode(stream):
            pass
"""


def fresh_decode(paths: list[Path]) -> None:
    """The plain PyAV decode in a new process (interpreter start and ``import av`` included)."""
    subprocess.run([sys.executable, "-c", FRESH_DECODE, *map(str, paths)], check=True)


def timed(fn, *args) -> tuple[float, object]:
    started = time.perf_counter()
    result = fn(*args)
    return time.perf_counter() - started, result


def main() -> None:
    parser = make_parser(__doc__, fresh_commands=True)
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--width", type=int, default=1920, help="stored width (the phone's landscape sensor)")
    parser.add_argument("--height", type=int, default=1080)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sets", default="h264,hevc", help="comma-separated: h264, hevc")
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.frames, args.width, args.height, args.repeats = 2, 12, 320, 180, 1
    report = Report("ingest", args)
    fresh_note = "; " + prepare_bytecode(args)
    cv2.setNumThreads(1)  # as in the ingest workers (v2c_data.video._serve)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name, codec in (("h264", "libx264"), ("hevc", "libx265")):
            if name not in args.sets.split(","):
                continue
            folder = root / name
            paths = [
                video.encode_video(folder / f"IMG_{i:04d}.MP4", make_clip(args.frames, args.height, args.width, i),
                                   30, codec, rotation=90, audio=True, options={"preset": "veryfast"})
                for i in range(args.clips)
            ]  # fmt: skip
            assert plain_pyav_decode(paths) == args.clips * args.frames  # also warms the page cache
            whole_ingest(folder, root / "ws" / name)  # one-time costs of the process (imports), not per file
            old_opencv_path(paths, root / "old" / name)
            best = {key: float("inf") for key in ("pyav", "ingest", "old", "opencv", "fresh", "fresh decode")}
            for _ in range(args.repeats):  # interleaved, so load changes hit all alike
                best["pyav"] = min(best["pyav"], timed(plain_pyav_decode, paths)[0])
                seconds, ingested = timed(whole_ingest, folder, root / "ws" / name)
                assert ingested == args.clips, ingested
                best["ingest"] = min(best["ingest"], seconds)
                seconds, ingested = timed(fresh_ingest, folder, root / "ws-fresh" / name)
                assert ingested == args.clips, ingested
                best["fresh"] = min(best["fresh"], seconds)
                best["fresh decode"] = min(best["fresh decode"], timed(fresh_decode, paths)[0])
                best["old"] = min(best["old"], timed(old_opencv_path, paths, root / "old" / name)[0])
                best["opencv"] = min(best["opencv"], timed(plain_opencv_decode, paths)[0])
            copy = "remux" if name == "h264" else "transcode to 240 px"
            size = f"{args.clips} x {args.frames} frames {args.width}x{args.height}"
            report.add(f"{name}: whole ingest, warm ({copy})", best["ingest"], baseline=best["pyav"],
                       baseline_name="plain PyAV decode", target=TARGETS[name], note=size)  # fmt: skip
            report.add(f"{name}: fresh `v2c ingest` ({copy})", best["fresh"], baseline=best["pyav"],
                       baseline_name="plain PyAV decode", target=TARGETS[name], note=size + fresh_note)  # fmt: skip
            report.add(f"{name}: fresh `v2c ingest` vs a fresh decode", best["fresh"], baseline=best["fresh decode"],
                       baseline_name="decode in a new process", target=TARGETS[name],
                       note=size + fresh_note)  # fmt: skip
            report.add(f"{name}: old OpenCV path (VP8 copy)", best["old"], baseline=best["pyav"],
                       baseline_name="plain PyAV decode", note=size)  # fmt: skip
            report.add(f"{name}: plain OpenCV decode", best["opencv"], baseline=best["pyav"],
                       baseline_name="plain PyAV decode", note=size)  # fmt: skip
    report.finish()


if __name__ == "__main__":
    main()
