"""What v2c knows of a video file without decoding it: which file names are videos, and the file's hash.

A module of its own (re-exported by :mod:`v2c_data.video`) so that a process that only lists and hashes
files, such as the main process of ``v2c ingest`` before its workers decode, imports neither PyAV nor
OpenCV.

>>> ".mov" in VIDEO_SUFFIXES
True
"""

from __future__ import annotations

import hashlib
from pathlib import Path

VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".mov", ".m4v", ".webm", ".mkv", ".avi")
"""File name endings (lower case) of the files ``v2c ingest`` treats as recordings."""
DEFAULT_MEDIA_HEIGHT = 240  # px, like SSv2's videos: the short side of ingest's transcoded copies


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of the file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()
