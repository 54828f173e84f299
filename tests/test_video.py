"""Probing and decoding real files written by OpenCV: containers, codecs, rotation, broken files, timeouts."""

from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from v2c_data import video
from v2c_data.video import VideoError, VideoReader, probe, write_video

CODECS = [
    pytest.param("webm", "VP90", "VP90", id="webm-vp9"),
    pytest.param("webm", "VP80", "VP80", id="webm-vp8"),
    pytest.param("mp4", "mp4v", "FMP4", id="mp4-mpeg4"),
    pytest.param("mov", "mp4v", "FMP4", id="mov-mpeg4"),
    pytest.param("m4v", "mp4v", "FMP4", id="m4v-mpeg4"),
    pytest.param("avi", "MJPG", "MJPG", id="avi-mjpeg"),
    pytest.param("avi", "XVID", "FMP4", id="avi-xvid"),
    pytest.param("mkv", "XVID", "FMP4", id="mkv-xvid"),
    pytest.param("mkv", "VP90", "VP90", id="mkv-vp9"),
]


def moving_square(num_frames: int = 16, height: int = 48, width: int = 64, start: int = 5, stop: int = 9) -> np.ndarray:
    """Grey frames with a white square that moves only on frames ``start..stop-1``."""
    frames = np.full((num_frames, height, width, 3), 40, np.uint8)
    for i in range(num_frames):
        x = 4 + 6 * (min(max(i, start), stop) - start)
        frames[i, 10:26, x : x + 16] = 255
    return frames


def write_rotated_mp4(path: Path, frames: np.ndarray, degrees: int, fps: float = 12) -> Path:
    """An mp4 whose track header carries a display rotation, as phones write it.

    OpenCV cannot write rotation metadata, so the MPEG-4 file it writes is patched in place: the 3x3
    display matrix of the ``tkhd`` box (ISO 14496-12, 8.3.2) gets the rotation's matrix. No new tool needed.
    """
    write_video(path, frames, fps, fourcc="mp4v")
    data = bytearray(path.read_bytes())
    tkhd = data.find(b"tkhd")
    version = data[tkhd + 4]
    matrix_at = tkhd + 4 + 4 + (20 if version == 0 else 32) + 8 + 8
    one, w = 1 << 16, 1 << 30
    matrix = {90: (0, one, 0, -one, 0, 0, 0, 0, w), 180: (-one, 0, 0, 0, -one, 0, 0, 0, w),
              270: (0, -one, 0, one, 0, 0, 0, 0, w)}[degrees]  # fmt: skip
    data[matrix_at : matrix_at + 36] = struct.pack(">9i", *matrix)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize(("suffix", "fourcc", "codec"), CODECS)
def test_probe_counts_frames_by_decoding(tmp_path, suffix, fourcc, codec):
    path = write_video(tmp_path / f"clip.{suffix}", moving_square(num_frames=14), fps=15, fourcc=fourcc)
    info = probe(path)
    assert (info.num_frames, info.fps, info.width, info.height) == (14, 15.0, 64, 48)
    assert info.codec == codec
    assert info.rotation == 0
    assert info.duration_s == pytest.approx(14 / 15)
    assert len(video.read_frames(path)) == 14


@pytest.mark.parametrize("degrees", [90, 180, 270])
def test_rotated_video_is_decoded_upright(tmp_path, degrees):
    frames = np.zeros((6, 48, 96, 3), np.uint8)
    frames[:, :, :20] = 255  # a white stripe on the left edge as stored
    info = probe(write_rotated_mp4(tmp_path / "phone.mp4", frames, degrees))
    assert info.rotation == degrees
    assert (info.width, info.height) == ((48, 96) if degrees in (90, 270) else (96, 48))
    with VideoReader(tmp_path / "phone.mp4") as reader:
        _, first = next(reader.frames())
    rows, cols = np.nonzero(first[..., 0] > 128)
    # 90 degrees clockwise moves the left edge to the top, 180 to the right, 270 to the bottom
    expected = {90: rows.max() < 24, 180: cols.min() > 70, 270: rows.min() > 72}[degrees]
    assert expected


def _truncated(src: Path, dst: Path) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])
    return dst


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


