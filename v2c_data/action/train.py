"""TSM training from an exported dataset (``exports/NAME/train.parquet``, read by :func:`export.load_export`).

Training follows the paper's recipe by default (SGD, momentum 0.9, lr 0.01 with cosine annealing over
50 epochs, batch 64, weight decay 5e-4, gradient-norm clipping at 20, dropout 0.5, 8 segments, 224 px),
with mixed precision on CUDA. Each epoch ends with ``RUN_DIR/last.pt`` (model, optimiser, scaler, RNG
states, loss history) and ``RUN_DIR/train.json``; rerunning the same command resumes after the last
finished epoch (and a larger ``epochs`` trains on).

Testing is :mod:`.test`; the clips and their views come from :mod:`.data`, the network from :mod:`.model`.

An export row reads like ``{"clip_id": "ssv2:78687", "video_path": "sources/ssv2/videos/78687.webm",
"split": "train", "action": "put", "action_id": 3, ...}``. Relative video paths are resolved against
``video_root`` when given, else the export's workspace (``EXPORT_DIR/../..``, :meth:`Workspace.resolve_video`). A clip
whose video is missing or undecodable is skipped with a warning and counted; it never stops an epoch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from rich.console import Console
from rich.progress import Progress
from torch.utils.data import DataLoader

from v2c_data.action import ActionError
from v2c_data.action.data import Batch, ExportClips, make_loader, normalize, resolve_videos, warn_bad
from v2c_data.action.model import (
    TSM,
    WeightsError,
    load_imagenet_backbone,
    load_tsm_state,
    read_torch_file,
    resolve_device,
)
from v2c_data.export_format import load_export
from v2c_data.workspace import atomic_path, write_json_atomic

CHECKPOINT_NAME = "last.pt"
NO_IMAGENET_MESSAGE = (
    "no ImageNet weights: training the backbone from random initialisation. The paper's results need "
    "them: pass --pretrained PATH, a torchvision resnet50 state dict (e.g. resnet50-11ad3fa6.pth), or put "
    "it in {hub}/checkpoints/. Nothing is downloaded."
)


class TrainError(ActionError):
    """An export or a checkpoint cannot be used for training."""


@dataclass(frozen=True)
class TrainConfig:
    """Options of :func:`train_action`; the defaults are the paper's recipe."""

    epochs: int = 50
    batch_size: int = 64
    lr: float = 0.01
    momentum: float = 0.9
    weight_decay: float = 5e-4
    clip_grad: float = 20.0  # max gradient L2 norm; lower clips more often (steadier, slower start)
    dropout: float = 0.5
    num_segments: int = 8
    crop_size: int = 224
    workers: int = 4
    seed: int = 0
    amp: bool = True  # mixed precision, CUDA only
    device: str = "auto"  # auto | cpu | cuda | cuda:N


@dataclass
class TrainReport:
    """What a :func:`train_action` call did; ``epoch_losses[e]`` lists epoch e's per-step losses."""

    run_dir: Path
    checkpoint: Path
    epochs_done: int
    resumed_from_epoch: int | None
    pretrained: str | None
    epoch_losses: list[list[float]] = field(default_factory=list)
    num_bad_clips: int = 0


# ---- training --------------------------------------------------------------------------------------
def find_local_imagenet_weights() -> Path | None:
    """A torchvision resnet50 ImageNet file already in the torch hub cache, if any (never downloads)."""
    found = sorted((Path(torch.hub.get_dir()) / "checkpoints").glob("resnet50-*.pth"))
    return found[-1] if found else None


def batchnorm_values(clips: int, num_segments: int, crop_size: int) -> int:
    """Values per channel the network's last BatchNorm sees for a batch of ``clips`` (its 1/32 feature map).
    Training needs at least 2: one clip of one frame at 32 px cannot train.

    >>> batchnorm_values(1, 1, 32), batchnorm_values(2, 1, 32), batchnorm_values(1, 1, 64)
    (1, 2, 4)
    """
    return clips * num_segments * math.ceil(crop_size / 32) ** 2


