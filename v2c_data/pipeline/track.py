"""Tracking: link per-frame boxes into trajectories by IoU with Hungarian assignment.

Frames are visited in time order. Each live trajectory is compared with the new frame's boxes of the
same kind (hands with hands, objects with objects) by the IoU of its last box; the assignment maximising
total IoU is found by enumeration when the problem is small, else with
:func:`scipy.optimize.linear_sum_assignment` (the same pairs either way); pairs below ``min_iou`` are not
linked. A box left over starts a new trajectory; a trajectory not seen for more than ``max_gap`` visited
frames ends. Boxes that already carry a track id (a detector that knows identities, such as the
Something-Else annotation) keep it and are not re-linked.

A second pass joins the fragments of one object, which the IoU pass splits where the object moves fast
between visited frames or a hand hides it for a while: a trajectory that ends is continued by one of the
same kind that starts at most ``stitch_gap`` frames later when (1) their median box widths and heights
differ by at most ``max_size_ratio``, (2) the jump between the last and the first centre is at most
``max_speed`` box sizes per frame of gap, and (3) with ``frames`` given, the mean colours of the two boxes
differ by at most ``max_colour_distance`` grey levels. Among the pairs that pass, the assignment with the
smallest total jump (relative to the gate) is taken with the Hungarian algorithm again, so a still object
left where a carried one was released is not a second object.

>>> from v2c_data.pipeline.tracks import Tracks
>>> xyxy = [[0, 0, 10, 10], [50, 50, 60, 60], [52, 51, 62, 61], [1, 0, 11, 10]]
>>> boxes = Tracks.from_boxes([0, 0, 1, 1], xyxy, ["object"] * 4)
>>> track(boxes).track_id.tolist()
[0, 1, 1, 0]
>>> fast = Tracks.from_boxes([0, 1, 3, 4], [[0, 0, 10, 10], [2, 0, 12, 10], [16, 0, 26, 10], [18, 0, 28, 10]],
...                          ["object"] * 4)  # missed in frame 2, no overlap across the gap
>>> track(fast).track_id.tolist(), track(fast, stitch_gap=0).track_id.tolist()
([0, 0, 0, 0], [0, 0, 1, 1])
"""

from __future__ import annotations

from functools import lru_cache
from itertools import permutations

import numpy as np

from v2c_data.pipeline.boxes import crop, iou, iou_few
from v2c_data.pipeline.tracks import Tracks, TracksError

DEFAULT_MIN_IOU = 0.1
"""Least IoU to link a box to a trajectory. Raising it splits fast-moving objects (keyframes can be far
apart) into several tracks; lowering it lets neighbouring objects swap identities."""

DEFAULT_MAX_GAP = 2
"""Visited frames a trajectory may miss before it ends. Raising it bridges occlusions (the hand over the
object) but may join a new object to an old track; lowering it fragments tracks at every missed box."""


DEFAULT_STITCH_GAP = 8
"""Frames a fragment may be missing before it can no longer be joined to the next (0: no stitching)."""

DEFAULT_MAX_SPEED = 1.0
"""Largest centre jump across a gap, in box sizes (the larger median side) per frame of gap."""

DEFAULT_MAX_SIZE_RATIO = 1.5
"""Largest ratio of the median widths (and of the heights) of two fragments of one object."""

DEFAULT_MAX_COLOUR_DISTANCE = 40.0
"""Largest distance of the mean BGR colours of the boxes on either side of a gap (when frames are given)."""


def iou_matrix(a_xyxy: np.ndarray, b_xyxy: np.ndarray) -> np.ndarray:
    """Pairwise IoU (len(a), len(b)) of two box arrays (n, 4) in xyxy (:func:`.boxes.iou`).

    >>> iou_matrix(np.array([[0, 0, 2, 2]]), np.array([[1, 0, 3, 2], [5, 5, 6, 6]])).round(3).tolist()
    [[0.333, 0.0]]
    """
    return iou(a_xyxy, b_xyxy)


