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

All of it works on frames downscaled to ``detect_size`` px on the short side (area filter; ``reach_px``
scaled with them), boxes scaled back: the background model, morphology and components cost about a
quarter at half the size.

It is a fallback for offline use: good on a fixed camera and a plain table, not a replacement for a
hand-object detector in cluttered scenes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from v2c_data.pipeline.tracks import Tracks

# OpenCV is imported in the functions that use it: the main process of `v2c predict` loads this detector for
# its settings only (the workers, which detect, have it imported by their forkserver).

_SKIN_LOW = np.array([0, 138, 80], np.uint8)  # YCrCb
_SKIN_HIGH = np.array([255, 175, 125], np.uint8)


@dataclass(frozen=True)
class MotionDetector:
    """Moving regions against the median background (see the module docstring).

    diff_threshold: grey-level change (max over B, G, R) that counts as foreground. Raising it misses
        low-contrast objects; lowering it picks up compression noise and shadows.
    min_area_frac: smallest region, as a fraction of the frame area. Raising it drops small objects;
        lowering it lets noise specks become objects.
    reach_px: how close a moving region must come to a static region for it to be reported (pixels of the
        frames given; scaled with them when they are downscaled).
    detect_size: short side (px) the background model, morphology and components work at: larger frames
        are area-downscaled to it (``reach_px`` scaled with them; ``min_area_frac`` is a fraction anyway; the
        3 and 5 px morphology kernels are in the downscaled frame's pixels) and the boxes scaled back to the
        frames' pixels; None, or frames no larger: their own size. At the default 240 px working size this
        is half the size, a quarter of the pixels; the boxes' edges then fall on every other pixel.
    """

    diff_threshold: int = 40
    min_area_frac: float = 0.004
    reach_px: int = 12
    detect_size: int | None = 120
    name: str = "motion"
    needs_frames: bool = True

    def settings(self) -> dict:
        return asdict(self)

    def detection_size(self, height: int, width: int) -> tuple[int, int] | None:
        """``(width, height)`` this detector works at for frames of ``height`` x ``width`` (area-downscaled to
        it), or None: at their own size. A caller that decodes may hand :meth:`detect` the frames downscaled to
        it (``downscaled=``), as ``v2c predict`` does while decoding."""
        grid = _Grid.of(height, width, self.detect_size)
        return grid.size if grid.scaled else None

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str,
               downscaled: np.ndarray | None = None) -> Tracks:  # fmt: skip
        """Boxes at ``frame_indices`` of the decoded clip ``frames`` (T, H, W, 3) BGR; ``downscaled``: the same
        frames area-downscaled to :meth:`detection_size` already (used when it is that size)."""

        if frames is None or len(frames) == 0:
            return Tracks.empty()
        height, width = frames[0].shape[:2]
        grid = _Grid.of(height, width, self.detect_size)
        if grid.scaled:
            ready = downscaled is not None and len(downscaled) == len(frames) and downscaled.shape[2:0:-1] == grid.size
            frames = downscaled if ready else _downscaled(np.asarray(frames), grid.size)
            height, width = frames.shape[1:3]
        else:
            frames = np.asarray(frames)
        background = median_frame(frames)
        min_area = self.min_area_frac * height * width
        ends = (frames[0], frames[-1])
        statics = self._static_boxes(background, min_area, ends)
        requested = [int(i) for i in np.asarray(frame_indices, dtype=np.int64)]
        visited = sorted(set(requested) | (set(range(len(frames))) if statics else set()))
        # the per-pixel tests as ranges around the background and the end frames (OpenCV's inRange: one call)
        still = _within(background, math.floor(self.diff_threshold))  # |frame - background| <= threshold
        like_ends = [_within(end, math.ceil(self.diff_threshold) - 1) for end in ends]  # |frame - end| < threshold
        moving_at = {i: self._frame_boxes(frames[i], still, min_area, like_ends) for i in visited}
        reach = self.reach_px * grid.scale
        reached = [s for s in statics if any(_near(s, box, reach) for m in moving_at.values() for box, _ in m)]
        at, boxes, kinds = [], [], []  # one Tracks for the clip (not one per frame, merged)
        for frame_index in requested:
            moving = moving_at[frame_index]
            rows = moving + [(box, "object") for box in reached if not _covered(box, moving)]
            at.extend([frame_index] * len(rows))
            boxes.extend(r[0] for r in rows)
            kinds.extend(r[1] for r in rows)
        if not at:
            return Tracks.empty()
        xyxy = np.asarray(boxes, np.float64)
        return Tracks.from_boxes(at, xyxy * grid.back if grid.scaled else xyxy, kinds)

    def _frame_boxes(self, frame: np.ndarray, still: tuple | None, min_area: float, like_ends: list) -> list:
        """The frame's moving regions: pixels whose difference to the background (max over B, G, R) is over
        the threshold (``still``: :func:`_within` the background), opened and closed, as boxes and kinds."""
        import cv2

        if still is None:  # a negative threshold: every pixel differs
            foreground = np.ones(frame.shape[:2], np.uint8)
        else:
            foreground = (cv2.inRange(frame, *still) == 0).view(np.uint8)
        mask = _opened_closed(foreground)
        count, labels, stats, (ox, oy) = _components_in_box(mask)
        if count <= 1:
            return []
        height, width = mask.shape
        rows = []
        for label, (x, y, w, h, area) in enumerate(stats[1:count].tolist(), start=1):
            if area < min_area:  # most are specks
                continue
            x, y = x + ox, y + oy
            at_edge = x == 0 or y == 0 or x + w >= width or y + h >= height
            # the region's box: every test below is per pixel, so it is computed there only (same values)
            window = (slice(y, y + h), slice(x, x + w))
            region = labels[y - oy : y - oy + h, x - ox : x - ox + w] == label
            if _is_ghost(region, area, _same_as_ends(frame, like_ends, window)):
                continue
            if not at_edge:
                rows.append(((x, y, x + w, y + h), "object"))
                continue
            region_skin = cv2.inRange(cv2.cvtColor(frame[window], cv2.COLOR_BGR2YCrCb), _SKIN_LOW, _SKIN_HIGH) > 0
            hx1, hy1, hx2, hy2 = _box(region & region_skin, region)
            rows.append(((hx1 + x, hy1 + y, hx2 + x, hy2 + y), "hand"))
            # the rest of the region, opened: on its box padded by the kernel's reach, as on the whole frame
            px1, py1, px2, py2 = max(x - 2, 0), max(y - 2, 0), min(x + w + 2, width), min(y + h + 2, height)
            rest = np.zeros((py2 - py1, px2 - px1), np.uint8)
            rest[y - py1 : y - py1 + h, x - px1 : x - px1 + w] = region & ~region_skin
            rest = cv2.morphologyEx(rest, cv2.MORPH_OPEN, _KERNEL5)
            sub_count, sub_labels, sub_stats, _ = _components(rest)
            for sub, (sx, sy, sw, sh, sub_area) in enumerate(sub_stats[1:sub_count].tolist(), start=1):
                if sub_area < min_area:
                    continue
                sub_labels_box = sub_labels[sy : sy + sh, sx : sx + sw] == sub
                sx, sy = sx + px1, sy + py1
                if sx == 0 or sy == 0 or sx + sw >= width or sy + sh >= height:  # touches the frame's edge
                    continue
                sub_window = (slice(sy, sy + sh), slice(sx, sx + sw))
                if not _is_ghost(sub_labels_box, sub_area, _same_as_ends(frame, like_ends, sub_window)):
                    rows.append(((sx, sy, sx + sw, sy + sh), "object"))
        return rows

    def _static_boxes(self, background: np.ndarray, min_area: float, ends: tuple) -> list:
        import cv2

        # the background against its large-scale median (max over B, G, R): the median of each channel by
        # itself (OpenCV's one-channel median is ~1.5x faster than its three-channel one; the same pixels)
        size = _odd(min(background.shape[:2]) // 2)
        planes = cv2.split(background) if background.ndim == 3 else (background,)
        diff = None
        for plane in planes:
            plane_diff = cv2.absdiff(plane, cv2.medianBlur(plane, size))
            diff = plane_diff if diff is None else cv2.max(diff, plane_diff)
        mask = (diff > self.diff_threshold).view(np.uint8)
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _KERNEL5)
        count, labels, stats, _ = _components(mask)
        in_ends = cv2.max(*(_channel_max(cv2.absdiff(end, background)) for end in ends)) < self.diff_threshold
        return [
            (x, y, x + w, y + h)
            for label, (x, y, w, h, area) in enumerate(stats[1:count].tolist(), start=1)
            if area >= min_area and in_ends[y : y + h, x : x + w][labels[y : y + h, x : x + w] == label].mean() > 0.5
        ]