def cosine_lr(base_lr: float, epoch: int, epochs: int) -> float:
    """Cosine-annealed learning rate of ``epoch`` (0-based) out of ``epochs``, per epoch as the reference.

    >>> cosine_lr(0.01, 0, 50), round(cosine_lr(0.01, 25, 50), 6)
    (0.01, 0.005)
    """
    return 0.5 * base_lr * (1 + math.cos(math.pi * epoch / epochs))


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _save_checkpoint(path: Path, payload: dict) -> None:
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def train_action(
    export_dir: str | Path,
    run_dir: str | Path,
    config: TrainConfig = TrainConfig(),
    *,
    pretrained: str | Path | None = None,
    video_root: str | Path | None = None,
    console: Console | None = None,
) -> TrainReport:
    """Train TSM on ``EXPORT_DIR/train.parquet``, checkpointing to ``RUN_DIR/last.pt`` after every epoch.

    If ``RUN_DIR/last.pt`` exists the run resumes after its last finished epoch. ``pretrained`` is a
    torchvision resnet50 state dict; without it the torch hub cache is searched, then a message says the
    backbone starts from random weights.
    """
    console = console or Console(stderr=True)
    export_dir, run_dir = Path(export_dir), Path(run_dir)
    table = load_export(export_dir, "train")
    if table.num_rows == 0:
        raise TrainError(f"{export_dir / 'train.parquet'}: no rows to train on")
    labels = table.column("action_id").to_pylist()
    if None in labels:
        raise TrainError(
            f"{export_dir / 'train.parquet'}: clip {table['clip_id'][labels.index(None)]} has no "
            f"action_id; every training row needs one"
        )
    if batchnorm_values(config.batch_size, config.num_segments, config.crop_size) < 2:
        raise TrainError(f"batch size {config.batch_size}, {config.num_segments} segment(s) at {config.crop_size} px "
                         f"give BatchNorm one value per channel, which cannot train: use --batch-size 2 or more, "
                         f"--segments 2 or more, or --crop-size 64 or more")  # fmt: skip
    paths = resolve_videos(export_dir, table.column("video_path").to_pylist(), video_root)
    clip_ids = table.column("clip_id").to_pylist()
    dataset = ExportClips(
        paths,
        labels,
        num_segments=config.num_segments,
        crop_size=config.crop_size,
        train=True,
        seed=config.seed,
    )
    device = resolve_device(config.device)
    use_amp = config.amp and device.type == "cuda"

    torch.manual_seed(config.seed)
    model = TSM(num_segments=config.num_segments, dropout=config.dropout)
    checkpoint_path = run_dir / CHECKPOINT_NAME
    report = TrainReport(run_dir, checkpoint_path, 0, None, None)
    resume = _load_resume(checkpoint_path)
    if resume is None:
        report.pretrained = _load_pretrained(model, pretrained, console)
    model.to(device, memory_format=torch.channels_last if device.type == "cuda" else torch.contiguous_format)
    optimizer = torch.optim.SGD(
        model.parameters(), lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
    )
    scaler = torch.amp.GradScaler(device.type, enabled=use_amp)
    if resume is not None:
        _check_resumable(resume, config, checkpoint_path)
        load_tsm_state(model, resume["model"], str(checkpoint_path))
        optimizer.load_state_dict(resume["optimizer"])
        scaler.load_state_dict(resume["scaler"])
        _set_rng_state(resume["rng"])
        report.epochs_done = report.resumed_from_epoch = resume["epoch"]
        report.epoch_losses = resume["epoch_losses"]
        report.pretrained = resume.get("pretrained")
        report.num_bad_clips = resume.get("num_bad_clips", 0)
        console.print(f"resuming {checkpoint_path} after epoch {resume['epoch']}/{config.epochs}")
        if resume["epoch"] >= config.epochs:
            console.print(f"nothing to train: {resume['epoch']} of {config.epochs} epochs are done")

    run_dir.mkdir(parents=True, exist_ok=True)
    for epoch in range(report.epochs_done, config.epochs):
        lr = cosine_lr(config.lr, epoch, config.epochs)
        for group in optimizer.param_groups:
            group["lr"] = lr
        dataset.set_epoch(epoch)
        loader = make_loader(dataset, config.batch_size, config.workers, config.seed * 100_003 + epoch, device)
        label = f"epoch {epoch + 1}/{config.epochs}"
        losses, bad = _run_epoch(model, optimizer, scaler, loader, device, config, clip_ids, label, console)
        report.num_bad_clips += len(bad)
        if not losses and not bad:
            raise TrainError(f"{export_dir / 'train.parquet'}: {len(dataset)} clip(s) gave no batch BatchNorm can "
                             f"train on (one clip of one frame at {config.crop_size} px); use --segments 2 or more "
                             f"or --crop-size 64 or more")  # fmt: skip
        if not losses:
            index, reason = bad[0]
            raise TrainError(f"{export_dir / 'train.parquet'}: none of its {len(dataset)} videos could be read "
                             f"(clip {clip_ids[index]}: {reason}); check video_path or give --video-root")  # fmt: skip
        report.epoch_losses.append(losses)
        report.epochs_done = epoch + 1
        _save_checkpoint(
            checkpoint_path,
            {
                "format": "v2c-tsm",
                "epoch": epoch + 1,
                "config": asdict(config),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scaler": scaler.state_dict(),
                "rng": _rng_state(),
                "epoch_losses": report.epoch_losses,
                "pretrained": report.pretrained,
                "num_bad_clips": report.num_bad_clips,
            },
        )
        write_json_atomic(run_dir / "train.json", _train_summary(report, config))
        console.print(f"{label}: mean loss {sum(losses) / len(losses):.4f} over {len(losses)} steps")
    return report


