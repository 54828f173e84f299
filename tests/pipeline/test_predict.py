"""v2c predict end to end on the generated sample: rows per clip, crops, names, resume, ablations, CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from v2c_data import schema
from v2c_data.cli import cli
from v2c_data.pipeline.predict import PredictError, PredictSettings, predict
from v2c_data.pipeline.runs import load_predictions, load_run_settings
from v2c_data.sample import HEIGHT, NUM_FRAMES, _object_path

MOVING = ("pick", "put", "move", "pour", "drop", "push", "pull")
OBJECT_SIZE = (34, 26)  # the sample's object, px


def _iou(a, b) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
    return w * h / union if union > 0 else 0.0


@pytest.fixture(scope="module")
def predicted(sample_workspace_readonly, tmp_path_factory):
    """One motion run over a copy of the whole sample workspace (no namer: labels give the action)."""
    root = tmp_path_factory.mktemp("predict") / "ws"
    shutil.copytree(sample_workspace_readonly.root, root)
    report = predict(root, PredictSettings(run="motion", jobs=2, flush_every=16), progress=False)  # 2 processes
    return root, report


def _true_centre(primitive: str, frame: int, width: int) -> np.ndarray:
    start, target = np.array([width * 0.55, HEIGHT * 0.62]), np.array([width * 0.22, HEIGHT * 0.66])
    t = frame / (NUM_FRAMES - 1)
    if primitive == "drop" and t <= 0.3:
        return start + np.array([0, -90.0])
    return _object_path(primitive, min(1.0, max(0.0, (t - 0.3) / 0.5)), start, target)[0]


@pytest.mark.slow
def test_one_valid_row_per_clip_with_reasons(predicted):
    root, report = predicted
    from v2c_data.workspace import Workspace

    clips = Workspace.open(root).load_clips()
    table = pq.read_table(root / "predictions" / "motion.parquet")
    assert schema.validate(table, schema.PREDICTIONS, "run").num_rows == clips.num_rows == report["clips"]
    run = json.loads(table.schema.metadata[b"v2c.run"])
    assert run["detector"] == "auto" and run["detector_settings"]["other"]["name"] == "motion"  # SSv2 clips: motion
    rows = table.to_pylist()
    assert all(r["status"] in schema.PREDICTION_STATUSES for r in rows)
    assert all(r["reason"] in schema.PREDICTION_REASONS for r in rows if r["reason"])
    assert all(r["reason"] is None for r in rows if r["status"] == "ok")
    selected = [r for r in rows if r["object_selection"]]
    assert selected and all(r["reason"] == "no_namer" and r["command"] is None for r in selected)
    for r in selected:
        assert (root / "media" / r["object_selection"]["crop_path"]).is_file()
        assert r["object_selection"]["crop_path"].startswith(r["clip_id"].replace(":", "/") + "/crops/")
    labelled = [r for r in rows if r["action"]]
    assert labelled and all(r["action_source"] == "label" for r in labelled)
    assert load_run_settings(root, "motion")["selection"] is True


@pytest.mark.slow
def test_the_moving_object_is_chosen_in_every_generated_clip(predicted):
    root, _ = predicted
    from v2c_data.workspace import Workspace

    clips = {r["clip_id"]: r for r in Workspace.open(root).load_clips().to_pylist()}
    checked = 0
    for row in load_predictions(root, "motion").to_pylist():
        primitive = clips[row["clip_id"]]["primitive"]
        if primitive not in MOVING or clips[row["clip_id"]]["video_path"] is None:
            continue
        chosen = row["object_selection"]
        assert chosen is not None, row["clip_id"]
        x1, y1, x2, y2 = chosen["xyxy"]
        cx, cy = _true_centre(primitive, chosen["frame_index"], row["width"])
        assert x1 <= cx <= x2 and y1 <= cy <= y2, (row["clip_id"], primitive, chosen)
        track = next(t for t in row["tracks"] if t["track_id"] == chosen["track_id"])
        if primitive in ("pick", "put", "move", "pour", "drop"):
            assert track["role"] == "P1", (row["clip_id"], primitive)
        checked += 1
    assert checked >= 20


@pytest.mark.slow
def test_the_bowl_is_the_target_of_transfer_clips(predicted):
    """Put/move/pour carry the object to a static bowl: the target is the bowl, not the object's last stretch."""
    root, _ = predicted
    from v2c_data.workspace import Workspace

    clips = {r["clip_id"]: r for r in Workspace.open(root).load_clips().to_pylist()}
    at_bowl = with_target = 0
    for row in load_predictions(root, "motion").to_pylist():
        primitive = clips[row["clip_id"]]["primitive"]
        if primitive not in ("put", "move", "pour") or not row["target_selection"]:
            continue
        with_target += 1
        obj, target = row["object_selection"], row["target_selection"]
        x1, y1, x2, y2 = target["xyxy"]
        bowl = np.array([int(row["width"] * 0.22), int(HEIGHT * 0.66)])  # as drawn by the sample
        centre_error = np.hypot((x1 + x2) / 2 - bowl[0], (y1 + y2) / 2 - bowl[1])
        at_bowl += bool(centre_error <= 30 and x2 - x1 > OBJECT_SIZE[0] + 10)
        assert obj["track_id"] != target["track_id"], row["clip_id"]
        # the target box is not the object: little overlap with where the object is in the target's frame
        cx, cy = _true_centre(primitive, target["frame_index"], row["width"])
        half_w, half_h = OBJECT_SIZE[0] / 2, OBJECT_SIZE[1] / 2
        true_object = (cx - half_w, cy - half_h, cx + half_w, cy + half_h)
        assert _iou(target["xyxy"], true_object) < 0.5, (row["clip_id"], target)
    print(f"\ntargets at the bowl: {at_bowl}/{with_target} transfer clips with a target")
    assert with_target >= 20 and at_bowl >= 0.9 * with_target, (at_bowl, with_target)


