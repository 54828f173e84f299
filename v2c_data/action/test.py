"""Action testing beside the model: a TSM checkpoint over an export's (or a workspace's) clips.

Testing takes 3 crops (left, centre, right at full height) x 1 or 2 clips (segment centres, and also
segment starts), averages the views' scores, and writes ``schema.ACTION_PREDICTIONS`` with the top-5;
top-1 / top-5 come from :func:`v2c_data.evaluate.topk_accuracy`, the one top-k rule of ``v2c test-action``
and ``v2c evaluate``. The clips dataset and loader here also feed training (:mod:`v2c_data.train`).

Videos are found by :meth:`Workspace.resolve_video` (an export's workspace is ``EXPORT_DIR/../..``), with
``video_root`` as the override. A clip whose video is missing or undecodable is skipped and counted.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from rich.console import Console
from rich.markup import escape
from rich.progress import Progress
from torch.utils.data import DataLoader, Dataset, Subset

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.evaluate import topk_accuracy
from v2c_data.export import load_export, workspace_of_export
from v2c_data.pipeline.action import (
    TSM,
    eval_crops,
    load_tsm_state,
    load_weights_file,
    normalize,
    read_torch_file,
    segment_indices,
    to_tensor,
    train_crop,
)
from v2c_data.run import Executor
from v2c_data.video import read_frames
from v2c_data.workspace import Workspace, read_parquet, resolve_under, write_json_atomic, write_parquet_atomic

TOP_K = 5
EXPORT_TEST_SPLITS = ("test", "test_novel", "self")
WORKSPACE_TEST_SPLITS = ("test", "test_novel", "self", "unlabelled")


class ActionError(V2CError):
    """An export, a workspace or a checkpoint cannot be used for the action model."""


@dataclass
class ActionTestReport:
    """What :func:`run_action_test` did: metrics per split (n, top1, top5, skipped) and the files written."""

    predictions_path: Path
    metrics_path: Path
    metrics: dict[str, dict[str, float | int]]


class Batch(NamedTuple):
    """A collated batch: ``frames`` ``(B, [views,] T, 3, H, W)`` or None, and the clips that failed."""

    frames: torch.Tensor | None
    labels: torch.Tensor
    indices: torch.Tensor
    bad: list[tuple[int, str]]


# ---- reading clips ---------------------------------------------------------------------------------
def is_workspace(path: Path) -> bool:
    """Whether ``path`` is a workspace (has ``clips.parquet``) rather than an export folder."""
    return (Path(path) / "clips.parquet").is_file()


def load_test_split(source: Path, split: str) -> pa.Table:
    """``clip_id, video_path, action_id`` of one split of an export folder, or of a workspace's clips
    (its ``primitive`` as the label, null for unlabelled clips): what :func:`run_action_test` predicts."""
    if not is_workspace(source):
        return load_export(source, split).select(["clip_id", "video_path", "action_id"])
    clips = Workspace.open(source).load_clips()
    clips = clips.filter(pc.equal(clips["split"], split))
    ids = [None if p is None else schema.PRIMITIVES.index(p) for p in clips["primitive"].to_pylist()]
    return pa.table({"clip_id": clips["clip_id"], "video_path": clips["video_path"],
                     "action_id": pa.array(ids, pa.int32())})  # fmt: skip


def resolve_videos(source: Path, paths: list[str | None], video_root: str | Path | None = None) -> list[str | None]:
    """Video files of stored ``video_path`` values of a workspace or of an export inside one
    (:meth:`Workspace.resolve_video`; ``video_root`` overrides the root of relative paths)."""
    source = Path(source)
    ws = Workspace.open(source) if is_workspace(source) else workspace_of_export(source)
    if ws is None:
        if video_root is None and any(p and not Path(p).is_absolute() for p in paths):
            raise ActionError(f"{source}: this export is not inside its workspace (no ../../workspace.json), so its "
                              f"relative video paths have no root; give --video-root WORKSPACE")  # fmt: skip
        return [None if p is None else str(resolve_under(p, Path(video_root or "."))) for p in paths]
    return [None if p is None else str(ws.resolve_video(p, video_root)) for p in paths]


class ExportClips(Dataset):
    """The clips of one export split as TSM input; decoding (OpenCV) happens in the DataLoader workers.

    Train items are one view ``(T, 3, crop, crop)`` (a random frame per segment, one random multi-scale
    crop, no flip); test items are ``(clips * crops, T, 3, crop, crop)``. Not a frame cache: every item
    decodes its video again. Each item's randomness comes from ``(seed, epoch, index)``, so a resumed
    run sees the same views. An item whose video cannot be read comes back with ``None`` frames and the
    reason (see :func:`collate_clips`).
    """

    def __init__(
        self,
        video_paths: list[str | None],
        labels: list[int | None],
        *,
        num_segments: int,
        crop_size: int,
        train: bool,
        num_crops: int = 3,
        num_clips: int = 1,
        seed: int = 0,
    ) -> None:
        if num_clips not in (1, 2):
            raise ValueError(f"ExportClips: num_clips {num_clips}, expected 1 (centres) or 2 (+ starts)")
        self.video_paths = video_paths
        self.labels = [-1 if label is None else int(label) for label in labels]
        self.num_segments = num_segments
        self.crop_size = crop_size
        self.train = train
        self.num_crops = num_crops
        self.num_clips = num_clips
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch whose random views the next iteration draws."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.video_paths)

    def __getitem__(self, index: int) -> tuple[torch.Tensor | None, int, int, str | None]:
        path = self.video_paths[index]
        if path is None:
            return None, self.labels[index], index, "no video_path"
        if not Path(path).is_file():
            return None, self.labels[index], index, f"{path}: video file not found"
        try:
            return self._views(read_frames(path), index), self.labels[index], index, None
        except (OSError, cv2.error) as err:  # undecodable, or frames OpenCV cannot resize
            return None, self.labels[index], index, str(err).strip()

    def _views(self, video: np.ndarray, index: int) -> torch.Tensor:
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            picked = video[segment_indices(len(video), self.num_segments, "random", rng)]
            return to_tensor(train_crop(picked, self.crop_size, rng))
        modes = ("centre", "start")[: self.num_clips]
        views = [
            eval_crops(video[segment_indices(len(video), self.num_segments, mode)], self.crop_size, self.num_crops)
            for mode in modes
        ]
        return to_tensor(np.concatenate(views))


def collate_clips(items: list[tuple[torch.Tensor | None, int, int, str | None]]) -> Batch:
    """Stack the readable items; list the unreadable ones as ``(index, reason)``."""
    good = [item for item in items if item[0] is not None]
    return Batch(
        frames=torch.stack([item[0] for item in good]) if good else None,
        labels=torch.tensor([item[1] for item in good], dtype=torch.long),
        indices=torch.tensor([item[2] for item in good], dtype=torch.long),
        bad=[(item[2], item[3]) for item in items if item[0] is None],
    )


def _init_worker(_: int) -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def make_loader(
    dataset: ExportClips, batch_size: int, workers: int, shuffle_seed: int | None, device: torch.device
) -> DataLoader:
    generator = torch.Generator().manual_seed(shuffle_seed) if shuffle_seed is not None else None
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle_seed is not None,
        generator=generator,
        num_workers=workers,
        collate_fn=collate_clips,
        worker_init_fn=_init_worker,
        pin_memory=device.type == "cuda",
        # Forked workers deadlock when the parent already runs OpenMP/OpenCV threads (as a server or a
        # test session does); spawned ones start clean.
        multiprocessing_context="spawn" if workers > 0 else None,
    )


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU; anything else as given."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ActionError(f"device {name!r}: CUDA is not available here (use --device cpu or auto)")
    return device



def warn_bad(bad: list[tuple[int, str]], clip_ids: list[str], console: Console) -> int:
    for index, reason in bad:
        console.print(
            f"[yellow]warning:[/yellow] skipping clip {escape(clip_ids[index])}: {escape(reason)}",
            highlight=False,
            soft_wrap=True,
        )
    return len(bad)


# ---- testing ---------------------------------------------------------------------------------------
def load_model(checkpoint: str | Path, num_segments: int | None = None) -> tuple[TSM, dict]:
    """A TSM from our ``last.pt`` or a reference checkpoint, and the training config it carries (or {}).

    ``num_segments`` overrides the checkpoint's (reference checkpoints do not record it: default 8).
    """
    checkpoint = Path(checkpoint)
    loaded = read_torch_file(checkpoint)
    if isinstance(loaded, dict) and loaded.get("format") == "v2c-tsm":
        config, state = loaded["config"], loaded["model"]
    else:
        config, state = {}, load_weights_file(checkpoint)
    model = TSM(num_segments=num_segments or config.get("num_segments", 8), dropout=config.get("dropout", 0.5))
    load_tsm_state(model, state, str(checkpoint))
    return model, config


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
        splits = tuple(s for s in EXPORT_TEST_SPLITS if (source / f"{s}.parquet").exists())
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
    """n, top1, top5 (percent; None without labelled clips) of ``rows`` over the labelled clips of ``table``."""
    truth = dict(zip(table.column("clip_id").to_pylist(), table.column("action_id").to_pylist(), strict=True))
    labelled = [(schema.PRIMITIVES[truth[r["clip_id"]]], [t["action"] for t in r["action_topk"]])
                for r in rows if truth.get(r["clip_id"]) is not None]  # fmt: skip
    accuracy = topk_accuracy([t for t, _ in labelled], [k for _, k in labelled])
    return {"n": len(labelled), **{k: None if v is None else 100.0 * v for k, v in accuracy.items()}}
