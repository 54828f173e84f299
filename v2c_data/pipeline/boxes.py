"""Box math, once: IoU, intersection over the smaller box, and clamping a box to a frame for a crop.

Boxes are ``xyxy`` arrays in pixels (x1, y1, x2, y2), float or int. One rule for every caller:

- **zero union / zero area**: a ratio whose denominator is 0 (two empty boxes, an empty box against
  anything for intersection-over-smaller) is 0, never nan or a division warning;
- **crops**: :func:`clamp_box` floors the top-left corner, ceils the bottom-right one, clips both to the
  frame and refuses a crop narrower or lower than :data:`MIN_CROP_SIDE` pixels.

>>> iou(np.array([[0, 0, 2, 2]]), np.array([[1, 0, 3, 2], [5, 5, 6, 6]])).round(3).tolist()
[[0.333, 0.0]]
>>> iou(np.array([[0, 0, 0, 0]]), np.array([[0, 0, 0, 0]])).tolist()  # zero union: 0
[[0.0]]
>>> intersection_over_smaller(np.array([[0, 0, 4, 4]]), np.array([[1, 1, 2, 2]])).tolist()  # one holds the other
[[1.0]]
>>> clamp_box([-3.5, 1.2, 10.1, 7.9], width=8, height=6)
(0, 1, 8, 6)
>>> clamp_box([2, 2, 3, 9], width=8, height=6) is None  # 1 pixel wide
True
"""

from __future__ import annotations

import numpy as np

MIN_CROP_SIDE = 2
"""The narrowest (and lowest) crop in pixels: a box that clamps to less is no crop (:func:`clamp_box`)."""


def _pairwise(a_xyxy, b_xyxy) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairwise intersection areas (len(a), len(b)) and each side's areas, in float64."""
    a = np.asarray(a_xyxy, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b_xyxy, dtype=np.float64).reshape(-1, 4)
    lo = np.maximum(a[:, None, :2], b[None, :, :2])
    hi = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod((hi - lo).clip(0), axis=2)
    return inter, area(a), area(b)


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    return np.divide(numerator, denominator, out=np.zeros_like(numerator), where=denominator > 0)


def area(xyxy) -> np.ndarray:
    """Area of each box (n,); 0 for an empty or inverted box."""
    boxes = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    return np.prod((boxes[:, 2:] - boxes[:, :2]).clip(0), axis=1)


def iou(a_xyxy, b_xyxy) -> np.ndarray:
    """Pairwise intersection over union (len(a), len(b)); 0 where the union is 0."""
    inter, area_a, area_b = _pairwise(a_xyxy, b_xyxy)
    return _ratio(inter, area_a[:, None] + area_b[None, :] - inter)


def iou_few(a: list, b: list) -> np.ndarray:
    """:func:`iou` of a few boxes given as lists of Python floats (tracking's per-frame matching): the same
    operations in the same order on floats, without numpy's overhead per call, so the same values.

    >>> iou_few([[0.0, 0.0, 2.0, 2.0]], [[1.0, 0.0, 3.0, 2.0], [0.0, 0.0, 0.0, 0.0]]).round(3).tolist()
    [[0.333, 0.0]]
    """
    out = []
    for ax1, ay1, ax2, ay2 in a:
        area_a = max(ax2 - ax1, 0.0) * max(ay2 - ay1, 0.0)
        row = []
        for bx1, by1, bx2, by2 in b:
            inter = max(min(ax2, bx2) - max(ax1, bx1), 0.0) * max(min(ay2, by2) - max(ay1, by1), 0.0)
            union = area_a + max(bx2 - bx1, 0.0) * max(by2 - by1, 0.0) - inter
            row.append(inter / union if union > 0 else 0.0)
        out.append(row)
    return np.array(out, np.float64).reshape(len(a), len(b))


def iou_rowwise(a_xyxy, b_xyxy) -> np.ndarray:
    """IoU of row i of ``a`` with row i of ``b`` (n,); 0 where the union is 0.

    >>> iou_rowwise(np.array([[0, 0, 2, 2], [0, 0, 1, 1]]), np.array([[1, 0, 3, 2], [2, 2, 3, 3]])).round(3).tolist()
    [0.333, 0.0]
    """
    a = np.asarray(a_xyxy, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b_xyxy, dtype=np.float64).reshape(-1, 4)
    lo, hi = np.maximum(a[:, :2], b[:, :2]), np.minimum(a[:, 2:], b[:, 2:])
    inter = np.prod((hi - lo).clip(0), axis=1)
    return _ratio(inter, area(a) + area(b) - inter)


def intersection_over_smaller(a_xyxy, b_xyxy) -> np.ndarray:
    """Pairwise intersection over the smaller box's area (len(a), len(b)): 1 when one box holds the other,
    0 where the smaller box is empty."""
    inter, area_a, area_b = _pairwise(a_xyxy, b_xyxy)
    return _ratio(inter, np.minimum(area_a[:, None], area_b[None, :]))


def clamp_box(xyxy, width: int, height: int, min_side: int = MIN_CROP_SIDE) -> tuple[int, int, int, int] | None:
    """The integer crop ``(x1, y1, x2, y2)`` of box ``xyxy`` inside a ``width`` x ``height`` frame (top-left
    floored, bottom-right ceiled, both clipped to the frame), or None when it is narrower or lower than
    ``min_side`` pixels; slice a frame with ``frame[y1:y2, x1:x2]``."""
    x1, y1 = max(int(np.floor(xyxy[0])), 0), max(int(np.floor(xyxy[1])), 0)
    x2, y2 = min(int(np.ceil(xyxy[2])), int(width)), min(int(np.ceil(xyxy[3])), int(height))
    if x2 - x1 < min_side or y2 - y1 < min_side:
        return None
    return x1, y1, x2, y2


def crop(frame: np.ndarray, xyxy, min_side: int = MIN_CROP_SIDE) -> np.ndarray | None:
    """The pixels of box ``xyxy`` in ``frame`` (H, W[, C]), a view; None when :func:`clamp_box` refuses it."""
    box = clamp_box(xyxy, frame.shape[1], frame.shape[0], min_side)
    if box is None:
        return None
    x1, y1, x2, y2 = box
    return frame[y1:y2, x1:x2]
