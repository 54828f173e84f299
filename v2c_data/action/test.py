"""Action testing: a TSM checkpoint over an export's (or a workspace's) clips (``v2c test-action``).

Testing takes 3 crops (left, centre, right at full height) x 1 or 2 clips (segment centres, and also
segment starts), averages the views' scores, and writes ``schema.ACTION_PREDICTIONS`` with the top-5;
top-1 / top-5 come from :func:`.topk.topk_accuracy`, the one top-k rule of ``v2c test-action`` and
``v2c evaluate`` (fractions, as ``v2c evaluate`` prints them). The clips come from :mod:`.data`.

Videos are found by :meth:`Workspace.resolve_video` (an export's workspace is ``EXPORT_DIR/../..``), with
``video_root`` as the override. A clip whose video is missing or undecodable is skipped and counted.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import torch
from rich.console import Console
from rich.progress import Progress
from torch.utils.data import Subset

from v2c_data import schema
from v2c_data.action import ActionError
from v2c_data.action.data import (
    Batch,
    ExportClips,
    collate_clips,
    is_workspace,
    load_test_split,
    make_loader,
    normalize,
    resolve_videos,
    warn_bad,
)
from v2c_data.action.model import TSM, load_model, resolve_device
from v2c_data.action.topk import TOP_K, topk_accuracy
from v2c_data.export_format import export_splits
from v2c_data.run import Executor
from v2c_data.workspace import Workspace, read_parquet, write_json_atomic, write_parquet_atomic

EXPORT_TEST_SPLITS = ("test", "test_novel", "self")
WORKSPACE_TEST_SPLITS = ("test", "test_novel", "self", "unlabelled")


@dataclass
class ActionTestReport:
    """What :func:`run_action_test` did: metrics per split (n, top1, top5, skipped) and the files written."""

    predictions_path: Path
    metrics_path: Path
    metrics: dict[str, dict[str, float | int]]


# ---- testing ---------------------------------------------------------------------------------------
def run_action_test(
    checkpoint: str | Path,
    export_dir: str | Path,
    *,
    out: str | Path | None = None,
    splits: tuple[str, ...] | None = None,
    num_crops: int = 3,
    num_clips: int = 1,
    batch_size: int = 8,
    workers: int = 4,
    num_segments: int | None = None,
    crop_size: int | None = None,
    device: str = "auto",
    video_root: str | Path | None = None,
    chunk_size: int = 512,
    console: Console | None = None,
    executor: str = "local",
    ray_address: str | None = None,
) -> ActionTestReport:
    """Predict every clip of ``splits`` of an export folder or a workspace, and score the labelled ones.

    ``export_dir`` is an export folder (default splits: the test, test_novel and self files present) or a
    workspace (its clips.parquet; default splits: test, test_novel, self, unlabelled), which gives action
    predictions for clips that have no label yet, for ``v2c predict --action``.
    Writes ``out`` (default ``CHECKPOINT_DIR/action_predictions.parquet``, ``schema.ACTION_PREDICTIONS``)
    and its metrics beside it (``.json``): per split n, top1, top5 (over labelled clips) and skipped.
    Every ``chunk_size`` clips are kept in ``.OUT.parts/``, so an interrupted run resumes and a rerun with the
    same checkpoint and settings reads them instead of predicting again. With ``executor="ray"`` the clips are
    decoded in Ray Data tasks (``workers`` at a time, default the cluster's CPUs) and the model runs in an actor
    (one per GPU when the cluster has GPUs) in batches of ``batch_size``; the parts are the same.
    """
    console = console or Console(stderr=True)
    checkpoint, export_dir = Path(checkpoint), Path(export_dir)
    out = Path(out) if out is not None else checkpoint.parent / "action_predictions.parquet"
    Executor(executor, ray_address=ray_address)  # a wrong --executor / --ray-address is refused first
    model, config = load_model(checkpoint, num_segments)
    torch_device = resolve_device(device)
    model.to(torch_device).eval()
    crop_size = crop_size or config.get("crop_size", 224)
    splits = splits or _default_test_splits(export_dir)
    parts_dir = _parts_dir(out, checkpoint, {"num_crops": num_crops, "num_clips": num_clips,
                                             "crop_size": crop_size, "num_segments": model.num_segments},
                           console)  # fmt: skip
    rows: list[dict] = []
    metrics: dict[str, dict[str, float | int]] = {}
    for split in splits:
        table = load_test_split(export_dir, split)
        split_rows, skipped = _predict_split(
            model,
            table,
            export_dir,
            split,
            parts_dir=parts_dir,
            chunk_size=chunk_size,
            num_crops=num_crops,
            num_clips=num_clips,
            batch_size=batch_size,
            workers=workers,
            crop_size=crop_size,
            device=torch_device,
            video_root=video_root,
            console=console,
            on_ray=(Executor("ray", workers or None, ray_address), checkpoint, device) if executor == "ray" else None,
        )
        rows.extend(split_rows)
        metrics[split] = _split_accuracy(split_rows, table) | {"skipped": skipped}
    write_parquet_atomic(out, schema.from_rows(rows, schema.ACTION_PREDICTIONS, str(out)), schema.ACTION_PREDICTIONS)
    metrics_path = out.with_suffix(".json")
    write_json_atomic(
        metrics_path,
        {
            "checkpoint": str(checkpoint),
            "export": str(export_dir),
            "num_crops": num_crops,
            "num_clips": num_clips,
            "splits": metrics,
        },
    )
    return ActionTestReport(out, metrics_path, metrics)


def _parts_dir(out: Path, checkpoint: Path, settings: dict, console: Console) -> Path:
    """``.OUT.parts/`` for these settings; parts made from another checkpoint or settings are removed."""
    parts_dir = out.with_name(f".{out.name}.parts")
    stat = checkpoint.stat()
    settings = settings | {"checkpoint": str(checkpoint.resolve()), "checkpoint_size": stat.st_size,
                           "checkpoint_mtime_ns": stat.st_mtime_ns}  # fmt: skip
    settings_path = parts_dir / "settings.json"
    if settings_path.exists() and json.loads(settings_path.read_text(encoding="utf-8")) != settings:
        console.print(f"{parts_dir}: made with another checkpoint or settings; predicting again")
        shutil.rmtree(parts_dir)
    if not settings_path.exists():
        write_json_atomic(settings_path, settings)
    return parts_dir


def _default_test_splits(source: Path) -> tuple[str, ...]:
    if is_workspace(source):
        present = set(Workspace.open(source).load_clips().column("split").to_pylist())
        splits = tuple(s for s in WORKSPACE_TEST_SPLITS if s in present)
    else:
        splits = tuple(s for s in export_splits(source) if s in EXPORT_TEST_SPLITS)
    if not splits:
        raise ActionError(f"{source}: no {', '.join(WORKSPACE_TEST_SPLITS)} clips (workspace) or "
                         f"{', '.join(s + '.parquet' for s in EXPORT_TEST_SPLITS)} (export) to test on")  # fmt: skip
    return splits


def _predict_split(
    model: TSM,
    table: pa.Table,
    export_dir: Path,
    split: str,
    *,
    parts_dir: Path,
    chunk_size: int,
    num_crops: int,
    num_clips: int,
    batch_size: int,
    workers: int,
    crop_size: int,
    device: torch.device,
    video_root: str | Path | None,
    console: Console,
    on_ray: tuple | None = None,
) -> tuple[list[dict], int]:
    """Rows of ``split``'s readable clips and the number skipped; chunks already in ``parts_dir`` are reused."""
    clip_ids = table.column("clip_id").to_pylist()
    dataset = ExportClips(
        resolve_videos(export_dir, table.column("video_path").to_pylist(), video_root),
        table.column("action_id").to_pylist(),
        num_segments=model.num_segments,
        crop_size=crop_size,
        train=False,
        num_crops=num_crops,
        num_clips=num_clips,
    )
    key = hashlib.sha256("\n".join(clip_ids).encode()).hexdigest()[:12]  # a changed split gets new parts
    rows: list[dict] = []
    skipped = 0
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(f"testing {split}", total=table.num_rows)
        for number, start in enumerate(range(0, len(dataset), chunk_size)):
            indices = range(start, min(start + chunk_size, len(dataset)))
            part = parts_dir / f"{split}-{key}-{number:06d}.parquet"
            if part.exists():
                chunk = read_parquet(part, schema.ACTION_PREDICTIONS).to_pylist()
            elif on_ray is not None:
                chunk = _predict_chunk_on_ray(dataset, indices, clip_ids, split, batch_size, on_ray, console)
                progress.advance(task, len(indices))
                write_parquet_atomic(part, schema.from_rows(chunk, schema.ACTION_PREDICTIONS, str(part)),
                                     schema.ACTION_PREDICTIONS)  # fmt: skip
            else:
                loader = make_loader(Subset(dataset, indices), batch_size, workers, None, device)
                chunk = []
                for batch in loader:
                    skipped_now = warn_bad(batch.bad, clip_ids, console)
                    if batch.frames is not None:
                        chunk += _predict_batch(model, batch, [clip_ids[i] for i in batch.indices.tolist()], split,
                                                device)  # fmt: skip
                    progress.advance(task, skipped_now + len(batch.indices))
                write_parquet_atomic(part, schema.from_rows(chunk, schema.ACTION_PREDICTIONS, str(part)),
                                     schema.ACTION_PREDICTIONS)  # fmt: skip
            progress.update(task, completed=indices.stop)
            rows += chunk
            skipped += len(indices) - len(chunk)
    return rows, skipped


TEST_TIMEOUT_S = 300.0  # seconds one clip may take to decode on Ray (as predict's and ingest's default)


def _test_views(path: str | None, label: int, index: int, options: dict) -> tuple:
    """One clip's test views, as :class:`ExportClips` gives them (a Ray task of ``v2c test-action``)."""
    frames, label, _, bad = ExportClips([path], [label], train=False, **options)[0]
    return frames, label, index, bad


class TSMStage:
    """The TSM as a model stage (a Ray actor, loaded once): the top-5 row of each item of a batch of views, or the
    reason an unreadable item could not be read."""

    def __init__(self, checkpoint: str, num_segments: int, device: str, split: str, clip_ids: list[str]):
        torch.set_num_threads(1)
        self.model, _ = load_model(checkpoint, num_segments)
        self.device = resolve_device(device)
        self.model.to(self.device).eval()
        self.split, self.clip_ids = split, clip_ids

    def __call__(self, items: list[tuple]) -> list[dict | str]:
        batch = collate_clips(items)
        if batch.frames is None:
            return [item[3] for item in items]
        ids = batch.indices.tolist()
        rows = dict(zip(ids, _predict_batch(self.model, batch, [self.clip_ids[i] for i in ids], self.split,
                                            self.device), strict=True))  # fmt: skip
        return [rows.get(item[2], item[3]) for item in items]  # a row, or why the clip could not be read


def _predict_chunk_on_ray(dataset: ExportClips, indices: range, clip_ids: list[str], split: str, batch_size: int,
                          on_ray: tuple, console: Console) -> list[dict]:  # fmt: skip
    """One chunk on Ray: decode tasks, then the TSM actor; rows in clip order, unreadable clips warned and skipped."""
    from v2c_data.run import ModelStage, map_items

    executor, checkpoint, device = on_ray
    options = {"num_segments": dataset.num_segments, "crop_size": dataset.crop_size, "num_crops": dataset.num_crops,
               "num_clips": dataset.num_clips}  # fmt: skip
    tasks = [(dataset.video_paths[i], dataset.labels[i], i, options) for i in indices]
    stage = ModelStage("tsm", TSMStage, (str(checkpoint), dataset.num_segments, device, split, clip_ids), batch_size)
    found: dict[int, dict] = {}
    for position, row in map_items(_test_views, tasks, executor, timeout_s=TEST_TIMEOUT_S, models=[stage],
                                   stage="decode"):  # fmt: skip
        index = tasks[position][2]
        if isinstance(row, dict):
            found[index] = row
        else:  # the reason, or the bad-input error of a task that timed out or crashed
            warn_bad([(index, str(row))], clip_ids, console)
    return [found[i] for i in indices if i in found]


@torch.no_grad()
def _predict_batch(model: TSM, batch: Batch, clip_ids: list[str], split: str, device: torch.device) -> list[dict]:
    """ACTION_PREDICTIONS rows of one batch: the views' logits averaged, softmaxed, top-5 best first."""
    frames = normalize(batch.frames.to(device, non_blocking=True))
    views = frames.shape[1]
    with torch.autocast(device.type, dtype=torch.float16, enabled=device.type == "cuda"):
        logits = model(frames.flatten(0, 1)).float()
    probs = logits.view(len(frames), views, -1).mean(dim=1).softmax(dim=1).cpu()
    scores, ids = probs.topk(min(TOP_K, probs.shape[1]), dim=1)
    rows = []
    for clip_id, top_scores, top_ids in zip(clip_ids, scores.tolist(), ids.tolist(), strict=True):
        topk = [{"action": schema.PRIMITIVES[i], "score": s} for i, s in zip(top_ids, top_scores, strict=True)]
        rows.append({"clip_id": clip_id, "split": split, "action": topk[0]["action"], "action_id": top_ids[0],
                     "action_score": top_scores[0], "action_topk": topk})  # fmt: skip
    return rows


def _split_accuracy(rows: list[dict], table: pa.Table) -> dict[str, float | int | None]:
    """n, top1, top5 (fractions, as ``v2c evaluate``; None without labelled clips) of ``rows`` over the labelled
    clips of ``table``."""
    truth = dict(zip(table.column("clip_id").to_pylist(), table.column("action_id").to_pylist(), strict=True))
    labelled = [(schema.PRIMITIVES[truth[r["clip_id"]]], [t["action"] for t in r["action_topk"]])
                for r in rows if truth.get(r["clip_id"]) is not None]  # fmt: skip
    accuracy = topk_accuracy([t for t, _ in labelled], [k for _, k in labelled])
    return {"n": len(labelled), **accuracy}
