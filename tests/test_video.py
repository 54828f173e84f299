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

CODECS = [  # OpenCV writes them; the codec is FFmpeg's name of what PyAV decodes
    pytest.param("webm", "VP90", "vp9", id="webm-vp9"),
    pytest.param("webm", "VP80", "vp8", id="webm-vp8"),
    pytest.param("mp4", "mp4v", "mpeg4", id="mp4-mpeg4"),
    pytest.param("mov", "mp4v", "mpeg4", id="mov-mpeg4"),
    pytest.param("m4v", "mp4v", "mpeg4", id="m4v-mpeg4"),
    pytest.param("avi", "MJPG", "mjpeg", id="avi-mjpeg"),
    pytest.param("avi", "XVID", "mpeg4", id="avi-xvid"),
    pytest.param("mkv", "XVID", "mpeg4", id="mkv-xvid"),
    pytest.param("mkv", "VP90", "vp9", id="mkv-vp9"),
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


@pytest.mark.parametrize("degrees", [0, 90, 180, 270])
def test_stored_picture_turned_upright_is_the_sized_picture_and_scores_the_same(tmp_path, degrees):
    """Ingest scores keyframes on the frames as stored and turns only the kept ones upright
    (:func:`video.frame_bgr_stored`): the same pixels once turned, and the same motion scores (a sum over the
    pixels), at the source's size and scaled down."""
    from v2c_data.pipeline.keyframes import frame_motion, to_gray

    rng = np.random.default_rng(degrees)
    frames = rng.integers(0, 255, (4, 96, 160, 3), dtype=np.uint8)
    path = video.encode_video(tmp_path / "phone.mp4", frames, fps=12, rotation=degrees)
    with VideoReader(path) as reader:
        raws = [raw for _, _, raw in reader.decoded()]
        rotation = reader.rotation
        upright_wh = reader.upright_size()
    assert rotation == degrees
    for size in (upright_wh, video.short_side_size(*upright_wh, 48)):
        stored = [video.frame_bgr_stored(raw, rotation, size) for raw in raws]
        sized = [video.frame_bgr_sized(raw, rotation, size) for raw in raws]
        for a, b in zip(stored, sized, strict=True):
            assert np.array_equal(video.upright(a, rotation), b)
        assert [frame_motion(to_gray(a), to_gray(b)) for a, b in zip(stored, stored[1:], strict=False)] == [
            frame_motion(to_gray(a), to_gray(b)) for a, b in zip(sized, sized[1:], strict=False)
        ]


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


# ---- real phone-like inputs written with PyAV: H.264, HEVC, VP9, AV1, rotation, audio, VFR --------------
def phone_frames(num_frames: int = 6, height: int = 1080, width: int = 1920) -> np.ndarray:
    """Landscape frames as a phone sensor stores them: a white stripe on the left edge, a moving block."""
    frames = np.full((num_frames, height, width, 3), 60, np.uint8)
    frames[:, :, : width // 8] = 255
    for i in range(num_frames):
        frames[i, height // 3 : height // 2, width // 4 + 12 * i : width // 2 + 12 * i] = (30, 90, 200)
    return frames


def write_phone_h264(path: Path, num_frames: int = 6, audio: bool = True) -> Path:
    """An iPhone-like H.264 MP4: 30 fps, 1920x1080 stored with a 90-degree display matrix (1080x1920
    portrait as shown), an AAC track, the index at the end."""
    return video.encode_video(path, phone_frames(num_frames), 30, "libx264", rotation=90, audio=audio,
                              options={"preset": "ultrafast"})  # fmt: skip


def test_phone_h264_is_portrait_upright_and_ignores_its_audio(tmp_path):
    path = write_phone_h264(tmp_path / "IMG_0001.MP4")
    info = probe(path)
    assert (info.codec, info.fps, info.num_frames, info.rotation) == ("h264", 30.0, 6, 90)
    assert (info.width, info.height) == (1080, 1920)  # portrait, as the phone shows it
    assert info.num_streams == 2 and not info.moov_first
    assert video.playable_policy(info) == "remux" and video.media_format(info, "remux") == "mp4"
    with VideoReader(path) as reader:
        _, first = next(reader.frames())
    assert first.shape == (1920, 1080, 3)
    assert first[:100, 500, 0].min() > 200 and first[-100:, 500, 0].max() < 100  # left edge -> top


@pytest.mark.parametrize(("codec", "suffix", "name", "policy"), [
    pytest.param("libx265", ".mp4", "hevc", "transcode", id="hevc-mp4"),
    pytest.param("libvpx-vp9", ".webm", "vp9", "keep", id="vp9-webm"),
    pytest.param("libsvtav1", ".mp4", "av1", "remux", id="av1-mp4"),
    pytest.param("mpeg4", ".mov", "mpeg4", "transcode", id="mpeg4-mov"),
    pytest.param("libx264", ".mkv", "h264", "remux", id="h264-mkv"),
])  # fmt: skip
def test_pyav_inputs_probe_and_policy(tmp_path, codec, suffix, name, policy):
    path = video.encode_video(tmp_path / f"clip{suffix}", moving_square(num_frames=10), 15, codec)
    info = probe(path)
    assert (info.codec, info.num_frames, info.fps, info.width, info.height) == (name, 10, 15.0, 64, 48)
    assert video.playable_policy(info) == policy


def test_ten_bit_h264_is_transcoded(tmp_path):
    path = video.encode_video(tmp_path / "hdr.mp4", moving_square(), 12, pixel_format="yuv420p10le", faststart=True)
    info = probe(path)
    assert (info.codec, info.pixel_format) == ("h264", "yuv420p10le")
    assert video.playable_policy(info) == "transcode"


def test_variable_frame_rate_counts_frames_and_samples_by_time(tmp_path):
    times = [0.0, 0.03, 0.07, 0.10, 0.5, 0.52, 0.9, 1.0]  # bursts and a 0.4 s gap
    path = video.encode_video(tmp_path / "vfr.mp4", moving_square(num_frames=len(times)), 30, times_s=times)
    info = probe(path)
    assert info.num_frames == len(times)
    with VideoReader(path) as reader:
        kept = [index for index, _ in reader.frames(sample_fps=10)]
    assert kept == [0, 3, 4, 6, 7]  # one frame per 0.1 s slot that has any: 0, 0.1, 0.5, 0.9, 1.0


def test_remux_copies_packets_and_keeps_the_rotation(tmp_path):
    source = write_phone_h264(tmp_path / "IMG_0002.MP4", num_frames=4)
    out = tmp_path / "copy.mp4"
    with VideoReader(source) as reader:
        remuxer = video.Remuxer(out, reader.stream, "mp4")
        original = [frame.to_ndarray(format="bgr24") for _, _, frame in reader.decoded(on_packet=remuxer.add)]
        remuxer.close()
    info = probe(out)
    assert (info.codec, info.rotation, info.width, info.height, info.num_frames) == ("h264", 90, 1080, 1920, 4)
    assert info.num_streams == 1 and info.moov_first  # audio dropped, index at the front
    with VideoReader(out) as reader:
        copied = [frame.to_ndarray(format="bgr24") for _, _, frame in reader.decoded()]
    assert all(np.array_equal(a, b) for a, b in zip(original, copied, strict=True))  # no re-encode
    assert video.playable_policy(info) == "keep"


def test_h264_writer_is_atomic_and_browser_safe(tmp_path):
    writer = video.H264Writer(tmp_path / "out.mp4", 12, (64, 48))
    for slot, frame in enumerate(moving_square()):
        writer.write(frame, slot)
    assert not (tmp_path / "out.mp4").exists()
    writer.close()
    info = probe(tmp_path / "out.mp4")
    assert (info.codec, info.pixel_format, info.num_frames, info.fps, info.moov_first) == ("h264", "yuv420p", 16,
                                                                                           12.0, True)  # fmt: skip
    aborted = video.H264Writer(tmp_path / "gone.mp4", 12, (64, 48))
    aborted.write(moving_square()[0])
    aborted.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mp4"]


@pytest.mark.parametrize("faststart", [pytest.param(False, id="index-at-end"), pytest.param(True, id="index-first")])
def test_truncated_h264_is_a_reason_not_a_crash(tmp_path, faststart):
    frames = np.random.default_rng(1).integers(0, 255, (30, 48, 64, 3), dtype=np.uint8)
    good = video.encode_video(tmp_path / "good.mp4", frames, 30, faststart=faststart)
    cut = _truncated(good, tmp_path / "cut.mp4")
    with pytest.raises(VideoError, match="cut.mp4") as caught:
        probe(cut)
    assert caught.value.reason == "truncated"
