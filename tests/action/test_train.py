"""Training and testing TSM on a tiny generated export (real webm videos, real Parquet, CPU, 32 px)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from v2c_data import schema
from v2c_data.action import ActionError
from v2c_data.action.data import ExportClips, collate_clips, resolve_videos
from v2c_data.action.test import run_action_test
from v2c_data.action.train import TrainConfig, TrainError, train_action
from v2c_data.cli import cli
from v2c_data.export import ExportError, load_export, write_manifest
from v2c_data.video import write_video
from v2c_data.workspace import Workspace, read_parquet

# Two classes told apart by colour and by direction of motion: push = red blob to the right,
# pull = blue blob to the left. 10 frames of 40x56 at 12 fps.
MOTION = {"push": (1, (0, 0, 230)), "pull": (-1, (230, 0, 0))}
TINY = TrainConfig(epochs=4, batch_size=4, num_segments=2, crop_size=32, workers=0, lr=0.05)


def blob_video(path: Path, action: str, seed: int) -> str:
    """Write a moving-blob webm for ``action`` and return its path."""
    direction, colour = MOTION[action]
    rng = np.random.default_rng(seed)
    frames = np.full((10, 40, 56, 3), 40, dtype=np.uint8)
    start = 14 + int(rng.integers(-4, 5))
    for t in range(10):
        x = start + direction * 3 * t + 14 * (direction < 0)
        frames[t, 12:28, max(0, x) : x + 12] = colour
    return str(write_video(path, frames, fps=12))


def export_rows(root: Path, split: str, per_class: int, seed: int) -> list[dict]:
    rows = []
    for action in MOTION:
        for i in range(per_class):
            clip = f"{split}-{action}-{i}"
            path = blob_video(root / "videos" / f"{clip}.webm", action, seed + 31 * i + len(action))
            rows.append({"clip_id": f"ssv2:{clip}", "video_path": str(Path(path).relative_to(root)),
                         "split": split, "action": action, "action_id": schema.PRIMITIVES.index(action),
                         "object": "block", "command": f"{action} block", "object_set": "novel",
                         "provenance": "label"})
    return rows


def write_split(export_dir: Path, split: str, rows: list[dict]) -> None:
    """Write one split and (re)write the manifest over the splits there, as `v2c export` would."""
    pq.write_table(schema.from_rows(rows, schema.EXPORT, split), export_dir / f"{split}.parquet")
    present = {p.stem: pq.read_metadata(p).num_rows for p in export_dir.glob("*.parquet")}
    write_manifest(export_dir, export_dir.name, present)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One intra-op thread: on a shared CPU, OpenMP threads waiting for each other cost more than they give."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny_export(one_thread, tmp_path_factory) -> Path:
    """WS/exports/tiny/{train,test}.parquet: train has 1 clip per class, test 2; each has a missing and
    an undecodable video."""
    ws = Workspace.create(tmp_path_factory.mktemp("ws")).root
    export_dir = ws / "exports" / "tiny"
    export_dir.mkdir(parents=True)
    (ws / "videos").mkdir()
    (ws / "videos" / "corrupt.webm").write_bytes(b"not a video")
    for split, per_class, seed in (("train", 1, 0), ("test", 2, 1000)):
        rows = export_rows(ws, split, per_class, seed)
        bad = dict(rows[0], clip_id=f"ssv2:{split}-missing", video_path="videos/missing.webm")
        corrupt = dict(rows[0], clip_id=f"ssv2:{split}-corrupt", video_path="videos/corrupt.webm")
        write_split(export_dir, split, rows + [bad, corrupt])
    return export_dir


@pytest.fixture(scope="module")
def trained_run(one_thread, tiny_export, tmp_path_factory):
    """Four epochs of one step each (the two readable clips in one batch, the two bad ones skipped)."""
    return train_action(tiny_export, tmp_path_factory.mktemp("run"), TINY)


def test_training_lowers_the_loss_and_skips_bad_clips(trained_run):
    losses = [epoch[0] for epoch in trained_run.epoch_losses]
    assert [len(e) for e in trained_run.epoch_losses] == [1, 1, 1, 1]
    assert losses[-1] < losses[0] - 0.3, losses
    assert trained_run.num_bad_clips == 2 * 4  # the missing and the corrupt video, every epoch
    summary = (trained_run.run_dir / "train.json").read_text()
    assert '"epochs_done": 4' in summary and '"num_bad_clips": 8' in summary


def test_resume_gives_identical_next_step_loss(trained_run, tiny_export, tmp_path):
    run_dir = tmp_path / "resumed"
    first = train_action(tiny_export, run_dir, replace(TINY, epochs=1))
    assert first.epoch_losses == trained_run.epoch_losses[:1]  # epoch 0 has the same lr whatever the length
    resumed = train_action(tiny_export, run_dir, TINY)
    assert resumed.resumed_from_epoch == 1
    assert resumed.epoch_losses == trained_run.epoch_losses  # bit-identical after the resume
    again = train_action(tiny_export, run_dir, TINY)  # a finished run is not trained again
    assert again.epoch_losses == resumed.epoch_losses and again.epochs_done == 4


def test_resume_refuses_another_model_shape(trained_run, tiny_export):
    with pytest.raises(TrainError, match="trained with num_segments=2, this run asks for 3"):
        train_action(tiny_export, trained_run.run_dir, replace(TINY, num_segments=3))


def test_no_readable_video_stops_with_the_reason(tiny_export, tmp_path):
    rows = load_export(tiny_export, "train").to_pylist()
    Workspace.create(tmp_path)
    export_dir = tmp_path / "exports" / "moved"
    export_dir.mkdir(parents=True)
    write_split(export_dir, "train", rows)  # relative paths that do not exist beside this export
    with pytest.raises(TrainError, match=r"train.parquet: none of its 4 videos could be read \(clip ssv2:train-"):
        train_action(export_dir, tmp_path / "run", TINY)
    assert not (tmp_path / "run" / "last.pt").exists()


def test_missing_or_changed_train_split_names_the_file(tiny_export, tmp_path):
    with pytest.raises(ExportError, match=r"not an export folder \(no manifest.json\)"):
        train_action(tmp_path, tmp_path / "run", TINY)
    copy = tmp_path / "ws" / "exports" / "tiny"
    shutil.copytree(tiny_export.parent.parent, tmp_path / "ws")
    (copy / "train.parquet").unlink()
    with pytest.raises(ExportError, match=r"tiny/train.parquet: missing from the export"):
        train_action(copy, tmp_path / "run", TINY)
    assert not (tmp_path / "run" / "last.pt").exists()


def test_an_export_moved_out_of_its_workspace_needs_video_root(tiny_export, tmp_path):
    alone = tmp_path / "alone"
    shutil.copytree(tiny_export, alone)
    paths = load_export(alone, "train").column("video_path").to_pylist()
    with pytest.raises(ActionError, match=r"alone: this export is not inside its workspace .* give --video-root"):
        resolve_videos(alone, paths)
    found = resolve_videos(alone, paths, video_root=tiny_export.parent.parent)
    assert found[0] == str(tiny_export.parent.parent / paths[0]) and Path(found[0]).is_file()


def test_dataset_items_and_bad_videos(tiny_export):
    table = load_export(tiny_export, "test")
    paths = resolve_videos(tiny_export, table.column("video_path").to_pylist())
    labels = table.column("action_id").to_pylist()
    train_set = ExportClips(paths, labels, num_segments=4, crop_size=32, train=True)
    frames, label, index, error = train_set[0]
    assert frames.shape == (4, 3, 32, 32) and label == labels[0] and index == 0 and error is None
    test_set = ExportClips(paths, labels, num_segments=4, crop_size=32, train=False, num_crops=3, num_clips=2)
    assert test_set[1][0].shape == (6, 4, 3, 32, 32)
    batch = collate_clips([test_set[i] for i in range(len(test_set))])
    assert batch.frames.shape[0] == len(test_set) - 2
    assert [reason.split(": ", 1)[1] for _, reason in batch.bad] == [
        "video file not found", "not a video (no known container signature)"]  # video.read_frames (PyAV)
    train_set.set_epoch(1)
    assert not torch.equal(train_set[0][0], frames)  # another epoch, another random view


def test_action_test_writes_topk_predictions(trained_run, tiny_export, tmp_path):
    out = tmp_path / "preds.parquet"
    report = run_action_test(trained_run.checkpoint, tiny_export, out=out, num_clips=2, batch_size=3, workers=2)
    table = read_parquet(out, schema.ACTION_PREDICTIONS)
    assert table.num_rows == 4 and set(table.column("split").to_pylist()) == {"test"}
    for row in table.to_pylist():
        scores = [t["score"] for t in row["action_topk"]]
        assert len(scores) == 5 and scores == sorted(scores, reverse=True)
        assert row["action"] == row["action_topk"][0]["action"] and row["action_score"] == scores[0]
        assert schema.PRIMITIVES[row["action_id"]] == row["action"]
    metrics = report.metrics["test"]
    assert metrics["n"] == 4 and metrics["skipped"] == 2 and 0 <= metrics["top1"] <= metrics["top5"] <= 1
    assert report.metrics_path.exists()
    # `v2c evaluate` reads the same file and agrees on top-1 / top-5 over the predicted clips.
    from v2c_data.evaluate import action_metrics, load_predictions

    predictions = load_predictions(out)
    export = load_export(tiny_export, "test")
    truth = dict(zip(export.column("clip_id").to_pylist(), export.column("action").to_pylist(), strict=True))
    theirs = action_metrics([truth[c] for c in predictions["clip_id"]], list(predictions["topk"]))
    assert theirs["top1"] == pytest.approx(metrics["top1"]) and theirs["top5"] == pytest.approx(metrics["top5"])


def test_action_test_reuses_its_parts(trained_run, tiny_export, tmp_path):
    out = tmp_path / "preds.parquet"
    run_action_test(trained_run.checkpoint, tiny_export, out=out, num_crops=1, workers=0, chunk_size=2)
    parts = sorted((tmp_path / ".preds.parquet.parts").glob("test-*.parquet"))
    assert len(parts) == 3  # 6 test rows in chunks of 2; one chunk holds the 2 bad videos (an empty part)
    # A part already there is read, not predicted again: mark one and see the mark come through.
    marked = read_parquet(parts[0], schema.ACTION_PREDICTIONS).to_pylist()
    marked[0]["action_score"] = 0.125
    pq.write_table(schema.from_rows(marked, schema.ACTION_PREDICTIONS, "part"), parts[0])
    parts[1].unlink()  # as if interrupted before this chunk
    report = run_action_test(trained_run.checkpoint, tiny_export, out=out, num_crops=1, workers=0, chunk_size=2)
    scores = dict(zip(*read_parquet(out, schema.ACTION_PREDICTIONS).select(["clip_id", "action_score"]).to_pydict()
                      .values(), strict=True))
    assert scores[marked[0]["clip_id"]] == 0.125 and len(scores) == 4 and report.metrics["test"]["skipped"] == 2
    # Other settings: the parts are dropped and everything is predicted again.
    run_action_test(trained_run.checkpoint, tiny_export, out=out, num_crops=3, workers=0, chunk_size=2)
    assert read_parquet(out, schema.ACTION_PREDICTIONS).to_pylist()[0]["action_score"] != 0.125


def test_cli_train_and_test_action(tiny_export, tmp_path):
    runner = CliRunner()
    run_dir = tmp_path / "run"
    result = runner.invoke(cli, ["train", str(tiny_export), "--out", str(run_dir), "--epochs", "1",
                                 "--batch-size", "4", "--segments", "2", "--crop-size", "32", "--workers", "0"])
    assert result.exit_code == 0, result.output
    assert "no ImageNet weights" in result.output and "trained 1/1 epochs" in result.output
    assert "skipping clip ssv2:train-missing" in result.output
    out = tmp_path / "preds.parquet"
    result = runner.invoke(cli, ["test-action", str(run_dir / "last.pt"), str(tiny_export), "--out", str(out),
                                 "--crops", "1", "--workers", "0"])
    assert result.exit_code == 0, result.output
    assert re.search(r"test: top-1 [01]\.\d{3}  top-5 [01]\.\d{3}  \(n=4, skipped 2\)", result.output)  # fractions
    assert pq.read_table(out).num_rows == 4


def test_cli_refuses_a_missing_pretrained_file(tiny_export, tmp_path):
    result = CliRunner().invoke(cli, ["train", str(tiny_export), "--out", str(tmp_path / "r"),
                                      "--pretrained", str(tmp_path / "nope.pth")])
    assert result.exit_code == 2 and "nope.pth" in result.output


@pytest.mark.parametrize("content", [pytest.param(b"hi\n", id="short-text"), pytest.param(b"", id="empty"),
                                     pytest.param(b"PK\x03\x04 broken zip", id="broken-zip")])
def test_unreadable_checkpoint_is_one_line_naming_it(tiny_export, tmp_path, content, capsys):
    from v2c_data.cli import main

    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    with pytest.raises(SystemExit) as exit_info:
        main(["test-action", str(bad), str(tiny_export)])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "bad.pt: cannot read as a PyTorch weights file" in err and "Traceback" not in err
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(content)
    with pytest.raises(TrainError, match=r"cannot resume: .*last.pt: cannot read as a PyTorch weights file"):
        train_action(tiny_export, tmp_path / "run", TINY)


def test_core_cli_import_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, v2c_data.cli; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_copy_of_export_keeps_relative_paths(tiny_export, tmp_path):
    # A workspace moved elsewhere still resolves its export's relative video paths.
    moved = tmp_path / "ws"
    shutil.copytree(tiny_export.parent.parent, moved)
    table = load_export(moved / "exports" / "tiny", "train")
    paths = resolve_videos(moved / "exports" / "tiny", table.column("video_path").to_pylist())
    assert all(p.startswith(str(moved)) for p in paths)


def test_sample_workspace_export_feeds_the_action_model(sample_workspace, tmp_path):
    # The real chain: SSv2-format sample -> build -> export -> decode -> predict -> predictions Parquet.
    from v2c_data.action.model import TSM
    from v2c_data.export import export_workspace

    export_dir = export_workspace(sample_workspace, "v1").path
    train = load_export(export_dir, "train")
    paths = resolve_videos(export_dir, train.column("video_path").to_pylist())
    dataset = ExportClips(paths, train.column("action_id").to_pylist(), num_segments=2, crop_size=32, train=True)
    frames, _, _, error = dataset[0]
    assert error is None and frames.shape == (2, 3, 32, 32)
    weights = tmp_path / "tsm.pth"
    torch.save(TSM(num_segments=2).state_dict(), weights)
    report = run_action_test(weights, export_dir, splits=("test",), num_crops=1, num_segments=2, crop_size=32,
                             workers=0, batch_size=16)
    test = load_export(export_dir, "test")
    assert report.metrics["test"]["n"] + report.metrics["test"]["skipped"] == test.num_rows
    assert read_parquet(report.predictions_path, schema.ACTION_PREDICTIONS).num_rows == report.metrics["test"]["n"]
    # A workspace instead of an export: its clips, the unlabelled ones too (predicted, not scored).
    result = CliRunner().invoke(cli, ["test-action", str(weights), str(sample_workspace.root), "--split", "test",
                                      "--split", "unlabelled", "--segments", "2", "--crop-size", "32", "--crops", "1",
                                      "--workers", "0", "--batch-size", "16", "--out", str(tmp_path / "ws.parquet")])
    assert result.exit_code == 0, result.output
    predicted = read_parquet(tmp_path / "ws.parquet", schema.ACTION_PREDICTIONS)
    clips = sample_workspace.load_clips().to_pandas()
    unlabelled = set(clips.loc[clips["split"] == "unlabelled", "clip_id"])
    assert unlabelled and unlabelled <= set(predicted.column("clip_id").to_pylist())
    assert "unlabelled: top-1 -  top-5 -  (n=0" in result.output


def test_sizes_batchnorm_cannot_train_are_one_line(tiny_export, tmp_path):
    result = CliRunner().invoke(cli, ["train", str(tiny_export), "--out", str(tmp_path / "r"), "--epochs", "1",
                                      "--batch-size", "1", "--segments", "1", "--crop-size", "32", "--workers", "0"])
    assert result.exit_code == 1 and isinstance(result.exception, TrainError)
    assert "use --batch-size 2 or more, --segments 2 or more, or --crop-size 64 or more" in str(result.exception)
    # batch 2 of 1 segment at 32 px trains; a batch left with one readable clip is skipped, not a crash
    report = train_action(tiny_export, tmp_path / "r2", TrainConfig(epochs=1, batch_size=2, num_segments=1,
                                                                    crop_size=32, workers=0))  # fmt: skip
    assert report.epochs_done == 1 and report.epoch_losses[0]


def test_train_without_torch_names_the_extra_in_one_line(tiny_export, tmp_path):
    code = ("import sys; sys.modules['torch'] = None  # as in the core install (`make demo`): no torch\n"
            "from v2c_data.cli import main; main(sys.argv[1:])")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code, "train", str(tiny_export), "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip().splitlines() == [
        "error: `v2c train` needs torch, which the core install leaves out; install the extra: "
        "pip install 'v2c-data[models]' (or `make test`, which installs it)"]