_KERNEL3 = np.ones((3, 3), np.uint8)
_KERNEL5 = np.ones((5, 5), np.uint8)
_KERNEL7 = np.ones((7, 7), np.uint8)


@dataclass(frozen=True)
class _Grid:
    """Where the detector works: ``size`` (width, height) of the frames it sees, ``scale`` = that / the
    frames' size and ``back`` the factors (x, y, x, y) that turn its boxes into the frames' pixels (None when
    it works on the frames as given). Distances given in the frames' pixels (``reach_px``) are scaled; the
    morphology kernels (3 and 5 px) are in the detection frame's pixels."""

    size: tuple[int, int]
    scale: float
    back: np.ndarray | None

    @property
    def scaled(self) -> bool:
        return self.back is not None

    @staticmethod
    def of(height: int, width: int, detect_size: int | None) -> _Grid:
        short = min(height, width)
        if detect_size is None or short <= detect_size:
            return _Grid((width, height), 1.0, None)
        scale = detect_size / short
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        return _Grid(size, scale, np.array([width / size[0], height / size[1]] * 2))


def _opened_closed(mask: np.ndarray) -> np.ndarray:
    """``mask`` opened by 3 x 3 and then closed by 5 x 5 (``cv2.morphologyEx``, default borders), in three
    passes instead of four: erode 3, dilate 3, dilate 5, erode 5, where the two dilations are one by 7 x 7
    (flat rectangles: 3 (+) 5 = 7; within the image's rectangle the same at its edges, which count as absent)."""
    import cv2

    return cv2.erode(cv2.dilate(cv2.erode(mask, _KERNEL3), _KERNEL7), _KERNEL5)


