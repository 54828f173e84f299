"""Ingest analysis (probe + sha256 + keyframes, no transcoding) against a plain OpenCV decode of the same files.

Target (issue 5): analysis <= 1.3x the plain decode. Two generated sets, measured side by side in this run:
``phone`` (640x360 mp4v at 30 fps, scored at 12 fps) and ``ssv2`` (320x240 VP9 WebM at 12 fps, every frame
scored). Each timing is the best of ``--repeats`` interleaved runs, in this process, one file at a time.
The full ingest work (with the default VP8 copy and thumbnail) is printed too, for information.

    .venv/bin/python benchmarks/bench_ingest.py [--clips 8] [--frames 120] [--repeats 3]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from v2c_data.pipeline.keyframes import scan_video
from v2c_data.video import write_video


def make_clip(num_frames: int, height: int, width: int, seed: int) -> np.ndarray:
    """A textured static scene with a block moving through the middle of the clip (compresses like video)."""
    rng = np.random.default_rng(seed)
    background = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (0, 0), 3)
    frames = np.repeat(background[None], num_frames, axis=0)
    for i in range(num_frames):
        x = int((width - 80) * min(max((i - num_frames / 3) / (num_frames / 3), 0), 1))
        frames[i, height // 3 : height // 3 + 60, x : x + 80] = (40, 200, 240)
    return frames


def plain_decode(paths: list[Path]) -> int:
    """The baseline: read every frame with OpenCV, nothing else."""
    total = 0
    for path in paths:
        capture = cv2.VideoCapture(str(path))
        while capture.read()[0]:
            total += 1
        capture.release()
    return total


def analyse(paths: list[Path], out: Path, transcode: bool = False) -> int:
    total = 0
    for i, path in enumerate(paths):
        scan = scan_video(str(path), str(out / str(i)), sample_fps=12, height=240, transcode=transcode,
                          hash_file=True, fourcc="VP80")  # fmt: skip
        total += scan.info.num_frames
    return total


def best_of(repeats: int, fn, *args) -> tuple[float, int]:
    times, result = [], 0
    for _ in range(repeats):
        started = time.perf_counter()
        result = fn(*args)
        times.append(time.perf_counter() - started)
    return min(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cv2.setNumThreads(1)  # as in the ingest workers (v2c_data.video._serve); applies to both sides
    sets = {"phone": (360, 640, 30.0, "mp4v", "mp4"), "ssv2": (240, 320, 12.0, "VP90", "webm")}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        print(f"{args.clips} clips x {args.frames} frames per set, best of {args.repeats}")
        print(f"{'set':6} {'decode s':>9} {'analysis s':>11} {'ratio':>6} {'+transcode s':>13} {'ratio':>6}")
        for name, (height, width, fps, fourcc, suffix) in sets.items():
            paths = [
                write_video(root / name / f"{i}.{suffix}", make_clip(args.frames, height, width, i), fps, fourcc)
                for i in range(args.clips)
            ]
            plain_decode(paths)  # warm the page cache and the codec libraries
            decode_s = analysis_s = full_s = float("inf")
            for _ in range(args.repeats):  # interleaved, so load changes hit both alike
                decode_s = min(decode_s, best_of(1, plain_decode, paths)[0])
                t, frames = best_of(1, analyse, paths, root / "out" / name)
                analysis_s = min(analysis_s, t)
                full_s = min(full_s, best_of(1, analyse, paths, root / "full" / name, True)[0])
            assert frames == args.clips * args.frames, frames
            print(f"{name:6} {decode_s:9.3f} {analysis_s:11.3f} {analysis_s / decode_s:6.2f} "
                  f"{full_s:13.3f} {full_s / decode_s:6.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