def test_resume_skips_done_clips_and_other_settings_are_refused(sample_workspace):
    ids = sample_workspace.load_clips()["clip_id"].to_pylist()[:6]
    first = predict(sample_workspace.root, PredictSettings(run="resume"), clip_ids=ids[:4], progress=False)
    assert first["new"] == 4
    part_dir = sample_workspace.predictions_dir / ".resume.parts"
    table = load_predictions(sample_workspace, "resume")
    # an interrupted run: one finished part file beside the merged table
    from v2c_data.workspace import write_parquet_atomic

    write_parquet_atomic(part_dir / "part-000000.parquet", table.slice(0, 1), schema.PREDICTIONS)
    report = predict(sample_workspace.root, PredictSettings(run="resume"), clip_ids=ids, progress=False)
    assert report["skipped"] == 4 and report["new"] == 2 and report["clips"] == 6
    assert not part_dir.exists()  # merged and cleaned up
    assert predict(sample_workspace.root, PredictSettings(run="resume"), clip_ids=ids, progress=False)["new"] == 0
    with pytest.raises(PredictError, match="other settings .*top_m"):
        predict(sample_workspace.root, PredictSettings(run="resume", top_m=3), progress=False)


def test_vlm_names_crops_and_composes_commands(sample_workspace, tiny_llava):
    clips = sample_workspace.load_clips().to_pylist()
    picks = [c["clip_id"] for c in clips if c["primitive"] in ("put", "pick") and c["video_path"]][:3]
    predict(sample_workspace.root, PredictSettings(run="vlm", namer=str(tiny_llava)), clip_ids=picks, progress=False)
    rows = load_predictions(sample_workspace, "vlm").to_pylist()
    assert [r["clip_id"] for r in rows] == sorted(picks)
    for row in rows:
        selection = row["object_selection"]
        assert isinstance(selection["answer"], str) and selection["name_set"] in schema.OBJECT_SETS
        if selection["name"]:
            assert row["command"].startswith(f"{row['action']} {selection['name']}")
            assert row["status"] in ("ok", "partial")
        else:
            assert row["reason"] == "unnamed" and row["command"] is None


