"""Probing, decoding and writing video with OpenCV.

Frame counts come from decoding, never from the container (OpenCV's frame-count property is unreliable
on webm).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

WEBM_FOURCC = "VP90"  # VP9 in WebM: what SSv2 ships and every browser plays


def write_video(path: str | Path, frames: np.ndarray | list[np.ndarray], fps: float, fourcc: str = WEBM_FOURCC) -> Path:
    """Write BGR uint8 ``frames`` (T, H, W, 3) to ``path`` with ``fourcc``; raise OSError if OpenCV cannot."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (width, height))
    if not writer.isOpened():
        raise OSError(f"{path}: OpenCV cannot write {fourcc} video here")
    try:
        for frame in frames:
            writer.write(np.ascontiguousarray(frame))
    finally:
        writer.release()
    return path


def read_frames(path: str | Path, max_frames: int | None = None) -> np.ndarray:
    """Decode ``path`` into a (T, H, W, 3) BGR uint8 array; raise OSError naming the file if unreadable."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise OSError(f"{path}: OpenCV cannot open this file as a video")
    frames = []
    try:
        while max_frames is None or len(frames) < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            frames.append(frame)
    finally:
        capture.release()
    if not frames:
        raise OSError(f"{path}: no frames could be decoded")
    return np.stack(frames)
