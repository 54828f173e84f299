"""What v2c knows of a video file without decoding it: which file names are videos, the file's hash, what
probing found (:class:`VideoInfo`) and what a browser plays (:func:`playable_policy`).

A module of its own (re-exported by :mod:`v2c_data.video`) so that a process that only lists and hashes
files and reads the workers' results, such as the main process of ``v2c ingest``, imports neither PyAV nor
OpenCV (~0.3 s of CPU beside the workers).

>>> ".mov" in VIDEO_SUFFIXES
True
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".mov", ".m4v", ".webm", ".mkv", ".avi")
"""File name endings (lower case) of the files ``v2c ingest`` treats as recordings."""
DEFAULT_MEDIA_HEIGHT = 240  # px, like SSv2's videos: the short side of ingest's transcoded copies
PLAYABLE_CODECS: tuple[str, ...] = ("h264", "vp8", "vp9", "av1")
"""Codecs every current browser decodes (Chromium, Firefox, Safari 17+ for AV1); HEVC is not among them
(Chromium on Linux has no HEVC decoder)."""
PLAYABLE_PIXEL_FORMATS: tuple[str, ...] = ("yuv420p", "yuvj420p")
"""8-bit 4:2:0; browsers refuse or mis-show 10-bit and 4:2:2/4:4:4 H.264, so those are transcoded."""
MP4_FORMAT, WEBM_FORMAT = "mp4", "webm"


@dataclass(frozen=True)
class VideoInfo:
    """What probing one video found: frames counted by decoding, fps as a float, upright size.

    ``rotation`` (0/90/180/270, clockwise) is the container's display rotation, already applied to the
    frames and to ``width``/``height``; ``declared_frames`` is the container's own (untrusted) count, 0 if
    unknown. ``codec`` is FFmpeg's codec name (``h264``, ``hevc``, ``vp9``, ...), ``container_format``
    the demuxer's (``mov,mp4,m4a,3gp,3g2,mj2``, ``matroska,webm``, ``avi``), ``pixel_format`` the coded
    one, ``num_streams`` the streams of all kinds (audio, data, ...) in the file, ``moov_first`` whether
    an MP4's index precedes its data.
    """

    path: str
    num_frames: int
    fps: float
    width: int
    height: int
    duration_s: float
    codec: str
    rotation: int
    declared_frames: int = 0
    container_format: str = ""
    pixel_format: str = ""
    num_streams: int = 1
    moov_first: bool = False

    def to_dict(self) -> dict:
        return asdict(self)


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of the file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def playable_policy(info: VideoInfo) -> str:
    """``keep`` (already a clean playable file: one video stream, MP4 with its index at the front, or
    WebM), ``remux`` (a playable codec in another container, with other streams, or the MP4 index at the
    end) or ``transcode`` (a codec or pixel format browsers do not play). Known from the container alone,
    so a :class:`~v2c_data.video.VideoReader` that has not decoded yet can be asked (it has the same fields)."""
    if info.codec not in PLAYABLE_CODECS or info.pixel_format not in PLAYABLE_PIXEL_FORMATS:
        return "transcode"
    mp4 = info.container_format.startswith("mov,mp4")
    clean_mp4 = mp4 and info.moov_first and info.codec in ("h264", "av1")
    clean_webm = info.container_format == "matroska,webm" and info.codec in ("vp8", "vp9", "av1") and not (
        str(info.path).lower().endswith((".mkv", ".mka")))
    return "keep" if info.num_streams == 1 and (clean_mp4 or clean_webm) else "remux"


def media_format(info: VideoInfo, policy: str) -> str:
    """``mp4`` or ``webm``: the container of the playable copy (H.264 and transcodes in MP4, VP8/VP9 in
    WebM, AV1 where it came from); ``info`` may be a :class:`~v2c_data.video.VideoReader` too."""
    if policy == "transcode" or info.codec == "h264":
        return MP4_FORMAT
    if info.codec == "av1":
        return MP4_FORMAT if info.container_format.startswith("mov,mp4") else WEBM_FORMAT
    return WEBM_FORMAT