def test_action_parquet_and_ablations(sample_workspace, tiny_clip, tmp_path):
    clips = sample_workspace.load_clips().to_pylist()
    ids = [c["clip_id"] for c in clips if c["primitive"] == "put" and c["video_path"]][:2]
    actions = schema.from_rows(
        [{"clip_id": ids[0], "split": "test", "action": "pour", "action_id": 8, "action_score": 0.7,
          "action_topk": [{"action": "pour", "score": 0.7}, {"action": "put", "score": 0.2}]}],
        schema.ACTION_PREDICTIONS, "actions",
    )  # fmt: skip
    pq.write_table(actions, tmp_path / "actions.parquet")
    settings = PredictSettings(run="ablation", namer=f"clip:{tiny_clip}", action=str(tmp_path / "actions.parquet"),
                               keyframes=False, selection=False, top_m=5)  # fmt: skip
    predict(sample_workspace.root, settings, clip_ids=ids, progress=False)
    rows = {r["clip_id"]: r for r in load_predictions(sample_workspace, "ablation").to_pylist()}
    first, second = rows[ids[0]], rows[ids[1]]
    assert (
        first["action"] == "pour" and first["action_source"] == "model" and first["action_topk"][1]["action"] == "put"
    )
    assert second["action"] is None and second["action_source"] == "none" and second["reason"] == "no_action"
    assert len(first["keyframes"]) == 5 and first["keyframes"][0] == 0  # uniform frames
    assert first["candidates"] and all(c["role"] == "candidate" and c["name"] for c in first["candidates"])
    assert first["object"] == first["candidates"][0]["name"]
    if first["target"]:  # pour is a transfer primitive: a default preposition (the clip's template is put's)
        assert first["preposition"] == "into" and first["command"] == f"pour {first['object']} into {first['target']}"
    stored = load_run_settings(sample_workspace, "ablation")
    assert stored["keyframes"] is False and stored["selection"] is False and stored["namer"].startswith("clip:")


def test_clip_without_video_gets_a_row_saying_so(sample_workspace):
    clips = sample_workspace.load_clips()
    first = clips["clip_id"][0].as_py()
    video = clips["video_path"].to_pylist()
    sample_workspace.write_clips(clips.set_column(clips.schema.get_field_index("video_path"), "video_path",
                                                  pa.array([None] + video[1:], pa.string())))  # fmt: skip
    predict(sample_workspace.root, PredictSettings(run="novideo"), clip_ids=[first], progress=False)
    row = load_predictions(sample_workspace, "novideo").to_pylist()[0]
    assert row["status"] == "failed" and row["reason"] == "no_video" and "video_path is null" in row["detail"]


def test_cli_predict_and_usage_errors(sample_workspace):
    clip_id = sample_workspace.load_clips()["clip_id"][0].as_py()
    runner = CliRunner()
    result = runner.invoke(cli, ["predict", str(sample_workspace.root), "--run", "cli", "--clip", clip_id])
    assert result.exit_code == 0, result.output
    assert "1 clips (1 new, 0 already done)" in result.output
    row = load_predictions(sample_workspace, "cli").to_pylist()[0]
    hinted = "hint: 1 clip has commands without object names because no namer was given" in result.output
    assert hinted == (row["reason"] == "no_namer"), result.output  # what to do about it, in the options' words
    result = runner.invoke(cli, ["predict", str(sample_workspace.root), "--vlm", "a", "--namer", "clip:b"])
    assert result.exit_code == 2 and "not both" in result.output
    result = runner.invoke(cli, ["predict", str(sample_workspace.root), "--detector", "yolo"])
    assert result.exit_code == 1 and "unknown detector 'yolo'" in str(result.exception)


@pytest.mark.slow
def test_action_checkpoint_is_scored_over_the_workspace_first(sample_workspace):
    import torch

    from v2c_data.action.model import TSM

    clips = sample_workspace.load_clips()
    keep = [c for c in clips.to_pylist() if c["primitive"] == "pick" and c["video_status"] == "ok"][:1]
    keep += [c for c in clips.to_pylist() if c["split"] == "unlabelled" and c["video_status"] == "ok"][:1]
    sample_workspace.write_clips(pa.Table.from_pylist(keep, schema=clips.schema))
    torch.manual_seed(0)
    checkpoint = sample_workspace.root / "tsm.pt"  # in `v2c train`'s format: its config sets the input size
    config = {"num_segments": 2, "crop_size": 32}
    torch.save({"format": "v2c-tsm", "config": config, "model": TSM(num_segments=2).state_dict()}, checkpoint)
    predict(sample_workspace.root, PredictSettings(run="tsm", action=str(checkpoint)), progress=False)
    rows = load_predictions(sample_workspace, "tsm").to_pylist()
    assert sorted(r["clip_id"] for r in rows) == sorted(c["clip_id"] for c in keep)
    for row in rows:
        assert row["action_source"] == "model" and row["action"] in schema.PRIMITIVES
        assert len(row["action_topk"]) == 5 and row["action_topk"][0]["action"] == row["action"]
    assert (sample_workspace.predictions_dir / "tsm.actions.parquet").is_file()