BROKEN = [
    pytest.param(lambda d, good: _write(d / "zero.mp4", b""), "empty", id="zero-bytes"),
    pytest.param(lambda d, good: _write(d / "notes.mp4", b"not a video\n" * 40), "not_a_video", id="text-named-mp4"),
    pytest.param(lambda d, good: _truncated(good["mp4"], d / "half.mp4"), "truncated", id="truncated-mp4"),
    pytest.param(lambda d, good: _truncated(good["webm"], d / "half.webm"), "truncated", id="truncated-webm"),
    pytest.param(lambda d, good: _write(d / "head.avi", good["avi"].read_bytes()[:300]), "corrupt",
                 id="corrupt-avi-header"),  # fmt: skip
    pytest.param(lambda d, good: _write(d / "bad.mkv", b"\x1a\x45\xdf\xa3" + os.urandom(3000)), "corrupt",
                 id="corrupt-matroska"),  # fmt: skip
]


@pytest.fixture()
def good_files(tmp_path) -> dict[str, Path]:
    frames = np.random.default_rng(0).integers(0, 255, (40, 48, 64, 3), dtype=np.uint8)
    return {
        "mp4": write_video(tmp_path / "good.mp4", frames, 12, fourcc="mp4v"),
        "webm": write_video(tmp_path / "good.webm", frames, 12),
        "avi": write_video(tmp_path / "good.avi", frames, 12, fourcc="MJPG"),
    }


@pytest.mark.parametrize(("make", "reason"), BROKEN)
def test_broken_files_raise_with_reason_and_name(tmp_path, good_files, make, reason):
    path = make(tmp_path, good_files)
    with pytest.raises(VideoError, match=path.name) as caught:
        probe(path)
    assert caught.value.reason == reason


def test_fifo_is_not_opened(tmp_path):
    os.mkfifo(tmp_path / "pipe.mp4")  # opening it for reading would block forever
    with pytest.raises(VideoError, match="not a regular file"):
        probe(tmp_path / "pipe.mp4", timeout_s=10)


def test_probe_in_worker_matches_in_process_and_keeps_error_reason(tmp_path, good_files):
    assert probe(good_files["webm"], timeout_s=60) == probe(good_files["webm"])
    (tmp_path / "notes.mp4").write_text("text")
    with pytest.raises(VideoError) as caught:
        probe(tmp_path / "notes.mp4", timeout_s=60)
    assert caught.value.reason == "not_a_video"


@pytest.mark.parametrize(("source_fps", "sample_fps", "kept"), [
    pytest.param(24, 12, [0, 2, 4, 6, 8, 10], id="half"),
    pytest.param(30, 12, [0, 3, 5, 8, 10], id="30-to-12"),
    pytest.param(10, 12, [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11], id="slower-source-keeps-all"),
])  # fmt: skip
def test_reader_samples_to_a_lower_fps_but_counts_every_frame(tmp_path, source_fps, sample_fps, kept):
    path = write_video(tmp_path / "v.webm", moving_square(num_frames=12), source_fps)
    with VideoReader(path) as reader:
        indices = [i for i, _ in reader.frames(sample_fps=sample_fps)]
        assert reader.info().num_frames == 12
    assert indices == kept


def test_sha256_and_sizes(tmp_path):
    path = tmp_path / "bytes.bin"
    path.write_bytes(os.urandom(3 << 20))
    assert video.sha256_file(path) == hashlib.sha256(path.read_bytes()).hexdigest()
    assert video.output_size(1280, 720, 240) == (426, 240)
    assert video.output_size(720, 1280, 240)[0] % 2 == 0
    assert video.resize_to_height(np.zeros((480, 641, 3), np.uint8), 240).shape == (240, 320, 3)


def test_webm_writer_is_atomic(tmp_path):
    writer = video.WebmWriter(tmp_path / "out.webm", 12, (64, 48))
    for frame in moving_square():
        writer.write(frame)
    assert not (tmp_path / "out.webm").exists()  # only the hidden temp file while writing
    writer.close()
    assert probe(tmp_path / "out.webm").num_frames == 16
    aborted = video.WebmWriter(tmp_path / "gone.webm", 12, (64, 48))
    aborted.write(moving_square()[0])
    aborted.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.webm"]
