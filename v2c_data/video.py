"""Probing, decoding and writing video with OpenCV, and running per-file decode work under a timeout.

Frame counts come from decoding, never from the container (OpenCV's frame-count property is unreliable
on webm); the container's claim is kept only to spot truncated files. Rotation metadata (phones write a
display matrix instead of rotating pixels) is applied on decode, so every frame this module yields is
upright and :class:`VideoInfo` reports the upright width and height.

>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "grey.webm"
>>> _ = write_video(path, np.full((6, 32, 48, 3), 128, np.uint8), fps=12)
>>> info = probe(path)
>>> info.num_frames, info.fps, (info.width, info.height), info.codec, info.rotation
(6, 12.0, (48, 32), 'VP90', 0)
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from v2c_data.errors import V2CError

# Bad files are recorded with their reason; FFmpeg's own chatter about them ("moov atom not found") only
# clutters the progress bar. Set these variables yourself to see it.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")
import cv2  # noqa: E402 - after the log settings above

WEBM_FOURCC = "VP90"  # VP9 in WebM: what SSv2 ships and every browser plays
MEDIA_CODECS = {"vp8": "VP80", "vp9": "VP90"}
"""Codecs of the playable copies, both WebM that every browser plays. OpenCV's libvpx encodes VP8 about 9x
faster than VP9 here (320x240: 0.4 s vs 3.7 s per 120 frames), for files about 1.7x larger."""
VIDEO_SUFFIXES: tuple[str, ...] = (".mp4", ".mov", ".m4v", ".webm", ".mkv", ".avi")
TRUNCATED_RATIO = 0.75
"""A file that decodes to fewer than this share of the frames its container declares is ``truncated``.
Raising it flags files that lost only a few frames (and variable-frame-rate phone videos whose nominal
count overshoots); lowering it accepts more damaged files as they are."""

_MAGIC = {  # container signatures: a file with one of these that OpenCV cannot open is corrupt, not text
    "mp4/mov": lambda head: head[4:8] in (b"ftyp", b"moov", b"mdat", b"free", b"wide", b"skip"),
    "matroska/webm": lambda head: head[:4] == b"\x1a\x45\xdf\xa3",
    "avi": lambda head: head[:4] == b"RIFF" and head[8:12] == b"AVI ",
}


class VideoError(V2CError, OSError):
    """A video that cannot be used; ``reason`` is machine-readable (``corrupt``, ``truncated``, ...)."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):
        return type(self), (str(self), self.reason)


class VideoTimeout(VideoError):
    """Decoding a file took longer than the per-file timeout; the worker doing it was killed."""

    def __init__(self, message: str, reason: str = "timeout"):
        super().__init__(message, reason)