def test_a_large_clip_is_analysed_small_and_stored_in_source_frames_and_pixels(tmp_path):
    """Issue 22: a 480 px, 24 fps clip is analysed at 240 px on the 12 fps keyframe sampling; frame numbers,
    boxes and size are the source's, crops come from the source frames, keyframes are ingest's."""
    import cv2

    from v2c_data.pipeline.keyframes import scan_video
    from v2c_data.pipeline.predict import ClipTask, analyse_clip
    from v2c_data.sample import render_clip
    from v2c_data.video import encode_video, read_frames

    small = render_clip("pick", np.random.default_rng(4))
    doubled = np.repeat(small, 2, axis=0)  # 24 fps: each sample frame twice
    large = np.stack([cv2.resize(f, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST) for f in doubled])
    path = encode_video(tmp_path / "large.mp4", large, fps=24, options={"crf": "10"})
    source = read_frames(path)
    analysis = analyse_clip(ClipTask("self:large", str(path), str(tmp_path / "media"), "large"), PredictSettings())
    assert analysis.reason is None, analysis.detail
    assert (analysis.num_frames, analysis.width, analysis.height) == (len(large), large.shape[2], large.shape[1])
    assert all(i % 2 == 0 for i in analysis.keyframes)  # 12 fps slots of a 24 fps clip: every other frame
    assert analysis.keyframes == scan_video(str(path), str(tmp_path / "scan")).keyframes  # ingest's marks
    chosen = analysis.selections["object"]
    assert chosen["frame_index"] in analysis.keyframes
    x1, y1, x2, y2 = chosen["xyxy"]
    assert 0 <= x1 < x2 <= large.shape[2] and 0 <= y1 < y2 <= large.shape[1]
    assert (x2 - x1) >= 2 * OBJECT_SIZE[0] * 0.8  # source pixels: twice the 240 px object
    crop = analysis.crops["object"]
    expected = source[chosen["frame_index"], int(y1) : int(np.ceil(y2)), int(x1) : int(np.ceil(x2))]
    assert crop.shape == expected.shape and np.array_equal(crop, expected)  # cut from the full-size frame
    assert all(i % 2 == 0 for t in analysis.tracks for i in t["frame_index"])
    at_source = analyse_clip(ClipTask("self:large", str(path), str(tmp_path / "media"), "large-480"),
                             PredictSettings(working_size=480))  # fmt: skip
    # at the source's size the same object is chosen (its best instance may be another frame, and the motion
    # detector's pixel-sized kernels give other box edges) and the 240 px box, in source pixels, lies in its box
    [same] = [t for t in at_source.tracks if t["track_id"] == at_source.selections["object"]["track_id"]]
    big = same["xyxy"][same["frame_index"].index(chosen["frame_index"])]
    inside = (min(big[2], x2) - max(big[0], x1)) * (min(big[3], y2) - max(big[1], y1)) / ((x2 - x1) * (y2 - y1))
    assert inside > 0.8, (big, chosen["xyxy"])


def test_the_analysis_frames_array_grows_past_its_first_size_with_the_same_frames(tmp_path, monkeypatch):
    """The analysis frames' gray and small arrays are sized from the container's frame count (capped); a clip
    with more frames than that room grows them, and the frames, threaded or not, are the same. The frames
    themselves are the converter's arrays, one each (:class:`~v2c_data.pipeline.analyse.FrameList`): every one
    the decoded frame, none sharing another's pixels, and stacked by ``np.asarray``."""
    from v2c_data.pipeline import analyse
    from v2c_data.pipeline.detect_motion import MotionDetector
    from v2c_data.sample import render_clip
    from v2c_data.video import encode_video, read_frames

    path = encode_video(tmp_path / "clip.mp4", render_clip("push", np.random.default_rng(5)), fps=12)
    size = MotionDetector().detection_size
    expected = analyse._decode(str(path), PredictSettings(), detection_size=size)
    monkeypatch.setattr(analyse, "INITIAL_FRAMES_BYTES", 1)  # room for one frame: it doubles five times
    grown = analyse._decode(str(path), PredictSettings(), threads=False, detection_size=size)
    assert np.array_equal(grown.frames, expected.frames) and grown.keyframes.tolist() == expected.keyframes.tolist()
    assert np.array_equal(grown.gray, expected.gray) and np.array_equal(grown.downscaled, expected.downscaled)
    assert grown.frames.shape[0] == NUM_FRAMES == len(grown.gray) == len(grown.downscaled)
    stacked = np.asarray(grown.frames)
    assert stacked.shape == grown.frames.shape and stacked.dtype == grown.frames.dtype == np.uint8
    assert np.array_equal(stacked, read_frames(path))  # 240 px already: the frames as decoded
    assert not any(np.shares_memory(a, b) for a, b in zip(grown.frames, grown.frames[1:], strict=False))

