"""The action model's data: clips of an export (or a workspace) as TSM input tensors.

TSN frame sampling (:func:`segment_indices`), the train and test views (:func:`train_crop`,
:func:`eval_crops`) as plain functions over NumPy arrays, and the torch side: :class:`ExportClips` (a
``Dataset`` decoding in the loader's workers), :func:`collate_clips` and :func:`make_loader`. Training
(:mod:`.train`) and testing (:mod:`.test`) share all of it.

Videos are found by :meth:`Workspace.resolve_video` (an export's workspace is ``EXPORT_DIR/../..``), with
``video_root`` as the override. A clip whose video is missing or undecodable comes back with its reason.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from rich.console import Console
from rich.markup import escape
from torch.utils.data import DataLoader, Dataset

from v2c_data import schema
from v2c_data.action import ActionError
from v2c_data.export_format import load_export
from v2c_data.video import read_frames
from v2c_data.workspace import Workspace, resolve_under

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
TRAIN_SCALES = (1.0, 0.875, 0.75, 0.66)  # multi-scale crop sides, as fractions of the short side


class Batch(NamedTuple):
    """A collated batch: ``frames`` ``(B, [views,] T, 3, H, W)`` or None, and the clips that failed."""

    frames: torch.Tensor | None
    labels: torch.Tensor
    indices: torch.Tensor
    bad: list[tuple[int, str]]


# ---- frames and views -------------------------------------------------------------------------------
def segment_indices(
    num_frames: int, num_segments: int, mode: str, rng: np.random.Generator | None = None
) -> np.ndarray:
    """TSN sampling: one frame index per equal-length segment of a ``num_frames`` video.

    ``mode`` is ``random`` (training: a random frame inside each segment), ``centre`` (test: the
    segment's middle frame) or ``start`` (its first frame). Videos shorter than ``num_segments``
    repeat frames.

    >>> segment_indices(16, 4, "centre").tolist()
    [2, 6, 10, 14]
    >>> segment_indices(16, 4, "start").tolist()
    [0, 4, 8, 12]
    >>> segment_indices(3, 4, "centre").tolist()
    [0, 1, 1, 2]
    """
    if num_frames < 1:
        raise ValueError("segment_indices: a video needs at least one frame")
    tick = num_frames / num_segments
    starts = np.arange(num_segments) * tick
    if mode == "random":
        rng = rng if rng is not None else np.random.default_rng()
        offsets = starts + rng.random(num_segments) * tick
    elif mode == "centre":
        offsets = starts + tick / 2
    elif mode == "start":
        offsets = starts
    else:
        raise ValueError(f"segment_indices: mode {mode!r}, expected random, centre or start")
    return np.minimum(offsets.astype(np.int64), num_frames - 1)


def resize_short_side(frames: np.ndarray, size: int) -> np.ndarray:
    """Resize ``(T, H, W, 3)`` frames so that the shorter side is ``size`` pixels (aspect kept)."""
    height, width = frames.shape[1:3]
    scale = size / min(height, width)
    new_wh = (max(size, round(width * scale)), max(size, round(height * scale)))
    if new_wh == (width, height):
        return frames
    return np.stack(
        [cv2.resize(f, new_wh, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR) for f in frames]
    )


def train_crop(frames: np.ndarray, crop_size: int, rng: np.random.Generator) -> np.ndarray:
    """Training view: scale the short side to ``crop_size * 8/7``, cut one random multi-scale square
    (the same for every frame), resize it to ``crop_size``. No horizontal flip: SSv2 labels say left/right."""
    frames = resize_short_side(frames, crop_size * 8 // 7)
    height, width = frames.shape[1:3]
    side = int(min(height, width) * TRAIN_SCALES[rng.integers(len(TRAIN_SCALES))])
    top = int(rng.integers(height - side + 1))
    left = int(rng.integers(width - side + 1))
    crops = frames[:, top : top + side, left : left + side]
    return np.stack([cv2.resize(c, (crop_size, crop_size), interpolation=cv2.INTER_LINEAR) for c in crops])


def eval_crops(frames: np.ndarray, crop_size: int, num_crops: int = 3) -> np.ndarray:
    """Test views ``(num_crops, T, crop, crop, 3)``: the short side scaled to ``crop_size``, then the centre
    square (1 crop) or the left, centre and right squares at full height (3 crops; top/middle/bottom
    for portrait video)."""
    if num_crops not in (1, 3):
        raise ValueError(f"eval_crops: num_crops {num_crops}, expected 1 or 3")
    frames = resize_short_side(frames, crop_size)
    height, width = frames.shape[1:3]
    long_extra = max(height, width) - crop_size
    starts = [long_extra // 2] if num_crops == 1 else [0, long_extra // 2, long_extra]
    if width >= height:
        return np.stack([frames[:, :crop_size, s : s + crop_size] for s in starts])
    return np.stack([frames[:, s : s + crop_size, :crop_size] for s in starts])


def to_tensor(frames_bgr: np.ndarray) -> torch.Tensor:
    """``(..., H, W, 3)`` BGR uint8 -> ``(..., 3, H, W)`` RGB uint8 (4x less to pass between processes
    than float; :func:`normalize` runs on the model's device)."""
    return torch.from_numpy(np.ascontiguousarray(frames_bgr[..., ::-1])).movedim(-1, -3)


def normalize(frames: torch.Tensor) -> torch.Tensor:
    """``(..., 3, H, W)`` RGB uint8 -> float32 scaled to [0, 1] and ImageNet-normalised, on the same device."""
    mean = torch.tensor(IMAGENET_MEAN, device=frames.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=frames.device).view(3, 1, 1)
    return frames.float().div_(255).sub_(mean).div_(std)


# ---- reading clips ---------------------------------------------------------------------------------
def is_workspace(path: Path) -> bool:
    """Whether ``path`` is a workspace rather than an export folder (:meth:`Workspace.at`)."""
    return Workspace.at(path, holding=False) is not None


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
    ws = Workspace.at(source)  # the workspace itself, or the one an export sits in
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


def warn_bad(bad: list[tuple[int, str]], clip_ids: list[str], console: Console) -> int:
    for index, reason in bad:
        console.print(
            f"[yellow]warning:[/yellow] skipping clip {escape(clip_ids[index])}: {escape(reason)}",
            highlight=False,
            soft_wrap=True,
        )
    return len(bad)