def track(
    tracks: Tracks,
    min_iou: float = DEFAULT_MIN_IOU,
    max_gap: int = DEFAULT_MAX_GAP,
    stitch_gap: int = DEFAULT_STITCH_GAP,
    frames: np.ndarray | None = None,
) -> Tracks:
    """Return a copy of ``tracks`` whose unlinked boxes (track_id -1) get trajectory ids.

    New ids start above the largest id already present; ids are assigned in order of first appearance,
    so equal inputs give equal ids. Fragments are then stitched (see the module docstring); ``frames``
    (T, H, W, 3), when given, adds the colour gate.
    """
    if not 0.0 <= min_iou <= 1.0:
        raise TracksError(f"min_iou must be in [0, 1], got {min_iou}")
    if max_gap < 0:
        raise TracksError(f"max_gap must be >= 0, got {max_gap}")
    if stitch_gap < 0:
        raise TracksError(f"stitch_gap must be >= 0, got {stitch_gap}")
    linked = _link(tracks, min_iou, max_gap)
    if stitch_gap:
        linked = _stitch(linked, tracks.track_id < 0, stitch_gap, frames)
    return linked


ENUMERATED_ASSIGNMENTS = 720  # 5% less CPU on the 13 real clips, default detector (docs/benchmarks/realistic.md)
"""Assignment problems with at most this many candidate assignments (6 by 6) are solved by enumeration
(:func:`_kept_pairs`); larger ones, and ties, by scipy's solver (whose import costs ~0.5 s a process)."""


