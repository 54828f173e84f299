"""Tracking: link per-frame boxes into trajectories by IoU with Hungarian assignment.

Frames are visited in time order. Each live trajectory is compared with the new frame's boxes of the
same kind (hands with hands, objects with objects) by the IoU of its last box; the assignment maximising
total IoU is found with :func:`scipy.optimize.linear_sum_assignment`; pairs below ``min_iou`` are not
linked. A box left over starts a new trajectory; a trajectory not seen for more than ``max_gap`` visited
frames ends. Boxes that already carry a track id (a detector that knows identities, such as the
Something-Else annotation) keep it and are not re-linked.

>>> from v2c_data.pipeline.tracks import Tracks
>>> xyxy = [[0, 0, 10, 10], [50, 50, 60, 60], [52, 51, 62, 61], [1, 0, 11, 10]]
>>> boxes = Tracks.from_boxes([0, 0, 1, 1], xyxy, ["object"] * 4)
>>> track(boxes).track_id.tolist()
[0, 1, 1, 0]
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from v2c_data.pipeline.tracks import Tracks

DEFAULT_MIN_IOU = 0.1
"""Least IoU to link a box to a trajectory. Raising it splits fast-moving objects (keyframes can be far
apart) into several tracks; lowering it lets neighbouring objects swap identities."""

DEFAULT_MAX_GAP = 2
"""Visited frames a trajectory may miss before it ends. Raising it bridges occlusions (the hand over the
object) but may join a new object to an old track; lowering it fragments tracks at every missed box."""


def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """Pairwise IoU (len(a), len(b)) of two box arrays (n, 4) in xyxy.

    >>> iou_matrix(np.array([[0, 0, 2, 2]]), np.array([[1, 0, 3, 2], [5, 5, 6, 6]])).round(3).tolist()
    [[0.333, 0.0]]
    """
    a = np.asarray(a_xyxy, dtype=np.float64)[:, None, :]
    b = np.asarray(b_xyxy, dtype=np.float64)[None, :, :]
    width = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    height = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = width * height
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = area_a + area_b - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def track(tracks: Tracks, min_iou: float = DEFAULT_MIN_IOU, max_gap: int = DEFAULT_MAX_GAP) -> Tracks:
    """Return a copy of ``tracks`` whose unlinked boxes (track_id -1) get trajectory ids.

    New ids start above the largest id already present; ids are assigned in order of first appearance,
    so equal inputs give equal ids.
    """
    if not 0.0 <= min_iou <= 1.0:
        raise ValueError(f"min_iou must be in [0, 1], got {min_iou}")
    if max_gap < 0:
        raise ValueError(f"max_gap must be >= 0, got {max_gap}")
    ids = tracks.track_id.copy()
    next_id = int(ids.max()) + 1 if len(ids) and ids.max() >= 0 else 0
    frames = np.unique(tracks.frame_index[ids < 0])
    for kind in np.unique(tracks.kind):
        live: dict[int, tuple[np.ndarray, int]] = {}  # id -> (last box, position of the last frame seen)
        for position, frame in enumerate(frames):
            rows = np.flatnonzero((tracks.frame_index == frame) & (tracks.kind == kind) & (ids < 0))
            live = {tid: last for tid, last in live.items() if position - last[1] <= max_gap + 1}
            matched: set[int] = set()
            if live and rows.size:
                live_ids = list(live)
                iou = iou_matrix(np.stack([live[t][0] for t in live_ids]), tracks.xyxy[rows])
                for i, j in zip(*linear_sum_assignment(-iou), strict=True):
                    if iou[i, j] >= max(min_iou, 1e-12):
                        ids[rows[j]] = live_ids[i]
                        matched.add(int(j))
            for j, row in enumerate(rows):
                if j not in matched:
                    ids[row] = next_id
                    next_id += 1
                live[int(ids[row])] = (tracks.xyxy[row], position)
    return tracks.with_track_id(ids)