@dataclass(frozen=True)
class VideoInfo:
    """What probing one video found: frames counted by decoding, fps as a float, upright size.

    ``rotation`` (0/90/180/270) is the container's display rotation, already applied to the frames and to
    ``width``/``height``; ``declared_frames`` is the container's own (untrusted) count, 0 if unknown.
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

    def to_dict(self) -> dict:
        return asdict(self)


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Hex sha256 of the file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_bytes):
            digest.update(chunk)
    return digest.hexdigest()


def container_of(path: str | Path) -> str | None:
    """The container family recognised from the first bytes (``mp4/mov``, ``matroska/webm``, ``avi``)."""
    with open(path, "rb") as fh:
        head = fh.read(16)
    return next((name for name, matches in _MAGIC.items() if matches(head)), None)


def _mp4_truncated(path: Path) -> bool:
    """True if a top-level MP4/MOV box claims to run past the end of the file."""
    size, offset = path.stat().st_size, 0
    with open(path, "rb") as fh:
        while offset + 8 <= size:
            fh.seek(offset)
            header = fh.read(16)
            box_size = int.from_bytes(header[:4], "big")
            if box_size == 1 and len(header) >= 16:
                box_size = int.from_bytes(header[8:16], "big")
            if box_size == 0:  # runs to the end of the file
                return False
            if box_size < 8 or offset + box_size > size:
                return True
            offset += box_size
    return False


def _fourcc_text(value: float) -> str:
    code = int(value)
    text = "".join(chr((code >> 8 * i) & 0xFF) for i in range(4))
    return text if text.isprintable() and code > 0 else ""


class VideoReader:
    """Streams the upright BGR frames of one video, counting every frame it decodes.

    Not a frame cache: frames are decoded once, in order. Use as a context manager.

    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> path = write_video(folder / "v.webm", np.zeros((24, 16, 16, 3), np.uint8), fps=24)
    >>> with VideoReader(path) as reader:
    ...     kept = [index for index, _ in reader.frames(sample_fps=12)]
    ...     info = reader.info()
    >>> kept[:4], info.num_frames
    ([0, 2, 4, 6], 24)
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.num_decoded = 0
        self._shape: tuple[int, int] | None = None
        if not self.path.is_file():
            raise VideoError(f"{self.path}: not a regular file", "not_a_regular_file")
        if self.path.stat().st_size == 0:
            raise VideoError(f"{self.path}: empty file (0 bytes)", "empty")
        container = container_of(self.path)  # raises OSError (unreadable) before OpenCV hides it
        self._capture = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not self._capture.isOpened():
            if container is None:
                raise VideoError(f"{self.path}: not a video (no known container signature)", "not_a_video")
            if container == "mp4/mov" and _mp4_truncated(self.path):
                message = f"{self.path}: truncated {container} file (a box runs past its end)"
                raise VideoError(message, "truncated")
            raise VideoError(f"{self.path}: {container} file that OpenCV/FFmpeg cannot open", "corrupt")
        self._capture.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)
        self.fps = float(self._capture.get(cv2.CAP_PROP_FPS))
        if not (np.isfinite(self.fps) and 0 < self.fps <= 1000):
            self.close()
            raise VideoError(f"{self.path}: no usable frame rate (container says {self.fps})", "corrupt")
        self.codec = _fourcc_text(self._capture.get(cv2.CAP_PROP_FOURCC))
        self.rotation = int(round(self._capture.get(cv2.CAP_PROP_ORIENTATION_META))) % 360
        self.declared_frames = max(0, int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT)))

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._capture.release()

    def frames(self, sample_fps: float | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame_index, frame)``; with ``sample_fps`` below the video's, only one frame per
        output slot (the others are decoded but not converted, which is cheaper)."""
        step = self.fps / sample_fps if sample_fps and sample_fps < self.fps else 1.0
        next_slot = 0.0
        while self._capture.grab():
            index = self.num_decoded
            self.num_decoded += 1
            if index + 1e-6 < next_slot:
                continue
            ok, frame = self._capture.retrieve()
            if not ok:
                raise VideoError(f"{self.path}: frame {index} decoded but could not be converted", "corrupt")
            self._shape = frame.shape[:2]
            next_slot += step
            yield index, frame

    def count_rest(self) -> int:
        """Decode (without converting) the frames not read yet; return the total decoded."""
        if self._shape is None:
            next(self.frames(), None)
        while self._capture.grab():
            self.num_decoded += 1
        return self.num_decoded

    def info(self) -> VideoInfo:
        """The :class:`VideoInfo` of the frames decoded so far (call after reading to the end).

        Raises :class:`VideoError` ``zero_frames`` if nothing decoded, ``truncated`` if far fewer frames
        decoded than the container declares (see :data:`TRUNCATED_RATIO`).
        """
        if self.num_decoded == 0 or self._shape is None:
            raise VideoError(f"{self.path}: opens as video but no frame decodes", "zero_frames")
        if self.declared_frames and self.num_decoded < TRUNCATED_RATIO * self.declared_frames:
            raise VideoError(
                f"{self.path}: truncated or corrupt, decoded {self.num_decoded} of the "
                f"{self.declared_frames} frames the container declares",
                "truncated",
            )
        height, width = self._shape
        return VideoInfo(
            path=str(self.path),
            num_frames=self.num_decoded,
            fps=self.fps,
            width=int(width),
            height=int(height),
            duration_s=self.num_decoded / self.fps,
            codec=self.codec,
            rotation=self.rotation,
            declared_frames=self.declared_frames,
        )


def _probe_here(path: str | Path) -> VideoInfo:
    with VideoReader(path) as reader:
        reader.count_rest()
        return reader.info()


def probe(path: str | Path, timeout_s: float | None = None) -> VideoInfo:
    """Decode every frame of ``path`` and describe it; raise :class:`VideoError` naming the file and reason.

    With ``timeout_s`` the decode runs in a worker process that is killed after that many seconds
    (raising :class:`VideoTimeout`), so a file that hangs the decoder cannot hang the caller.
    """
    if timeout_s is None:
        return _probe_here(path)
    from v2c_data.run import map_guarded

    [(_, result)] = list(map_guarded(_probe_here, [(str(path),)], jobs=1, timeout_s=timeout_s))
    if isinstance(result, BaseException):
        raise result
    return result


def output_size(width: int, height: int, target_height: int) -> tuple[int, int]:
    """``(width, height)`` scaled to ``target_height`` keeping the aspect ratio, width rounded to even.

    >>> output_size(1920, 1080, 240), output_size(1080, 1920, 240)
    ((426, 240), (136, 240))
    """
    new_width = max(2, int(round(width * target_height / height / 2)) * 2)
    return new_width, int(target_height)


def resize_to_height(frame: np.ndarray, target_height: int) -> np.ndarray:
    """``frame`` resized to ``target_height`` (aspect kept, even width); area filter when shrinking."""
    height, width = frame.shape[:2]
    size = output_size(width, height, target_height)
    if size == (width, height):
        return frame
    interpolation = cv2.INTER_AREA if target_height < height else cv2.INTER_LINEAR
    return cv2.resize(frame, size, interpolation=interpolation)


def _open_writer(path: Path, fourcc: str, fps: float, size_wh: tuple[int, int]) -> cv2.VideoWriter:
    """``cv2.VideoWriter`` without its notice that WebM has no codec tags (printed straight to fd 2 by
    OpenCV's FFmpeg backend at every open, before it falls back to the right codec). Callers check
    ``isOpened()`` and raise their own error naming the file."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            return cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size_wh)
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class WebmWriter:
    """Writes a browser-playable VP9 WebM atomically: frames go to a hidden temp file renamed on close.

    Frames must already have the size given; :meth:`abort` drops the temp file.
    """

    def __init__(self, path: str | Path, fps: float, size_wh: tuple[int, int], fourcc: str = WEBM_FOURCC):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp{self.path.suffix}")
        self._writer = _open_writer(self._tmp, fourcc, fps, size_wh)
        if not self._writer.isOpened():
            raise OSError(f"{self.path}: OpenCV cannot write {fourcc} video here")
        self.num_frames = 0

    def write(self, frame: np.ndarray) -> None:
        self._writer.write(np.ascontiguousarray(frame))
        self.num_frames += 1

    def close(self) -> Path:
        self._writer.release()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.release()
        self._tmp.unlink(missing_ok=True)


def write_jpeg(path: str | Path, frame: np.ndarray, quality: int = 90) -> Path:
    """Write ``frame`` (BGR) as JPEG atomically; raise OSError naming the file if encoding fails."""
    path = Path(path)
    ok, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the JPEG")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, path)
    return path


def write_video(
    path: str | Path, frames: np.ndarray | list[np.ndarray], fps: float, fourcc: str = WEBM_FOURCC
) -> Path:
    """Write BGR uint8 ``frames`` (T, H, W, 3) to ``path`` with ``fourcc``; raise OSError if OpenCV cannot."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    writer = _open_writer(path, fourcc, fps, (width, height))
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