@lru_cache(maxsize=256)
def _assignments(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Every assignment of the smaller side of a ``rows`` x ``cols`` problem into the larger, as index arrays
    (assignments, pairs) of rows and of columns; None when there are more than :data:`ENUMERATED_ASSIGNMENTS`."""
    small, large = min(rows, cols), max(rows, cols)
    count = 1
    for factor in range(large - small + 1, large + 1):
        count *= factor
    if count > ENUMERATED_ASSIGNMENTS:
        return None
    picks = np.array(list(permutations(range(large), small)), np.int64).reshape(count, small)
    fixed = np.broadcast_to(np.arange(small), picks.shape)
    return (fixed, picks) if rows <= cols else (picks, fixed)


def _kept_pairs(cost: np.ndarray, keep: np.ndarray, tolerance: float) -> list[tuple[int, int]]:
    """The pairs (row, column) with ``keep`` of a minimum-``cost`` assignment (every row or every column
    assigned, as :func:`scipy.optimize.linear_sum_assignment`), in row order.

    Small problems are enumerated: when every assignment within ``tolerance`` of the least total keeps the
    same pairs, those are the pairs scipy's optimal assignment keeps too, so its solver (and its import) is
    not needed. Larger problems and ties that keep different pairs go to scipy."""
    if cost.size == 0:
        return []
    if cost.shape == (1, 1):  # the only assignment
        return [(0, 0)] if keep[0, 0] else []
    if cost.shape == (2, 2):  # tracking's most common problem: its two assignments, on Python floats
        (c00, c01), (c10, c11) = cost.tolist()
        (k00, k01), (k10, k11) = keep.tolist()
        straight, crossed = c00 + c11, c01 + c10  # the same sums, in the same order, as the enumeration's
        least = min(straight, crossed) + tolerance
        kept = set()
        if straight <= least:
            kept.add(tuple(pair for pair, kept_pair in (((0, 0), k00), ((1, 1), k11)) if kept_pair))
        if crossed <= least:
            kept.add(tuple(pair for pair, kept_pair in (((0, 1), k01), ((1, 0), k10)) if kept_pair))
        if len(kept) == 1:
            return list(kept.pop())
    found = _assignments(*cost.shape)
    if found is not None:
        rows, cols = found
        totals = cost[rows, cols].sum(axis=1)
        best = np.flatnonzero(totals <= totals.min() + tolerance)
        kept = {tuple(sorted((int(i), int(j)) for i, j in zip(rows[b], cols[b], strict=True) if keep[i, j]))
                for b in best}  # fmt: skip
        if len(kept) == 1:
            return list(kept.pop())
    from scipy.optimize import linear_sum_assignment  # here: scipy.optimize costs ~0.5 s to import

    return [(int(i), int(j)) for i, j in zip(*linear_sum_assignment(cost), strict=True) if keep[i, j]]


def _link(tracks: Tracks, min_iou: float, max_gap: int) -> Tracks:
    ids = tracks.track_id.copy()
    next_id = int(ids.max()) + 1 if len(ids) and ids.max() >= 0 else 0
    unlinked = ids < 0
    frames = np.unique(tracks.frame_index[unlinked])
    boxes = np.asarray(tracks.xyxy, np.float64).tolist()
    for kind in np.unique(tracks.kind):
        # the unlinked rows of this kind, grouped by frame (ascending row order within a frame)
        mine = np.flatnonzero(unlinked & (tracks.kind == kind))
        mine = mine[np.argsort(tracks.frame_index[mine], kind="stable")]
        starts = np.searchsorted(tracks.frame_index[mine], frames, "left")
        ends = np.searchsorted(tracks.frame_index[mine], frames, "right")
        live: dict[int, tuple[list, int]] = {}  # id -> (last box, position of the last frame seen)
        for position in range(len(frames)):
            rows = mine[starts[position] : ends[position]]
            live = {tid: last for tid, last in live.items() if position - last[1] <= max_gap + 1}
            matched: set[int] = set()
            if live and rows.size:
                live_ids = list(live)
                iou = iou_few([live[t][0] for t in live_ids], [boxes[r] for r in rows])
                for i, j in _kept_pairs(-iou, iou >= max(min_iou, 1e-12), 1e-9):
                    ids[rows[j]] = live_ids[i]
                    matched.add(j)
            for j, row in enumerate(rows):
                if j not in matched:
                    ids[row] = next_id
                    next_id += 1
                live[int(ids[row])] = (boxes[row], position)
    return tracks.with_track_id(ids)


def _stitch(tracks: Tracks, relinked: np.ndarray, stitch_gap: int, frames: np.ndarray | None) -> Tracks:
    """Join fragments of one object (only trajectories made by :func:`_link`, ``relinked`` rows)."""
    ids = tracks.track_id.copy()
    fragments = []  # (id, kind, first frame, last frame, first box, last box, median w, median h)
    for tid in np.unique(ids[relinked]):
        rows = np.flatnonzero(ids == tid)
        rows = rows[np.argsort(tracks.frame_index[rows], kind="stable")]
        size = np.median(tracks.xyxy[rows, 2:] - tracks.xyxy[rows, :2], axis=0)
        first, last = rows[0], rows[-1]
        fragments.append((int(tid), str(tracks.kind[first]), int(tracks.frame_index[first]),
                          int(tracks.frame_index[last]), tracks.xyxy[first], tracks.xyxy[last], size))  # fmt: skip
    if len(fragments) < 2:
        return tracks
    cost = np.full((len(fragments), len(fragments)), np.inf)
    for i, (_, kind_a, _, last_a, _, end_box, size_a) in enumerate(fragments):
        for j, (_, kind_b, first_b, _, start_box, _, size_b) in enumerate(fragments):
            gap = first_b - last_a
            if kind_a != kind_b or not 0 < gap <= stitch_gap + 1:
                continue
            ratio = np.maximum(size_a, size_b) / np.maximum(np.minimum(size_a, size_b), 1e-9)
            if (ratio > DEFAULT_MAX_SIZE_RATIO).any():
                continue
            jump = np.linalg.norm(_centre(start_box) - _centre(end_box))
            gate = DEFAULT_MAX_SPEED * max(size_a.max(), size_b.max()) * gap
            if jump > gate:
                continue
            if frames is not None and _colour_distance(frames, last_a, end_box, first_b, start_box) > (
                DEFAULT_MAX_COLOUR_DISTANCE
            ):
                continue
            cost[i, j] = jump / max(gate, 1e-9)
    finite = np.isfinite(cost)
    if not finite.any():
        return tracks
    # a pair that fails a gate costs 1e6: the most pairs that pass, then the least total jump among them
    successor = dict(_kept_pairs(np.where(finite, cost, 1e6), finite, 1e-6))
    has_predecessor = set(successor.values())
    for head in range(len(fragments)):
        if head in has_predecessor or head not in successor:
            continue
        node = head
        while node in successor:  # a chain: each fragment ends before the next starts, so no cycles
            node = successor[node]
            ids[ids == fragments[node][0]] = fragments[head][0]
    return tracks.with_track_id(ids)


def _centre(box: np.ndarray) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


def _mean_colour(frames: np.ndarray, frame: int, box: np.ndarray) -> np.ndarray | None:
    if not 0 <= frame < len(frames):
        return None
    pixels = crop(frames[frame], box)
    return None if pixels is None else pixels.reshape(-1, frames.shape[3] if frames.ndim == 4 else 1).mean(axis=0)


def _colour_distance(frames: np.ndarray, frame_a: int, box_a: np.ndarray, frame_b: int, box_b: np.ndarray) -> float:
    """Distance of the mean colours of two boxes; 0 (no evidence against) when either is outside the frames."""
    a, b = _mean_colour(frames, frame_a, box_a), _mean_colour(frames, frame_b, box_b)
    return 0.0 if a is None or b is None else float(np.linalg.norm(a - b))
