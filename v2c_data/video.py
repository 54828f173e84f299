"""Probing, decoding, remuxing and transcoding video with PyAV (FFmpeg); OpenCV for image operations.

Frame counts come from decoding, never from the container alone; the container's claim is kept only to
spot truncated files. Rotation (phones store landscape pixels and a display matrix) is read from the
decoded frames' display matrix and applied on decode, so every frame :class:`VideoReader` yields is
upright and :class:`VideoInfo` reports the upright width and height.

What a browser plays (:func:`playable_policy`): H.264, VP8, VP9 and AV1 in 8-bit 4:2:0, in MP4 or WebM.
Such a file is kept as it is (one video stream, MP4 index at the front or WebM) or remuxed without
re-encoding (video stream only, MP4 with ``movflags=faststart``); anything else (HEVC, MPEG-4 Part 2,
MJPEG, 10-bit, ...) is transcoded to H.264 by :class:`H264Writer` (libx264, CRF :data:`TRANSCODE_CRF`,
preset :data:`TRANSCODE_PRESET`, yuv420p).

>>> import tempfile, pathlib
>>> path = pathlib.Path(tempfile.mkdtemp()) / "grey.mp4"
>>> _ = encode_video(path, np.full((6, 32, 48, 3), 128, np.uint8), fps=12)
>>> info = probe(path)
>>> info.num_frames, info.fps, (info.width, info.height), info.codec, info.rotation
(6, 12.0, (48, 32), 'h264', 0)
>>> playable_policy(info)   # H.264, but the MP4 index is at the end: copied to a new MP4, not re-encoded
'remux'
"""

from __future__ import annotations

import os
import shutil
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import numpy.ma  # noqa: F401 - np.unique imports it at its first call (~10-15 ms): in the forkserver, once

from v2c_data._opencv import cv2  # OpenCV with v2c's log settings (FFmpeg chatter about bad files off)
from v2c_data.errors import V2CError
from v2c_data.run import TaskTimeout
from v2c_data.video_files import (  # noqa: F401 - re-exported: what needs no PyAV lives there (ingest's main process)
    DEFAULT_MEDIA_HEIGHT,
    MP4_FORMAT,
    PLAYABLE_CODECS,
    PLAYABLE_PIXEL_FORMATS,
    VIDEO_SUFFIXES,
    WEBM_FORMAT,
    VideoInfo,
    media_format,
    playable_policy,
    sha256_file,
)

WEBM_FOURCC = "VP90"  # OpenCV's VP9 in WebM (used by :class:`WebmWriter` and :func:`write_video`)
TRUNCATED_RATIO = 0.75
"""A file that decodes to fewer than this share of the frames its container declares is ``truncated``.
Raising it flags files that lost only a few frames (and variable-frame-rate phone videos whose nominal
count overshoots); lowering it accepts more damaged files as they are."""

TRANSCODE_CRF = 23
"""libx264 constant rate factor of transcoded copies: 23 is x264's default, visually clean at 240 px
(about 150-300 kbit/s at 12 fps). Lower is better quality and larger files (18 is near transparent);
higher is smaller and blockier."""
TRANSCODE_PRESET = "veryfast"
"""libx264 speed preset: ``veryfast`` encodes 240 px at several hundred frames/s per core with files
about 10-20 % larger than ``medium``; slower presets only shrink the file."""

av.logging.set_level(av.logging.PANIC)  # the reasons are recorded; FFmpeg's log would only interleave

_MAGIC = {  # container signatures: a file with one of these that FFmpeg cannot open is corrupt, not text
    "mp4/mov": lambda head: head[4:8] in (b"ftyp", b"moov", b"mdat", b"free", b"wide", b"skip"),
    "matroska/webm": lambda head: head[:4] == b"\x1a\x45\xdf\xa3",
    "avi": lambda head: head[:4] == b"RIFF" and head[8:12] == b"AVI ",
}
_CODEC_NAMES = {"libdav1d": "av1", "libaom-av1": "av1", "libvpx": "vp8", "libvpx-vp9": "vp9"}
_ROTATE = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