def _run_epoch(model: TSM, optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler, loader: DataLoader,
               device: torch.device, config: TrainConfig, clip_ids: list[str], label: str, console: Console
               ) -> tuple[list[float], list[tuple[int, str]]]:  # fmt: skip
    """One pass over ``loader``: the per-step losses and the ``(index, reason)`` of each unreadable clip."""
    use_amp = config.amp and device.type == "cuda"
    losses: list[float] = []
    bad: list[tuple[int, str]] = []
    model.train()
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(f"{label} lr {optimizer.param_groups[0]['lr']:.5f}", total=len(loader))
        for batch in loader:
            warn_bad(batch.bad, clip_ids, console)
            bad += batch.bad
            if batch.frames is not None and batchnorm_values(len(batch.frames), config.num_segments,
                                                             config.crop_size) < 2:  # fmt: skip
                console.print(f"{label}: a batch with one readable clip is skipped (BatchNorm needs 2 values per "
                              f"channel: --segments 2 or more, or --crop-size 64 or more, avoid it)")  # fmt: skip
            elif batch.frames is not None:
                losses.append(_train_step(model, optimizer, scaler, batch, device, config.clip_grad, use_amp))
                progress.update(task, description=f"{label} loss {losses[-1]:.4f}")
            progress.advance(task)
    return losses, bad


def _load_resume(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        return read_torch_file(path)
    except WeightsError as err:
        raise TrainError(f"cannot resume: {err}; move it away to start over") from err


def _load_pretrained(model: TSM, pretrained: str | Path | None, console: Console) -> str | None:
    path = Path(pretrained) if pretrained is not None else find_local_imagenet_weights()
    if path is None:
        console.print(NO_IMAGENET_MESSAGE.format(hub=torch.hub.get_dir()))
        return None
    if not path.exists():
        raise TrainError(f"{path}: ImageNet weights file not found")
    count = load_imagenet_backbone(model, path)
    console.print(f"ImageNet weights: {count} tensors from {path}")
    return str(path)


def _check_resumable(checkpoint: dict, config: TrainConfig, path: Path) -> None:
    saved = checkpoint.get("config", {})
    for key in ("num_segments", "crop_size", "dropout"):
        if saved.get(key) != getattr(config, key):
            raise TrainError(
                f"{path}: cannot resume: it was trained with {key}={saved.get(key)}, "
                f"this run asks for {getattr(config, key)} (use another --out)"
            )


def _train_step(
    model: TSM,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    batch: Batch,
    device: torch.device,
    clip_grad: float,
    use_amp: bool,
) -> float:
    frames = normalize(batch.frames.to(device, non_blocking=True))
    labels = batch.labels.to(device, non_blocking=True)
    with torch.autocast(device.type, dtype=torch.float16, enabled=use_amp):
        loss = torch.nn.functional.cross_entropy(model(frames), labels)
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    scaler.unscale_(optimizer)
    torch.nn.utils.clip_grad_norm_(model.parameters(), clip_grad)
    scaler.step(optimizer)
    scaler.update()
    return float(loss.detach())


def _train_summary(report: TrainReport, config: TrainConfig) -> dict:
    return {
        "config": asdict(config),
        "epochs_done": report.epochs_done,
        "pretrained": report.pretrained,
        "num_bad_clips": report.num_bad_clips,
        "epoch_mean_loss": [sum(e) / len(e) if e else None for e in report.epoch_losses],
    }