def _downscaled(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Every frame area-downscaled to ``size`` (width, height). By whole factors (240 px frames at 120 px) each
    output pixel is the mean of its block, which never spans two frames: the clip is then resized as one tall
    image (one call, the same pixels as frame by frame)."""
    import cv2

    count, height, width = frames.shape[:3]
    if height % size[1] == 0 and width % size[0] == 0:
        tall = frames.reshape(count * height, width, *frames.shape[3:])
        small = cv2.resize(tall, (size[0], count * size[1]), interpolation=cv2.INTER_AREA)
        return small.reshape(count, size[1], size[0], *frames.shape[3:])
    return np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])


def _channel_max(image: np.ndarray) -> np.ndarray:
    """Per-pixel max over B, G, R of an (H, W, 3) uint8 image, as (H, W) (OpenCV: ~50x numpy's ``max(axis=2)``)."""
    import cv2

    if image.ndim == 2:
        return image
    b, g, r = cv2.split(image)
    return cv2.max(cv2.max(b, g), r)


def median_frame(frames: np.ndarray) -> np.ndarray:
    """The per-pixel temporal median of ``frames`` (T, H, W[, C]) uint8, truncated to uint8: exactly
    ``np.median(frames, axis=0).astype(np.uint8)``, 3-5x faster.

    Batcher's odd-even merge sorting network over the frames (padded to a power of two with as many 0 as
    255 frames, which leaves the middle values in place), each comparator one OpenCV min and max over a
    whole frame, pruned to the comparators the middle outputs depend on (:func:`_median_plan`: the padding's
    comparators only move a frame, so none of them is computed).
    """
    import cv2

    count = len(frames)
    if count == 1:
        return frames[0].copy()
    shape = frames.shape[1:]
    plan, low_pad, lower, upper = _median_plan(count)
    size = 1 << (count - 1).bit_length()
    wires = [None] * low_pad + [f.reshape(shape[0], -1) for f in frames] + [None] * (size - count - low_pad)
    for compare, i, j in plan:
        if compare:
            wires[i], wires[j] = cv2.min(wires[i], wires[j]), cv2.max(wires[i], wires[j])
        else:
            wires[i], wires[j] = wires[j], wires[i]
    if lower == upper:
        return wires[lower].reshape(shape)
    return ((wires[lower].astype(np.uint16) + wires[upper]) >> 1).astype(np.uint8).reshape(shape)


@lru_cache(maxsize=64)
def _median_plan(count: int) -> tuple[tuple[tuple[bool, int, int], ...], int, int, int]:
    """How :func:`median_frame` finds the middle of ``count`` frames: ``(steps, low_pad, lower, upper)``.

    The frames are wires ``low_pad .. low_pad + count - 1`` of Batcher's network for the next power of two,
    the others padding known to be 0 (below) or 255 (above); ``lower`` and ``upper`` are the wires that end
    with the middle values. A step ``(True, i, j)`` is a comparator (min to ``i``, max to ``j``) of two frames;
    a comparator with padding on one side only moves the frame, ``(False, i, j)`` (swap ``i`` and ``j``) or
    nothing, since 0 <= value <= 255. Comparators the middle wires do not depend on are left out."""
    size = 1 << (count - 1).bit_length()
    low_pad = (size - count) // 2
    lower, upper = low_pad + (count - 1) // 2, low_pad + count // 2
    rank = [0] * low_pad + [1] * count + [2] * (size - count - low_pad)  # 0 and 2: padding 0 / 255; 1: a frame
    steps = []
    for i, j in _median_network(size, tuple(range(size))):  # the whole network: every comparator
        if rank[i] == rank[j] == 1:
            steps.append((True, i, j))
        elif rank[i] > rank[j]:  # the smaller value moves to i
            steps.append((False, i, j))
            rank[i], rank[j] = rank[j], rank[i]
    needed, kept = {lower, upper}, []
    for step in reversed(steps):
        compare, i, j = step
        if not compare:
            kept.append(step)
            needed = {j if w == i else i if w == j else w for w in needed}
        elif i in needed or j in needed:
            kept.append(step)
            needed |= {i, j}
    return tuple(reversed(kept)), low_pad, lower, upper


@lru_cache(maxsize=64)
def _median_network(size: int, outputs: tuple[int, ...]) -> tuple[tuple[int, int], ...]:
    """Batcher's odd-even merge sort comparators for ``size`` (a power of two) wires, keeping only those
    the ``outputs`` wires depend on (walking back from the end)."""
    pairs: list[tuple[int, int]] = []

    def merge(low: int, length: int, step: int) -> None:
        double = step * 2
        if double < length:
            merge(low, length, double)
            merge(low + step, length, double)
            pairs.extend((i, i + step) for i in range(low + step, low + length - step, double))
        else:
            pairs.append((low, low + step))

    def sort(low: int, length: int) -> None:
        if length > 1:
            half = length // 2
            sort(low, half)
            sort(low + half, half)
            merge(low, length, 1)

    sort(0, size)
    needed, kept = set(outputs), []
    for i, j in reversed(pairs):
        if i in needed or j in needed:
            kept.append((i, j))
            needed |= {i, j}
    return tuple(reversed(kept))


def _components(mask: np.ndarray):
    """``connectedComponentsWithStats`` (8-connected) with 16-bit labels where they fit (~5x faster here)."""
    import cv2

    fits = mask.size // 4 < 65535  # an 8-connected image has at most ~H W / 4 components; 65535: uint16's max
    return cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_16U if fits else cv2.CV_32S)


def _components_in_box(mask: np.ndarray):
    """:func:`_components` of ``mask`` labelled within the box of its nonzero pixels only (most of a frame's
    mask is empty), with that box's origin ``(x, y)``: labels and stats are relative to it. The box starts at
    even coordinates, so the labelling's 2 x 2 blocks are the whole mask's and its labels come in the same
    order; nothing nonzero is outside it. An empty mask has the background only (count 1)."""
    import cv2

    x, y, w, h = cv2.boundingRect(mask)
    if not w:
        return 1, None, None, (0, 0)
    ox, oy = x & ~1, y & ~1
    count, labels, stats, _ = _components(mask[oy : y + h, ox : x + w])
    return count, labels, stats, (ox, oy)


def _within(image: np.ndarray, distance: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``(low, high)`` for ``cv2.inRange``: the pixels ``p`` with ``|p - image| <= distance`` in every channel
    (``image -+ distance``, saturated at 0 and 255, which changes no answer for uint8 pixels); None when no
    pixel is (a negative distance)."""
    import cv2

    if distance < 0:
        return None
    distance = min(int(distance), 255)
    scalar = (distance,) * 4
    return cv2.subtract(image, scalar), cv2.add(image, scalar)


def _same_as_ends(frame: np.ndarray, like_ends: list, window: tuple) -> np.ndarray | None:
    """Pixels of ``frame[window]`` that look like both end frames there, (h, w) uint8 (255 where they do): the
    larger of the two end differences (max over B, G, R) is under the threshold (``like_ends``: :func:`_within`
    each end frame). None when no pixel can (a threshold of 0 or less)."""
    import cv2

    if like_ends[0] is None:
        return None
    part = frame[window]
    (low_a, high_a), (low_b, high_b) = like_ends
    return cv2.inRange(part, low_a[window], high_a[window]) & cv2.inRange(part, low_b[window], high_b[window])


def _is_ghost(region: np.ndarray, area: int, same_as_ends: np.ndarray | None) -> bool:
    """A region (bool mask on its box, ``area`` pixels set) that looks like the first and the last frame there
    is background the median got wrong (an arm that rested there half the clip), not something present now."""
    if same_as_ends is None:
        return False
    return np.count_nonzero(same_as_ends & region) / area > 0.8  # their mean, exactly


def _odd(value: int) -> int:
    return max(3, min(255, value | 1))


def _box(mask: np.ndarray, otherwise: np.ndarray | None = None) -> tuple[int, int, int, int]:
    """``(x1, y1, x2, y2)`` of the nonzero pixels of the 2-D bool or uint8 ``mask`` (exclusive ends), or of
    ``otherwise``'s when ``mask`` has none (OpenCV's bounding rectangle of a mask: no index arrays)."""
    import cv2

    x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
    if not w and otherwise is not None:
        x, y, w, h = cv2.boundingRect(otherwise.view(np.uint8))
    return x, y, x + w, y + h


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