class VideoError(V2CError, OSError):
    """A video that cannot be used; ``reason`` is machine-readable (``corrupt``, ``truncated``, ...)."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):
        return type(self), (str(self), self.reason)


class VideoTimeout(VideoError, TaskTimeout):
    """Decoding a file took longer than the per-file timeout; the worker doing it was killed (a
    :class:`~v2c_data.run.TaskTimeout` about a video: ``except TaskTimeout`` catches both)."""

    def __init__(self, message: str, reason: str = "timeout"):
        super().__init__(message, reason)


def container_of(path: str | Path) -> str | None:
    """The container family recognised from the first bytes (``mp4/mov``, ``matroska/webm``, ``avi``)."""
    with open(path, "rb") as fh:
        head = fh.read(16)
    return next((name for name, matches in _MAGIC.items() if matches(head)), None)


def _mp4_boxes(path: Path) -> tuple[list[bytes], bool]:
    """The top-level MP4/MOV box types in file order, and True if one claims to run past the file's end."""
    size, offset, kinds = path.stat().st_size, 0, []
    with open(path, "rb") as fh:
        while offset + 8 <= size:
            fh.seek(offset)
            header = fh.read(16)
            box_size = int.from_bytes(header[:4], "big")
            kinds.append(header[4:8])
            if box_size == 1 and len(header) >= 16:
                box_size = int.from_bytes(header[8:16], "big")
            if box_size == 0:  # runs to the end of the file
                return kinds, False
            if box_size < 8 or offset + box_size > size:
                return kinds, True
            offset += box_size
    return kinds, False


def _moov_first(path: Path) -> bool:
    """True for an MP4/MOV whose index (``moov``) comes before its media data, so playback starts at once."""
    kinds, _ = _mp4_boxes(path)
    return b"moov" in kinds and (b"mdat" not in kinds or kinds.index(b"moov") < kinds.index(b"mdat"))


def codec_name(stream) -> str:
    """FFmpeg's name of a stream's codec, the same whichever decoder library is used (``av1``, ``vp9``)."""
    name = stream.codec_context.name
    return _CODEC_NAMES.get(name, name)


def upright(image: np.ndarray, rotation: int, out: np.ndarray | None = None) -> np.ndarray:
    """``image`` turned ``rotation`` degrees clockwise (0, 90, 180, 270), as the display matrix asks; written
    into ``out`` (an array of the upright shape) when given."""
    if rotation in _ROTATE:
        return cv2.rotate(image, _ROTATE[rotation]) if out is None else cv2.rotate(image, _ROTATE[rotation], dst=out)
    if out is None:
        return image
    np.copyto(out, image)
    return out


_LUMA_FIRST = ("yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21")


def frame_gray(frame: av.VideoFrame) -> np.ndarray:
    """The frame's full-range grayscale (H, W) uint8 as stored (not rotated): for 8-bit YUV the luma plane,
    read in place and stretched from TV range (16-235) when needed; other formats through swscale."""
    if frame.format.name not in _LUMA_FIRST:
        return frame.to_ndarray(format="gray")
    plane = frame.planes[0]
    luma = np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[: frame.height, : frame.width]
    if frame.format.name.startswith("yuvj") or frame.color_range == 2:  # already full range (JPEG)
        return luma
    return cv2.convertScaleAbs(luma, alpha=255 / 219, beta=-16 * 255 / 219)


def frame_bgr(frame: av.VideoFrame, rotation: int, height: int | None = None) -> np.ndarray:
    """The frame as upright BGR, resized to ``height`` px high first (None: as stored; area filter)."""
    if height is None:
        return upright(frame.to_ndarray(format="bgr24"), rotation)
    upright_wh = (frame.width, frame.height) if rotation in (0, 180) else (frame.height, frame.width)
    width, height = output_size(*upright_wh, height)
    stored = (width, height) if rotation in (0, 180) else (height, width)
    small = frame.reformat(width=stored[0], height=stored[1], format="bgr24", interpolation="AREA")
    return upright(small.to_ndarray(), rotation)


