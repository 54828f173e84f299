"""Keyframes: the paper's motion score, threshold + top-M selection, the one-pass scan, `v2c keyframes`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from v2c_data.cli import cli
from v2c_data.pipeline.keyframes import (
    StreamingSelector,
    fill_keyframes,
    keyframes_of,
    motion_scores,
    scan_video,
    select_keyframes,
)
from v2c_data.video import VideoError, write_video


def test_motion_scores_is_the_mean_absolute_grey_change():
    gray = np.random.default_rng(1).integers(0, 256, (7, 9, 11), dtype=np.uint8)
    reference = np.abs(np.diff(gray.astype(np.int64), axis=0)).sum(axis=(1, 2)) / (9 * 11)
    scores = motion_scores(gray)
    assert scores.dtype == np.float64 and scores.shape == (7,)
    assert scores[0] == 0.0
    np.testing.assert_allclose(scores[1:], reference, rtol=1e-12)


def test_motion_scores_rejects_colour_or_float_input():
    with pytest.raises(ValueError, match=r"\(T, H, W\) uint8"):
        motion_scores(np.zeros((3, 4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="float64"):
        motion_scores(np.zeros((3, 4, 4)))


@pytest.mark.parametrize(("scores", "tau", "top_m", "expected"), [
    pytest.param([0, 5, 1, 9, 7, 3], 2.0, 2, [3, 4], id="top-2-in-time-order"),
    pytest.param([0, 5, 1, 9, 7, 3], 2.0, 10, [1, 3, 4, 5], id="all-above-tau"),
    pytest.param([0, 5, 1, 9, 7, 3], 8.0, 3, [3], id="high-tau-keeps-peaks"),
    pytest.param([0, 4, 4, 4, 1], 2.0, 2, [1, 2], id="ties-go-to-earlier-frames"),
    pytest.param([0, 0.5, 1.5, 0.2], 2.0, 3, [2], id="none-above-tau-falls-back-to-best"),
    pytest.param([0, 0, 0], 2.0, 3, [0], id="static-clip-gives-frame-0"),
    pytest.param([], 2.0, 3, [], id="no-frames"),
])  # fmt: skip
def test_select_keyframes(scores, tau, top_m, expected):
    chosen = select_keyframes(np.array(scores, dtype=np.float64), tau=tau, top_m=top_m)
    assert chosen.dtype == np.int64
    assert chosen.tolist() == expected


def test_raising_tau_or_lowering_m_never_adds_keyframes():
    scores = np.random.default_rng(2).random(200) * 10
    counts_by_tau = [len(select_keyframes(scores, tau=t, top_m=50)) for t in (0.5, 3, 6, 9)]
    counts_by_m = [len(select_keyframes(scores, tau=2, top_m=m)) for m in (40, 10, 3, 1)]
    assert counts_by_tau == sorted(counts_by_tau, reverse=True)
    assert counts_by_m == [40, 10, 3, 1]


@pytest.mark.parametrize("seed", range(5))
def test_streaming_selector_agrees_with_select_keyframes(seed):
    rng = np.random.default_rng(seed)
    gray = rng.integers(0, 256, (60, 6, 6), dtype=np.uint8)
    gray[rng.random(60) < 0.5] = 0  # static stretches and ties
    selector = StreamingSelector(tau=40.0, top_m=5)
    for i, frame in enumerate(gray):
        selector.add(i * 3, frame, payload=i)  # caller's indices may skip frames
    indices, payloads, _ = selector.result()
    expected = select_keyframes(motion_scores(gray), tau=40.0, top_m=5)
    assert payloads == expected.tolist()
    assert indices == [3 * i for i in expected.tolist()]
    np.testing.assert_allclose(selector.scores, motion_scores(gray))


@pytest.mark.parametrize("top_m", [0, -1])
def test_top_m_must_be_positive(top_m):
    with pytest.raises(ValueError, match="top_m"):
        select_keyframes(np.zeros(3), top_m=top_m)


def clip_with_motion(num_frames: int = 36, moving: range = range(20, 26)) -> np.ndarray:
    """A static scene where a bright block slides across only during the frames in ``moving``."""
    frames = np.full((num_frames, 120, 160, 3), 70, np.uint8)
    frames[:, 80:, :] = 120  # a "table"
    for i in range(num_frames):
        step = min(max(i, moving.start), moving.stop) - moving.start
        x = 10 + 20 * step
        frames[i, 40:80, x : x + 30] = (30, 200, 240)
    return frames


def test_keyframes_of_a_clip_with_a_known_moment_of_motion(tmp_path):
    path = write_video(tmp_path / "slide.webm", clip_with_motion(), fps=12)
    scan = scan_video(str(path), str(tmp_path / "out"), sample_fps=12, tau=2.0, top_m=4)
    assert not scan.fallback
    assert len(scan.keyframes) == 4
    assert all(20 <= i <= 26 for i in scan.keyframes), scan.keyframes  # motion happens on 21..26
    assert scan.keyframes == sorted(scan.keyframes)
    assert scan.info.num_frames == 36 and scan.media_file is None and scan.sha256 is None
    for name, index in zip(scan.keyframe_files, scan.keyframes, strict=True):
        assert name == f"keyframes/{index:06d}.jpg"
        assert (tmp_path / "out" / name).stat().st_size > 0
    frames = [f for f in clip_with_motion()]
    in_memory = keyframes_of(frames, tau=2.0, top_m=4)
    assert set(in_memory.indices.tolist()) <= set(range(21, 27))


def test_static_clip_falls_back_to_one_keyframe(tmp_path):
    path = write_video(tmp_path / "still.webm", np.full((10, 48, 64, 3), 90, np.uint8), fps=12)
    scan = scan_video(str(path), str(tmp_path / "out"), tau=2.0, top_m=4)
    assert scan.fallback and len(scan.keyframes) == 1


def test_scan_video_scores_the_sampled_frames_and_hashes(tmp_path):
    path = write_video(tmp_path / "fast.webm", clip_with_motion(num_frames=48), fps=24)
    scan = scan_video(str(path), str(tmp_path / "out"), sample_fps=12, hash_file=True)
    assert scan.info.num_frames == 48 and len(scan.sha256) == 64 and scan.media_file is None
    assert all(i % 2 == 0 for i in scan.keyframes)  # scored on the 12 fps frames, indexed in the original


def test_scan_video_names_a_broken_file(tmp_path):
    (tmp_path / "x.webm").write_text("hello")
    with pytest.raises(VideoError, match="x.webm"):
        scan_video(str(tmp_path / "x.webm"), str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_fill_keyframes_on_the_sample_workspace_resumes(sample_workspace):
    ws = sample_workspace
    clips = ws.load_clips()
    with_video = [r for r in clips.to_pylist() if r["video_path"]]
    assert with_video, "the sample workspace should have clips with videos"
    first = fill_keyframes(ws.root, tau=1.0, top_m=3, progress=False)
    assert first["done"] + first["missing"] + first["failed"] == len(with_video)
    assert first["done"] > 0 and first["failed"] == 0
    rows = {r["clip_id"]: r for r in ws.load_clips().to_pylist()}
    for clip in with_video:
        row = rows[clip["clip_id"]]
        if Path(row["video_path"]).is_absolute() or (ws.root / row["video_path"]).is_file():
            assert 1 <= len(row["keyframes"]) <= 3
            assert row["num_frames"] > 0 and row["sha256"]
            assert all((ws.media_dir / p).is_file() for p in row["keyframe_paths"])
            assert row["keyframe_paths"][0].startswith("ssv2/")
    assert ws.load_clips()["clip_id"].to_pylist() == clips["clip_id"].to_pylist()  # rows stay where they were
    again = fill_keyframes(ws.root, tau=1.0, top_m=3, progress=False)
    assert again["done"] == 0 and again["skipped"] == first["done"]
    result = CliRunner().invoke(cli, ["keyframes", str(ws.root), "--force", "--top-m", "1"])
    assert result.exit_code == 0, result.output
    assert f"{first['done']} done" in result.output
    assert all(len(r["keyframes"]) == 1 for r in ws.load_clips().to_pylist() if r["keyframes"])


def test_keyframes_cli_usage_error(tmp_path):
    result = CliRunner().invoke(cli, ["keyframes", str(tmp_path), "--top-m", "0"])
    assert result.exit_code == 2
