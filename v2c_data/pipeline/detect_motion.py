"""The ``motion`` detector: hands and objects from frame differences, no weights, no downloads.

A camera that does not move sees a static background; the per-pixel temporal median of the clip
estimates it. In every requested frame, pixels that differ from the background by more than
``diff_threshold`` form the moving foreground; its connected regions that touch the frame edge are the
hand (arms enter from the edge), and the rest are objects. Where the hand holds an object the two
regions merge; skin-coloured pixels (YCrCb range) of an edge region are then the hand and the rest of it,
when large enough, the object. A region that matches both the first and the last frame is a "ghost"
(background the median got wrong, e.g. where the arm rested half the clip) and is dropped. Static objects
(a container being put into) are part of the median background; they differ from its large-scale smooth
version. Such a static region is reported as an object in every requested frame (unless a moving object
box covers it there) once a moving region, the hand or the carried object, comes within ``reach_px`` of
it in any frame of the clip, so the container the hand approaches has a track over the whole clip. A
static region must also be there in the first and the last frame: otherwise it is something that stayed
put for half the clip (a resting arm), not a fixture of the scene.

It is a fallback for offline use: good on a fixed camera and a plain table, not a replacement for a
hand-object detector in cluttered scenes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from v2c_data.pipeline.tracks import Tracks

_SKIN_LOW = np.array([0, 138, 80], np.uint8)  # YCrCb
_SKIN_HIGH = np.array([255, 175, 125], np.uint8)


@dataclass(frozen=True)
class MotionDetector:
    """Moving regions against the median background (see the module docstring).

    diff_threshold: grey-level change (max over B, G, R) that counts as foreground. Raising it misses
        low-contrast objects; lowering it picks up compression noise and shadows.
    min_area_frac: smallest region, as a fraction of the frame area. Raising it drops small objects;
        lowering it lets noise specks become objects.
    reach_px: how close a moving region must come to a static region for it to be reported.
    """

    diff_threshold: int = 40
    min_area_frac: float = 0.004
    reach_px: int = 12
    name: str = "motion"
    needs_frames: bool = True

    def settings(self) -> dict:
        return asdict(self)

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str) -> Tracks:
        """Boxes at ``frame_indices`` of the decoded clip ``frames`` (T, H, W, 3) BGR."""
        if frames is None or len(frames) == 0:
            return Tracks.empty()
        background = np.median(frames, axis=0).astype(np.uint8)
        height, width = frames.shape[1:3]
        min_area = self.min_area_frac * height * width
        ends = (frames[0], frames[-1])
        statics = self._static_boxes(background, min_area, ends)
        requested = [int(i) for i in np.asarray(frame_indices, dtype=np.int64)]
        visited = sorted(set(requested) | (set(range(len(frames))) if statics else set()))
        moving_at = {i: self._frame_boxes(frames[i], background, min_area, ends) for i in visited}
        reached = [s for s in statics if any(_near(s, box, self.reach_px) for m in moving_at.values() for box, _ in m)]
        parts = []
        for frame_index in requested:
            moving = moving_at[frame_index]
            rows = moving + [(box, "object") for box in reached if not _covered(box, moving)]
            if rows:
                parts.append(Tracks.from_boxes([frame_index] * len(rows), [r[0] for r in rows], [r[1] for r in rows]))
        return Tracks.merge(parts)

    def _frame_boxes(self, frame: np.ndarray, background: np.ndarray, min_area: float, ends: tuple) -> list:
        diff = cv2.absdiff(frame, background).max(axis=2)
        same_as_ends = np.minimum.reduce([cv2.absdiff(frame, end).max(axis=2) for end in ends]) < self.diff_threshold
        same_as_ends &= np.maximum.reduce([cv2.absdiff(frame, end).max(axis=2) for end in ends]) < self.diff_threshold
        mask = cv2.morphologyEx((diff > self.diff_threshold).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3)))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5)))
        skin = cv2.inRange(cv2.cvtColor(frame, cv2.COLOR_BGR2YCrCb), _SKIN_LOW, _SKIN_HIGH) > 0
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        height, width = mask.shape
        rows = []
        for label in range(1, count):
            x, y, w, h, area = stats[label]
            if area < min_area:
                continue
            at_edge = x == 0 or y == 0 or x + w >= width or y + h >= height
            region = labels == label
            if _is_ghost(region, same_as_ends):
                continue
            if not at_edge:
                rows.append(((x, y, x + w, y + h), "object"))
                continue
            hand = region & skin
            rows.append((_box(hand if hand.any() else region), "hand"))
            rest = (region & ~skin).astype(np.uint8)
            rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, np.ones((5, 5)))
            sub_count, sub_labels, sub_stats, _ = cv2.connectedComponentsWithStats(rest, connectivity=8)
            for sub in range(1, sub_count):
                sx, sy, sw, sh, sub_area = sub_stats[sub]
                touches_edge = sx == 0 or sy == 0 or sx + sw >= width or sy + sh >= height
                if sub_area >= min_area and not touches_edge and not _is_ghost(sub_labels == sub, same_as_ends):
                    rows.append(((sx, sy, sx + sw, sy + sh), "object"))
        return rows

    def _static_boxes(self, background: np.ndarray, min_area: float, ends: tuple) -> list:
        smooth = cv2.medianBlur(background, _odd(min(background.shape[:2]) // 2))
        mask = (cv2.absdiff(background, smooth).max(axis=2) > self.diff_threshold).astype(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((5, 5)))
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        in_ends = np.minimum.reduce([cv2.absdiff(end, background).max(axis=2) < self.diff_threshold for end in ends])
        return [
            (x, y, x + w, y + h)
            for label, (x, y, w, h, area) in enumerate(stats[1:count], start=1)
            if area >= min_area and in_ends[labels == label].mean() > 0.5
        ]


def _is_ghost(region: np.ndarray, same_as_ends: np.ndarray) -> bool:
    """A region that looks like the first and the last frame there is background the median got wrong
    (an arm that rested there half the clip), not something present now."""
    return bool(same_as_ends[region].mean() > 0.8)


def _odd(value: int) -> int:
    return max(3, min(255, value | 1))


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def _near(a: tuple, b: tuple, margin: int) -> bool:
    return a[0] - margin < b[2] and b[0] < a[2] + margin and a[1] - margin < b[3] and b[1] < a[3] + margin


def _covered(box: tuple, rows: list) -> bool:
    """True if a moving object box covers most of ``box`` (the static region is that object's ghost)."""
    for other, kind in rows:
        if kind != "object":
            continue
        w = min(box[2], other[2]) - max(box[0], other[0])
        h = min(box[3], other[3]) - max(box[1], other[1])
        if w > 0 and h > 0 and w * h > 0.5 * (box[2] - box[0]) * (box[3] - box[1]):
            return True
    return False