def short_side_size(width: int, height: int, short_side: int | None) -> tuple[int, int]:
    """``(width, height)`` scaled so the shorter side is ``short_side`` px (aspect kept, the other side
    rounded to even); never enlarged, and unchanged for ``None``.

    >>> short_side_size(1080, 1920, 240), short_side_size(1920, 1080, 240), short_side_size(426, 240, 360)
    ((240, 426), (426, 240), (426, 240))
    """
    if short_side is None or min(width, height) <= short_side:
        return int(width), int(height)
    scale = short_side / min(width, height)
    if width <= height:
        return int(short_side), max(2, int(round(height * scale / 2)) * 2)
    return max(2, int(round(width * scale / 2)) * 2), int(short_side)


def media_size(width: int, height: int, short_side: int | None) -> tuple[int, int]:
    """``(width, height)`` of a transcoded copy of an upright ``width`` x ``height`` video: the short side
    ``short_side`` px (None: the source's), the other scaled with it, both even (H.264 in 4:2:0).

    >>> media_size(1080, 1920, 240), media_size(1920, 1080, 240), media_size(1081, 1919, None)
    ((240, 426), (426, 240), (1080, 1918))
    """
    if short_side is None:
        return max(2, width // 2 * 2), max(2, height // 2 * 2)
    short = max(2, short_side // 2 * 2)
    long_side = max(2, int(round(max(width, height) * short / min(width, height) / 2)) * 2)
    return (short, long_side) if width <= height else (long_side, short)


_CONVERTERS = threading.local()


def _reformat(frame: av.VideoFrame, **options) -> av.VideoFrame:
    """``frame.reformat(**options)`` with this thread's one converter, whose swscale context is kept from one
    frame to the next of the same size and format (``VideoFrame.reformat`` builds a new one per frame: ~40% of
    the conversion of a 426x240 frame), on this thread only: PyAV's default (``threads=0``) lets swscale
    split every frame over the machine's cores, which costs about twice the CPU for a 426x240 frame (and no
    wall time saved even at 1080p here); the workers keep every core busy anyway. Same pixels."""
    converter = getattr(_CONVERTERS, "converter", None)
    if converter is None:
        converter = _CONVERTERS.converter = av.video.reformatter.VideoReformatter()
    return converter.reformat(frame, threads=1, **options)


def frame_bgr_sized(
    frame: av.VideoFrame, rotation: int, size_wh: tuple[int, int], out: np.ndarray | None = None
) -> np.ndarray:
    """The frame as upright BGR of ``size_wh`` (upright width, height), scaled in the decoder's converter
    (swscale, area filter) when that is not its own size. With ``out`` (a (height, width, 3) uint8 array) the
    pixels are written there (no array of its own, no reference kept to the converted frame)."""
    return upright(frame_bgr_stored(frame, rotation, size_wh), rotation, out)


def frame_bgr_stored(frame: av.VideoFrame, rotation: int, size_wh: tuple[int, int]) -> np.ndarray:
    """:func:`frame_bgr_sized`'s picture before it is turned upright: the stored orientation, the same pixels
    (``upright(frame_bgr_stored(f, r, s), r)`` is ``frame_bgr_sized(f, r, s)``). For what does not depend on the
    orientation (a gray frame's motion score: a sum over its pixels), so only the frames kept are turned."""
    upright_wh = (frame.width, frame.height) if rotation in (0, 180) else (frame.height, frame.width)
    if tuple(size_wh) == upright_wh:
        return _reformat(frame, format="bgr24").to_ndarray()
    stored = size_wh if rotation in (0, 180) else size_wh[::-1]
    return _reformat(frame, width=stored[0], height=stored[1], format="bgr24", interpolation="AREA").to_ndarray()


def frame_bgr_short(
    frame: av.VideoFrame, rotation: int, short_side: int | None, out: np.ndarray | None = None
) -> np.ndarray:
    """The frame as upright BGR with its short side at most ``short_side`` px (:func:`short_side_size`; None:
    as stored), written into ``out`` when given (:func:`frame_bgr_sized`). The one conversion of the analysis
    frames (keyframe scoring; detection and tracking in ``v2c predict``) of ingest, ``v2c keyframes`` and
    ``v2c predict``."""
    return frame_bgr_sized(frame, rotation, upright_short_size(frame, rotation, short_side), out)


def upright_short_size(frame: av.VideoFrame, rotation: int, short_side: int | None) -> tuple[int, int]:
    """``(width, height)`` of :func:`frame_bgr_short`'s picture of ``frame``."""
    upright_wh = (frame.width, frame.height) if rotation in (0, 180) else (frame.height, frame.width)
    return short_side_size(*upright_wh, short_side)


class VideoReader:
    """Streams the frames of one video with PyAV (threaded decode), counting every frame it decodes.

    :meth:`frames` yields upright BGR arrays; :meth:`decoded` yields the raw PyAV frames with their time,
    for callers that convert only some of them (to gray, or resized). Not a frame cache: frames are
    decoded once, in order. Use as a context manager.

    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> path = encode_video(folder / "v.mp4", np.zeros((24, 16, 16, 3), np.uint8), fps=24)
    >>> with VideoReader(path) as reader:
    ...     kept = [index for index, _ in reader.frames(sample_fps=12)]
    ...     info = reader.info()
    >>> kept[:4], info.num_frames
    ([0, 2, 4, 6], 24)
    """

    def __init__(self, path: str | Path, threads: bool = True):
        self.path = Path(path)
        self.num_decoded = 0
        self.num_errors = 0
        self.rotation = 0
        self._shape: tuple[int, int] | None = None  # stored (not upright) height, width
        self._start: float | None = None
        if not self.path.is_file():
            raise VideoError(f"{self.path}: not a regular file", "not_a_regular_file")
        if self.path.stat().st_size == 0:
            raise VideoError(f"{self.path}: empty file (0 bytes)", "empty")
        container = container_of(self.path)  # raises OSError (unreadable) before FFmpeg hides it
        try:
            self._container = av.open(str(self.path), metadata_errors="ignore")
        except (av.FFmpegError, UnicodeDecodeError, ValueError) as err:
            if container is None:
                raise VideoError(f"{self.path}: not a video (no known container signature)", "not_a_video") from err
            if container == "mp4/mov" and _mp4_boxes(self.path)[1]:
                message = f"{self.path}: truncated {container} file (a box runs past its end)"
                raise VideoError(message, "truncated") from err
            raise VideoError(f"{self.path}: {container} file that FFmpeg cannot open ({err})", "corrupt") from err
        if not self._container.streams.video:
            self.close()
            raise VideoError(f"{self.path}: no video stream in this {container or 'file'}", "no_video_stream")
        self.stream = self._container.streams.video[0]
        if threads:
            self.stream.thread_type = "AUTO"
        else:  # one thread: FFmpeg's default (0, "auto") starts a pool of slice threads for every file opened
            self.stream.codec_context.thread_count = 1
        rate = self.stream.average_rate or self.stream.guessed_rate or self.stream.base_rate
        self.fps = float(rate) if rate else 0.0
        if not (np.isfinite(self.fps) and 0 < self.fps <= 1000):
            self.close()
            raise VideoError(f"{self.path}: no usable frame rate (container says {self.fps})", "corrupt")
        self.codec = codec_name(self.stream)
        self.container_format = self._container.format.name
        self.pixel_format = self.stream.codec_context.pix_fmt or ""
        self.num_streams = len(self._container.streams)
        self.moov_first = container == "mp4/mov" and _moov_first(self.path)
        declared = self.stream.frames
        if not declared and self._container.duration:
            declared = int(round(self._container.duration / av.time_base * self.fps))
        self.declared_frames = max(0, int(declared or 0))

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._container.close()

    def decoded(self, on_packet: Callable | None = None) -> Iterator[tuple[int, float, av.VideoFrame]]:
        """Yield ``(frame_index, time_s, frame)`` for every decoded frame; ``time_s`` counts from the first
        frame (the index over the fps when the file has no timestamps). ``on_packet(packet)`` sees every
        video packet after it was decoded (for remuxing). A damaged packet is counted and skipped; reading
        stops at the first demuxer error (a truncated file)."""
        packets = self._container.demux(self.stream)
        while True:
            try:
                packet = next(packets)
            except StopIteration:
                break
            except (av.FFmpegError, OSError):
                self.num_errors += 1
                break
            try:
                frames = packet.decode()
            except (av.FFmpegError, ValueError):
                self.num_errors += 1
                frames = []
            if on_packet is not None and packet.size:
                on_packet(packet)
            for frame in frames:
                index = self.num_decoded
                self.num_decoded += 1
                if self._shape is None:
                    self._shape = (frame.height, frame.width)
                    self.rotation = int(round(-frame.rotation)) % 360
                time_s = float(frame.time) if frame.time is not None else index / self.fps
                if self._start is None:
                    self._start = time_s
                yield index, time_s - self._start, frame

    def frames(
        self, sample_fps: float | None = None, short_side: int | None = None, only: set[int] | None = None
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(frame_index, frame)`` upright BGR; with ``sample_fps`` below the video's, only the first
        frame of each ``1 / sample_fps`` time slot (the others are decoded but not converted); with
        ``short_side``, scaled so the short side is at most that (:func:`frame_bgr_short`); with ``only``,
        just those frame indices, and decoding stops after the last of them."""
        slots = SlotSampler(min(sample_fps, self.fps) if sample_fps else None)
        last = max(only) if only else None
        for index, time_s, frame in self.decoded():
            if only is not None and index not in only:
                if last is None or index > last:
                    break
                continue
            if slots.take(time_s) is not None:
                yield index, frame_bgr_short(frame, self.rotation, short_side)
            if last is not None and index >= last:
                break

    def upright_size(self) -> tuple[int, int] | None:
        """``(width, height)`` of the upright frames decoded so far (None before the first)."""
        if self._shape is None:
            return None
        height, width = self._shape if self.rotation in (0, 180) else self._shape[::-1]
        return int(width), int(height)

    def count_rest(self) -> int:
        """Decode the frames not read yet; return the total decoded."""
        for _ in self.decoded():
            pass
        return self.num_decoded

    def info(self) -> VideoInfo:
        """The :class:`VideoInfo` of the frames decoded so far (call after reading to the end).

        Raises :class:`VideoError` ``zero_frames`` if nothing decoded, ``truncated`` if far fewer frames
        decoded than the container declares (see :data:`TRUNCATED_RATIO`).
        """
        if self.num_decoded == 0 or self._shape is None:
            reason = "corrupt" if self.num_errors else "zero_frames"
            raise VideoError(f"{self.path}: opens as video but no frame decodes", reason)
        if self.declared_frames and self.num_decoded < TRUNCATED_RATIO * self.declared_frames:
            raise VideoError(
                f"{self.path}: truncated or corrupt, decoded {self.num_decoded} of the "
                f"{self.declared_frames} frames the container declares",
                "truncated",
            )
        height, width = self._shape if self.rotation in (0, 180) else self._shape[::-1]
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
            container_format=self.container_format,
            pixel_format=self.pixel_format,
            num_streams=self.num_streams,
            moov_first=self.moov_first,
        )


TIME_TOLERANCE_S = 1e-3  # WebM stores times in milliseconds: 333 ms is frame 10 of 30 fps, slot 4 of 12 fps


class SlotSampler:
    """Picks the first frame of each ``1 / fps`` time slot (variable frame rate safe); ``fps=None`` keeps
    every frame, numbering slots by frame.

    >>> sampler = SlotSampler(12)
    >>> [sampler.take(i / 30) for i in range(6)]
    [0, None, None, 1, None, 2]
    """

    def __init__(self, fps: float | None):
        self.fps = fps
        self._last = -1
        self._count = 0
        self.last_taken = False  # whether the latest :meth:`take` started a slot

    def take(self, time_s: float) -> int | None:
        """The slot number if the frame at ``time_s`` starts a new slot, else None."""
        slot = int(np.floor((time_s + TIME_TOLERANCE_S) * self.fps)) if self.fps else self._count
        self._count += 1
        self.last_taken = slot > self._last
        if not self.last_taken:
            return None
        self._last = slot
        return slot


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
    if isinstance(result, TaskTimeout) and not isinstance(result, VideoTimeout):
        raise VideoTimeout(str(result)) from result
    if isinstance(result, BaseException):
        raise result
    return result


# ---- the browser-playable copy --------------------------------------------------------------------
def _temp_path(path: Path) -> Path:
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


def link_or_copy(source: str | Path, path: str | Path) -> Path:
    """Hard-link ``source`` at ``path`` (a copy across file systems), atomically replacing ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path)
    tmp.unlink(missing_ok=True)
    try:
        os.link(source, tmp)
    except OSError:
        shutil.copyfile(source, tmp)
    os.replace(tmp, path)
    return path


class _AtomicOutput:
    """A PyAV output container written to a hidden temp file, renamed to ``path`` on :meth:`close`."""

    def __init__(self, path: str | Path, container_format: str):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = _temp_path(self.path)
        options = {"movflags": "+faststart"} if container_format == MP4_FORMAT else {}
        self._output = av.open(str(self._tmp), "w", format=container_format, options=options)
        self.num_frames = 0

    def _finish(self) -> None:
        pass

    def close(self) -> Path:
        try:
            self._finish()
            self._output.close()
        except BaseException:
            self.abort()
            raise
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self._output.close()
        except (av.FFmpegError, OSError, ValueError):
            pass
        self._tmp.unlink(missing_ok=True)


class Remuxer(_AtomicOutput):
    """Copies the packets of one video stream into a new MP4 (index at the front) or WebM, no re-encode;
    the display matrix travels with the stream parameters."""

    def __init__(self, path: str | Path, stream, container_format: str):
        super().__init__(path, container_format)
        self._stream = self._output.add_stream_from_template(stream)

    def add(self, packet) -> None:
        """Mux one packet of the source stream (call after decoding it: muxing takes its data)."""
        if packet.dts is None:
            return
        packet.stream = self._stream
        self._output.mux(packet)
        self.num_frames += 1


class H264Writer(_AtomicOutput):
    """Encodes upright BGR frames to H.264 in MP4 (libx264, CRF :data:`TRANSCODE_CRF`, preset
    :data:`TRANSCODE_PRESET`, yuv420p, index at the front), frames placed at ``slot / fps`` seconds."""

    def __init__(self, path: str | Path, fps: float, size_wh: tuple[int, int], crf: int = TRANSCODE_CRF,
                 preset: str = TRANSCODE_PRESET):  # fmt: skip
        super().__init__(path, MP4_FORMAT)
        rate = Fraction(fps).limit_denominator(1001)
        self._stream = self._output.add_stream("libx264", rate=rate, options={"crf": str(crf), "preset": preset})
        self._stream.width, self._stream.height = size_wh
        self._stream.pix_fmt = "yuv420p"
        self._stream.codec_context.time_base = 1 / rate
        self.size_wh = size_wh

    def write(self, frame_bgr: np.ndarray, slot: int | None = None) -> None:
        """Encode one frame of size ``size_wh`` at time slot ``slot`` (default: the next one)."""
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame_bgr), format="bgr24")
        frame.pts = self.num_frames if slot is None else slot
        frame.time_base = self._stream.codec_context.time_base
        self._output.mux(self._stream.encode(frame))
        self.num_frames += 1

    def _finish(self) -> None:
        self._output.mux(self._stream.encode(None))


def even_size(width: int, height: int, target_height: int | None) -> tuple[int, int]:
    """``(width, height)`` scaled to ``target_height`` (None: the source height), both rounded to even
    (H.264 in 4:2:0 needs even sides).

    >>> even_size(1080, 1920, 240), even_size(1081, 1919, None)
    ((136, 240), (1080, 1918))
    """
    if target_height is None:
        return max(2, width // 2 * 2), max(2, height // 2 * 2)
    return output_size(width, height, max(2, target_height // 2 * 2))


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


def encode_video(
    path: str | Path,
    frames: np.ndarray | list[np.ndarray],
    fps: float,
    codec: str = "libx264",
    *,
    rotation: int = 0,
    times_s: Sequence[float] | None = None,
    audio: bool = False,
    container_format: str | None = None,
    pixel_format: str = "yuv420p",
    options: dict[str, str] | None = None,
    faststart: bool = False,
) -> Path:
    """Encode BGR uint8 ``frames`` with PyAV's ``codec`` (``libx264``, ``libx265``, ``libvpx-vp9``,
    ``libsvtav1``, ``mpeg4``, ``mjpeg``); the container follows the suffix unless ``container_format``.

    ``rotation`` (clockwise degrees) writes the display matrix a phone writes: the frames are stored as
    given and a player shows them turned. ``times_s`` gives each frame's time (variable frame rate);
    ``audio`` adds a silent AAC (MP4) or Opus (WebM/MKV) track; ``faststart`` puts an MP4's index first.
    Files are written as they are (for tests and samples), not atomically.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    height, width = frames[0].shape[:2]
    quiet = {"x265-params": "log-level=none"} if codec == "libx265" else {}
    muxer = {"movflags": "+faststart"} if faststart else {}
    with av.open(str(path), "w", format=container_format, options=muxer) as output:
        rate = Fraction(fps).limit_denominator(1001)
        time_base = Fraction(1, 1000) if times_s is not None else 1 / rate
        stream = output.add_stream(codec, rate=rate, options={**quiet, **(options or {})})
        stream.width, stream.height, stream.pix_fmt = width, height, pixel_format
        stream.codec_context.time_base = time_base
        if rotation:
            stream.set_display_rotation(-rotation)
        sound = None
        if audio:
            webm = path.suffix.lower() in (".webm", ".mkv")
            sound = output.add_stream("libopus" if webm else "aac", rate=48000 if webm else 16000, layout="mono")
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24")
            frame.pts = int(round(times_s[i] * 1000)) if times_s is not None else i
            frame.time_base = time_base
            output.mux(stream.encode(frame))
        output.mux(stream.encode(None))
        if sound is not None:
            samples = sound.codec_context.frame_size or 1024
            seconds = (times_s[-1] if times_s is not None else len(frames) / fps) + 0.1
            for k in range(int(seconds * sound.rate / samples) + 1):
                chunk = av.AudioFrame.from_ndarray(np.zeros((1, samples), np.float32), format="fltp", layout="mono")
                chunk.sample_rate, chunk.pts = sound.rate, k * samples
                output.mux(sound.encode(chunk))
            output.mux(sound.encode(None))
    return path


# ---- OpenCV writers and readers of plain files -----------------------------------------------------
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
    """Writes a VP9 (or ``fourcc``) WebM with OpenCV atomically: frames go to a hidden temp file renamed
    on close. Frames must already have the size given; :meth:`abort` drops the temp file."""

    def __init__(self, path: str | Path, fps: float, size_wh: tuple[int, int], fourcc: str = WEBM_FOURCC):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = _temp_path(self.path)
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
    """Write BGR uint8 ``frames`` (T, H, W, 3) to ``path`` with OpenCV's ``fourcc`` (``VP90``, ``VP80``,
    ``mp4v``, ``MJPG``, ``XVID``); raise OSError if OpenCV cannot. See :func:`encode_video` for H.264,
    HEVC, rotation, audio and variable frame rate."""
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
    """Decode ``path`` into a (T, H, W, 3) upright BGR uint8 array; raise :class:`VideoError` (an
    OSError) naming the file if it cannot be read."""
    frames = []
    with VideoReader(path) as reader:
        for _, frame in reader.frames():
            frames.append(frame)
            if max_frames is not None and len(frames) >= max_frames:
                break
    if not frames:
        raise VideoError(f"{path}: no frames could be decoded", "zero_frames")
    return np.stack(frames)
