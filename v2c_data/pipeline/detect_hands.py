"""The ``hands`` detector: MediaPipe hands (real weights, offline) and the object held beside them.

**Hands.** MediaPipe's hand landmarker (palm detector + 21-landmark model; the ``mediapipe`` 0.10.14-0.10.21
wheels carry both as tflite files, so it runs with no download, on the CPU) runs on a subset of the frames:
the keyframes (when the pipeline passes them) plus every ``stride``-th requested frame, in time order (its
video mode: landmarks of one frame seed the next). A hand box spans the landmarks, fingertips to wrist,
padded by ``pad`` of the hand's size (landmarks are joint centres, the skin reaches further). ``side`` is
the hand's side (``left`` / ``right``); MediaPipe labels hands as if the image were a mirrored selfie, so
the label is swapped unless ``mirrored=true``.

**The held object.** In every sampled frame with a hand, the object is segmented with GrabCut in a window
around the hand (``window`` hand sizes), seeded beside the fingertips: the hand (the landmarks' hull,
widened) and the forearm (a band from the wrist to the frame edge, away from the fingers) are background
for sure, pixels near the fingers and pixels that differ from the clip's background (the median of the
sampled frames, when the camera holds still) are probably the object, everything else probably not. The
foreground part that touches the hand, when it is neither a speck nor most of the window, is the object
box (the fingers over it included). This works on a real, moving, cluttered scene where frame differences
alone do not (the hand and the object move together; the median keeps an object that stays put).

**Tracking cost.** Hands are matched between sampled frames (same side, overlapping or near boxes); hand
and object boxes of the frames in between are interpolated linearly, so the tracker sees a box in every
requested frame, and an object missed in one sampled frame is bridged from its neighbours. Boxes come back
unlinked: :func:`v2c_data.pipeline.track.track` links them and :mod:`v2c_data.pipeline.select` chooses.

**Contact** (hand boxes): ``portable`` when the hand holds an object that moves between sampled frames,
``stationary`` when it holds one that does not, ``none`` without one.

Spec: ``hands`` or ``hands:key=value,...``, keys ``stride`` (default 3), ``model`` (``lite`` | ``full``),
``min_conf`` (palm detection and landmark presence, default 0.3), ``max_hands`` (2), ``objects``
(``grabcut`` | ``none``), ``window`` (2.2), ``mirrored`` (``false``). ``hands+zero-shot:MODEL[,key=value...]``
takes the hands from MediaPipe and the objects from a zero-shot detector (:mod:`.detect_zero_shot`; its keys
and the hands' keys may be mixed).

Install: ``pip install --no-deps mediapipe==0.10.21 absl-py attrs flatbuffers 'protobuf>=4.25,<6'`` (the
wheel's metadata asks for ``opencv-contrib-python``, ``numpy<2`` and ``protobuf<5``; it runs with
opencv-python-headless, numpy 2 and protobuf 5, and ``--no-deps`` keeps those in place).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace

import cv2
import numpy as np

from v2c_data.pipeline import boxes as box_math
from v2c_data.pipeline.detect_base import DetectorError
from v2c_data.pipeline.tracks import Tracks

WRIST, THUMB_TIP, INDEX_MCP, MIDDLE_MCP, PINKY_MCP = 0, 4, 5, 9, 17
FINGERTIPS = (4, 8, 12, 16, 20)
MODELS = {"lite": 0, "full": 1}
SEGMENT_SIDE = 128  # GrabCut runs on the window scaled to this longer side (pixels)
GRABCUT_ITERATIONS = 3
GRABCUT_SEED = 12345  # OpenCV's RNG state before every GrabCut (its k-means initialisation)
MIN_OBJECT_FRAC = 0.08  # of the hand box's area: smaller foreground is a speck
MAX_OBJECT_FRAC = 0.7  # of the window's area: larger is the background leaking in
MOVING_GREY, STILL_GREY = 40, 15  # colour change from the background: moving / surely still
BACKGROUND_SIDE = 160  # the background model's longer side (pixels)
BACKGROUND_FRAMES = 40  # sampled frames with hands it takes the median of
BACKGROUND_REACH = 2.0  # hand sizes around a hand box that may hold the hand's object
CONTEXT = 0.25  # the ring around a ``window`` seeding's window that shows GrabCut the background, in sides
FORWARD = 0.3  # the wide windows' centre lies this many hand sizes past the fingers (away from the wrist)
WIDE_WINDOWS = (4.0, 5.0)  # the ``window`` seeding's windows, in hand sizes
TOUCH_GAP = 0.15  # of the hand's size: foreground this close to the fingers is held by them
BRIDGE = 0.08  # of the hand's size: foreground pieces this close are one object
BAND = 0.2  # the band around a box that its colours are compared with, in box sides
CONTRAST_SIDE = 96  # pixels: the contrast is measured at this size
MIN_CONTRAST = 0.3  # a box whose colours differ less from its surroundings is not an object
CLEAR_CONTRAST = 0.75  # a box beside the fingers this distinct is taken without trying wider windows
OUTLIER_REACH = 6  # sampled boxes on either side an object box's area is compared with
OUTLIER_RATIO_LOW, OUTLIER_RATIO_HIGH = 0.55, 2.5  # an area outside these times the neighbours' median is dropped
MAX_GAP = 30  # frames between two sampled boxes of one hand (or object) that are bridged by interpolation
FOLLOW_REACH = 0.2  # a followed object is searched this far (in box sides) around its last box
FOLLOW_SIZE_RATIO = 1.6  # the most a followed box may grow or shrink from the last box found beside the hand
MOVING_FRACTION = 0.01  # of the frame diagonal between sampled frames: a held object that moved


@dataclass
class HandSample:
    """One hand in one sampled frame, in the frame's pixels."""

    frame_index: int
    landmarks: np.ndarray  # (21, 2)
    side: str
    score: float
    box: np.ndarray  # (4,) xyxy
    object_box: np.ndarray | None = None
    object_contrast: float = 0.0  # how clearly the object stands out (:func:`contrast`)


@dataclass
class HandsDetector:
    """MediaPipe hands plus hand-seeded object boxes (see the module docstring).

    stride: run the hand model on every ``stride``-th requested frame (plus the keyframes). Raising it makes
        detection cheaper but interpolated boxes lag fast hands; 1 runs it on every frame.
    model: ``lite`` or ``full`` MediaPipe landmark model (full finds more hands at the frame edge, slower).
    min_conf: palm detection and landmark confidence. Raising it drops blurred, cut-off hands; lowering it
        lets hand-like clutter in.
    objects: ``grabcut`` (the held object, segmented beside the hand) or ``none`` (hands only).
    window: side of the window searched for the object, in hand sizes. Raising it finds large objects held
        at one end; lowering it keeps the background out.
    static: run the landmarker on every sampled frame on its own (static-image mode) instead of seeding each
        frame from the one before (video mode); slower per frame, but right for frames far apart.
    """

    stride: int = 3
    model: str = "full"
    min_conf: float = 0.3
    max_hands: int = 2
    objects: str = "grabcut"
    window: float = 2.2
    pad: float = 0.1
    mirrored: bool = False
    static: bool = False
    name: str = "hands"
    needs_frames: bool = True
    uses_keyframes: bool = True
    _mp: object = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise DetectorError(f"hands stride must be >= 1, got {self.stride}")
        if self.model not in MODELS:
            raise DetectorError(f"hands model must be one of {', '.join(MODELS)}, got {self.model!r}")
        if not 0 < self.min_conf <= 1:
            raise DetectorError(f"hands min_conf must lie in (0, 1], got {self.min_conf}")
        if self.objects not in ("grabcut", "none"):
            raise DetectorError(f"hands objects must be grabcut or none, got {self.objects!r}")
        if self.max_hands < 1 or self.window <= 0:
            raise DetectorError(f"hands max_hands must be >= 1 and window > 0, got {self.max_hands}, {self.window}")

    def settings(self) -> dict:
        data = {f.name: getattr(self, f.name) for f in fields(self)
                if not f.name.startswith("_") and f.name != "uses_keyframes"}  # not asdict: it would copy the model
        data["mediapipe"] = _mediapipe_version()
        return data

    # ---- the hand model ----------------------------------------------------------------------
    def _hands_model(self):
        mp = _import_mediapipe()
        return mp.solutions.hands.Hands(
            static_image_mode=self.static,
            max_num_hands=self.max_hands,
            model_complexity=MODELS[self.model],
            min_detection_confidence=self.min_conf,
            min_tracking_confidence=self.min_conf,
        )

    @contextmanager
    def _model_for_clip(self):
        """The landmarker for one clip: in static-image mode one graph kept for the process (it carries nothing
        from image to image, and its first image costs ~0.2 s of set-up), else a fresh one per clip (video mode
        seeds each frame from the one before)."""
        if not self.static:
            with self._hands_model() as model:
                yield model
            return
        if self._mp is None:
            self._mp = self._hands_model()
        yield self._mp

    def hands_at(self, frames: np.ndarray, sample: np.ndarray) -> list[HandSample]:
        """MediaPipe hands in ``frames[sample]`` (visited in order; video mode unless ``static``)."""
        height, width = frames.shape[1:3]
        found: list[HandSample] = []
        with self._model_for_clip() as model:
            for index in sample:
                result = model.process(cv2.cvtColor(frames[int(index)], cv2.COLOR_BGR2RGB))
                if not result.multi_hand_landmarks:
                    continue
                for marks, handed in zip(result.multi_hand_landmarks, result.multi_handedness, strict=True):
                    points = np.array([(p.x * width, p.y * height) for p in marks.landmark], np.float64)
                    label = handed.classification[0].label.lower()
                    if not self.mirrored:
                        label = {"left": "right", "right": "left"}.get(label, label)
                    box = hand_box(points, self.pad, width, height)
                    if box is None:
                        continue
                    hand = HandSample(int(index), points, label, float(handed.classification[0].score), box)
                    # the landmark model sometimes reports one hand twice
                    twins = [h.box for h in found if h.frame_index == hand.frame_index]
                    if not twins or box_math.iou(np.array(twins), box).max() <= 0.5:
                        found.append(hand)
        return found

    # ---- the pipeline's call -----------------------------------------------------------------
    def detect(
        self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str, keyframes: np.ndarray | None = None
    ) -> Tracks:
        """Hand and held-object boxes at ``frame_indices`` of ``frames`` (T, H, W, 3) BGR."""
        requested = requested_frames(frames, frame_indices)
        if not requested.size:
            return Tracks.empty()
        sample = sample_frames(requested, self.stride, keyframes)
        hands = self.hands_at(frames, sample)
        if self.objects == "grabcut" and hands:
            background = background_model(frames, hands)
            for hand in hands:
                hand.object_box, hand.object_contrast = held_object_box(
                    frames[hand.frame_index], hand, background, self.window
                )
        with_objects = self.objects != "none"
        return interpolate(link_hands(hands), requested, frames.shape[1:3], with_objects,
                           frames=frames if with_objects else None, sample=sample, keyframes=keyframes)  # fmt: skip


def _grabcut_foreground(crop: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """GrabCut of ``crop`` from the seed ``mask`` (updated in place): the (probable) foreground, opened by a 5x5
    square, as uint8 0/1; None when OpenCV refuses the seeds."""
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut seeds its colour models' k-means from OpenCV's per-thread RNG: reset it, so that a crop gives the
    # same foreground whatever ran before it in this worker (another clip, another order, another --jobs)
    cv2.setRNGSeed(GRABCUT_SEED)
    try:
        cv2.grabCut(crop, mask, None, bgd, fgd, GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return None
    fg = ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).astype(np.uint8)
    return cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))


def requested_frames(frames: np.ndarray | None, frame_indices) -> np.ndarray:
    """The distinct requested frame indices that lie inside ``frames`` (none when there are no frames).

    >>> requested_frames(np.zeros((4, 2, 2, 3)), [3, 1, 1, 9, -1]).tolist()
    [1, 3]
    """
    if frames is None or len(frames) == 0:
        return np.zeros(0, dtype=np.int64)
    requested = np.unique(np.asarray(frame_indices, dtype=np.int64))
    return requested[(requested >= 0) & (requested < len(frames))]


def sample_frames(requested: np.ndarray, stride: int, keyframes: np.ndarray | None = None) -> np.ndarray:
    """The frames the hand model runs on: every ``stride``-th requested frame, the last one and the keyframes.

    >>> sample_frames(np.arange(10), 4).tolist(), sample_frames(np.arange(10), 4, np.array([5])).tolist()
    ([0, 4, 8, 9], [0, 4, 5, 8, 9])
    """
    chosen = set(requested[::stride].tolist()) | {int(requested[-1])}
    if keyframes is not None:
        chosen |= set(np.intersect1d(np.asarray(keyframes, np.int64), requested).tolist())
    return np.asarray(sorted(chosen), dtype=np.int64)


def hand_box(points: np.ndarray, pad: float, width: int, height: int) -> np.ndarray | None:
    """The landmarks' box padded by ``pad`` of the hand's size, clipped to the frame (None if outside).

    >>> hand_box(np.array([[10.0, 10.0], [30.0, 50.0]]), 0.1, 100, 100).tolist()
    [6.0, 6.0, 34.0, 54.0]
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    margin = pad * float(max(hi - lo))
    box = np.array([lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin])
    box = np.clip(box, 0, [width, height, width, height])
    if box[2] - box[0] < 2 or box[3] - box[1] < 2:
        return None
    return box


def hand_size(points: np.ndarray) -> float:
    """The hand's size in pixels: the longer side of its landmarks' box, at least twice wrist to middle knuckle."""
    extent = float(max(points.max(axis=0) - points.min(axis=0)))
    return max(extent, 2.0 * float(np.linalg.norm(points[MIDDLE_MCP] - points[WRIST])), 1.0)


# ---- the held object -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Background:
    """The clip's background (BGR, the frame's size) where it is known (``known``, bool)."""

    image: np.ndarray
    known: np.ndarray


def background_model(frames: np.ndarray, hands: list[HandSample], max_frames: int = BACKGROUND_FRAMES,
                     reach: float = BACKGROUND_REACH) -> Background | None:  # fmt: skip
    """The background behind the hands: per pixel, the median of the sampled frames in which no hand is within
    ``reach`` hand sizes of it (the hand, the arm and whatever they hold are elsewhere then). None when the
    camera moves (then frame differences say nothing about the object) or too few frames have hands."""
    with_hands = sorted({h.frame_index for h in hands})
    if len(with_hands) < 5:
        return None
    picks = [with_hands[int(k)] for k in np.linspace(0, len(with_hands) - 1, min(max_frames, len(with_hands))).round()]
    height, width = frames.shape[1:3]
    scale = BACKGROUND_SIDE / max(height, width)
    small_shape = (max(int(round(width * scale)), 1), max(int(round(height * scale)), 1))
    stack = np.stack([cv2.resize(frames[i], small_shape, interpolation=cv2.INTER_AREA) for i in picks])
    stack = stack.astype(np.float32)
    free = np.ones(stack.shape[:3], bool)
    for n, frame in enumerate(picks):
        for hand in (h for h in hands if h.frame_index == frame):
            margin = reach * hand_size(hand.landmarks)
            x1, y1, x2, y2 = ((hand.box + [-margin, -margin, margin, margin]) * scale).round().astype(int)
            free[n, max(y1, 0) : max(y2, 0), max(x1, 0) : max(x2, 0)] = False
    if (free.sum(axis=0) >= 3).mean() < 0.3:
        return None
    stack[~free] = np.nan
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            median = np.nanmedian(stack, axis=0)
    known_small = free.sum(axis=0) >= 3
    # a still camera: where a frame is free of hands, it matches the background
    agree = [np.abs(stack[n] - median).max(axis=2)[free[n] & known_small] < 30 for n in range(len(picks))]
    still = np.mean([a.mean() for a in agree if a.size])
    if not still > 0.6:
        return None
    median = np.nan_to_num(median, nan=0.0).clip(0, 255).astype(np.uint8)
    image = cv2.resize(median, (width, height), interpolation=cv2.INTER_LINEAR)
    known = cv2.resize(known_small.astype(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST) > 0
    return Background(image, known)


def hand_mask(shape: tuple[int, int], points: np.ndarray, size: float) -> np.ndarray:
    """The hand (landmarks' hull and finger bones, widened) and the forearm (a band from the wrist to the frame
    edge, away from the fingers), as a uint8 mask of ``shape``."""
    mask = np.zeros(shape, np.uint8)
    thick = max(int(round(0.12 * size)), 2)
    hull = cv2.convexHull(points.astype(np.float32)).astype(np.int32)
    palm = np.array([points[i] for i in (WRIST, 1, INDEX_MCP, MIDDLE_MCP, 13, PINKY_MCP)], np.float32)
    cv2.fillConvexPoly(mask, cv2.convexHull(palm).astype(np.int32), 1)
    for chain in ((0, 1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20), (5, 9, 13, 17)):
        cv2.polylines(mask, [points[list(chain)].astype(np.int32)], False, 1, thick)
    cv2.polylines(mask, [hull], True, 1, max(thick // 2, 1))
    direction = points[WRIST] - points[MIDDLE_MCP]
    norm = float(np.linalg.norm(direction))
    if norm > 1e-6:
        far = points[WRIST] + direction / norm * 4.0 * max(shape)
        width = float(np.linalg.norm(points[INDEX_MCP] - points[PINKY_MCP])) * 1.3 + thick
        cv2.line(mask, tuple(points[WRIST].astype(int)), tuple(far.astype(int)), 1, max(int(width), 2))
    return mask


def held_object_box(frame: np.ndarray, hand: HandSample, background: Background | None,
                    window: float) -> tuple[np.ndarray | None, float]:  # fmt: skip
    """The box of the object held by ``hand`` in ``frame`` (or None) and its :func:`contrast`.

    Two GrabCut seedings are tried (see :func:`segment`): ``fingers`` (the object is what lies beside the
    fingertips, in a window of ``window`` hand sizes) and ``window`` (the object is what in a larger window
    past the fingers differs from the ring around it; the window grows once when the object reaches its edge,
    for large objects held at one end). The result whose colours differ most from the band around its box
    (:func:`contrast`) wins: a whole object stands out from its surroundings, a part of it or a part of the
    background does not."""
    height, width = frame.shape[:2]
    size = hand_size(hand.landmarks)
    points = hand.landmarks
    forward = points[MIDDLE_MCP] - points[WRIST]
    forward = forward / max(float(np.linalg.norm(forward)), 1e-6)
    grip = points[list(FINGERTIPS) + [MIDDLE_MCP]].mean(axis=0)
    candidates = [segment(frame, hand, background, _window(grip, window * size / 2, width, height), size, "fingers")]
    first = contrast(frame, candidates[0], hand) if candidates[0] is not None else 0.0
    if first >= CLEAR_CONTRAST:
        return candidates[0], first  # a clear object beside the fingers (a dark cup on a wall): no need to look wider
    centre = grip + FORWARD * size * forward
    for sides in WIDE_WINDOWS:
        candidates.append(segment(frame, hand, background, _window(centre, sides * size / 2, width, height), size,
                                  "window"))  # fmt: skip
    scored = [(contrast(frame, box, hand), k, box) for k, box in enumerate(candidates) if box is not None]
    scored = [item for item in scored if item[0] > MIN_CONTRAST]
    if not scored:
        return None, 0.0
    best = max(scored, key=lambda item: (item[0], -item[1]))
    return best[2], best[0]


def _window(centre: np.ndarray, half, width: int, height: int) -> tuple[int, int, int, int]:
    half = np.broadcast_to(np.asarray(half, np.float64), (2,))
    x1, y1 = int(max(centre[0] - half[0], 0)), int(max(centre[1] - half[1], 0))
    x2, y2 = int(min(centre[0] + half[0], width)), int(min(centre[1] + half[1], height))
    return x1, y1, max(x2, x1), max(y2, y1)


def contrast(frame: np.ndarray, box: np.ndarray, hand: HandSample | None) -> float:
    """How much the box's colours differ from the band around it (1 - Bhattacharyya similarity of their
    hue-saturation-value histograms, the hand left out of both); 0 when the band is mostly outside the frame."""
    height, width = frame.shape[:2]
    w, h = box[2] - box[0], box[3] - box[1]
    band = BAND * max(w, h)
    outer = np.array([box[0] - band, box[1] - band, box[2] + band, box[3] + band])
    clipped = np.clip(outer, 0, [width, height, width, height])
    full_area = (outer[2] - outer[0]) * (outer[3] - outer[1]) - w * h
    ox1, oy1, ox2, oy2 = clipped.astype(int)
    scale = min(1.0, CONTRAST_SIDE / max(ox2 - ox1, oy2 - oy1, 1))
    crop = cv2.resize(frame[oy1:oy2, ox1:ox2], None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    shape = crop.shape[:2]
    inner = np.zeros(shape, np.uint8)
    bx1, by1, bx2, by2 = ((box - [ox1, oy1, ox1, oy1]) * scale).round().astype(int)
    inner[max(by1, 0) : by2, max(bx1, 0) : bx2] = 1
    hand_px = (
        hand_mask(shape, (hand.landmarks - [ox1, oy1]) * scale, hand_size(hand.landmarks) * scale)
        if hand is not None
        else np.zeros(shape, np.uint8)
    )
    ring = ((inner == 0) & (hand_px == 0)).astype(np.uint8)
    inside = ((inner == 1) & (hand_px == 0)).astype(np.uint8)
    if full_area <= 0 or ring.sum() < 0.4 * full_area * scale * scale or inside.sum() < 16:
        return 0.0
    hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
    bins, ranges = [12, 6, 6], [0, 180, 0, 256, 0, 256]
    a = cv2.calcHist([hsv], [0, 1, 2], inside, bins, ranges)
    b = cv2.calcHist([hsv], [0, 1, 2], ring, bins, ranges)
    cv2.normalize(a, a, 1, 0, cv2.NORM_L1)
    cv2.normalize(b, b, 1, 0, cv2.NORM_L1)
    return float(cv2.compareHist(a, b, cv2.HISTCMP_BHATTACHARYYA))


def segment(frame: np.ndarray, hand: HandSample, background: Background | None, window: tuple[int, int, int, int],
            size: float, seeding: str) -> np.ndarray | None:  # fmt: skip
    """GrabCut in ``window`` of ``frame``: the box of the foreground next to the fingers, or None.

    The hand (and forearm) is background for sure. ``fingers``: pixels near the fingertips are probably the
    object, the rest of the window probably not. ``window``: the window is probably the object and a ring of
    context around it (``CONTEXT`` of its side) surely not. Either way, pixels that match the background
    model (when there is one) are probably not the object, and pixels that differ from it probably are."""
    height, width = frame.shape[:2]
    w1, h1, w2, h2 = window
    if w2 - w1 < 8 or h2 - h1 < 8:
        return None
    ring = CONTEXT * max(w2 - w1, h2 - h1) if seeding == "window" else 0
    x1, y1 = int(max(w1 - ring, 0)), int(max(h1 - ring, 0))
    x2, y2 = int(min(w2 + ring, width)), int(min(h2 + ring, height))
    scale = SEGMENT_SIDE / max(x2 - x1, y2 - y1)
    crop = cv2.resize(frame[y1:y2, x1:x2], None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    local = (hand.landmarks - [x1, y1]) * scale
    shape = crop.shape[:2]
    hand_px = hand_mask(shape, local, size * scale) > 0
    inside = np.zeros(shape, bool)
    ix1, iy1, ix2, iy2 = (np.array([w1 - x1, h1 - y1, w2 - x1, h2 - y1]) * scale).round().astype(int)
    inside[max(iy1, 0) : iy2, max(ix1, 0) : ix2] = True
    near = np.zeros(shape, np.uint8)
    reach = max(int(round(0.35 * size * scale)), 2)
    for tip in FINGERTIPS:
        cv2.circle(near, tuple(local[tip].astype(int)), reach, 1, -1)
    if seeding == "fingers":
        for chain in ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20)):
            cv2.polylines(near, [local[list(chain)].astype(np.int32)], False, 1, reach)
    near = near > 0
    if seeding == "fingers":
        mask = np.full(shape, cv2.GC_PR_BGD, np.uint8)
        candidate = near.copy()
    else:
        mask = np.where(inside, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
        candidate = inside.copy()
    if background is not None:
        bg = cv2.resize(background.image[y1:y2, x1:x2], (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
        known = cv2.resize(background.known[y1:y2, x1:x2].astype(np.uint8), (shape[1], shape[0]),
                           interpolation=cv2.INTER_NEAREST) > 0  # fmt: skip
        if (known & inside).mean() > 0.05:
            signed = crop.astype(np.int16) - bg.astype(np.int16)
            shift = np.median(signed[known & ~hand_px], axis=0) if (known & ~hand_px).any() else 0
            diff = np.abs(signed - shift).max(axis=2)  # auto exposure shifts every pixel alike
            candidate |= inside & known & (diff > MOVING_GREY)
            candidate &= ~(known & (diff < STILL_GREY) & ~near)
    mask[candidate] = cv2.GC_PR_FGD
    mask[hand_px] = cv2.GC_BGD
    if not (mask == cv2.GC_PR_FGD).any() or not (mask != cv2.GC_PR_FGD).any():
        return None
    fg = _grabcut_foreground(crop, mask)
    if fg is None:
        return None
    gap = 2 * max(int(round(TOUCH_GAP * size * scale)), 2) + 1  # the skin reaches past the widened bones
    fingers = np.zeros(shape, np.uint8)  # what holds: the fingers, not the wrist or the arm
    for chain in ((2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20)):
        cv2.polylines(fingers, [local[list(chain)].astype(np.int32)], False, 1, max(int(0.12 * size * scale), 2))
    touch = cv2.dilate(fingers, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (gap, gap))) > 0
    bridge = 2 * max(int(round(BRIDGE * size * scale)), 1) + 1  # faces of one object split by an edge or a finger
    joined = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (bridge, bridge)))
    joined |= fg
    count, labels, stats, _ = cv2.connectedComponentsWithStats(joined, connectivity=8)
    keep = [lab for lab in range(1, count) if touch[labels == lab].any()]
    if not keep:
        return None
    region = np.isin(labels, keep) & (fg > 0)
    box_hand = hand.box
    hand_area = (box_hand[2] - box_hand[0]) * (box_hand[3] - box_hand[1]) * scale * scale
    area = int(region.sum())
    if area < MIN_OBJECT_FRAC * hand_area or area > MAX_OBJECT_FRAC * inside.sum():
        return None
    ys, xs = np.nonzero(region)
    box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64) / scale + [x1, y1, x1, y1]
    return np.clip(box, 0, [width, height, width, height])


# ---- linking and interpolation -------------------------------------------------------------------
def link_hands(hands: list[HandSample], max_jump: float = 1.0) -> list[list[HandSample]]:
    """Chains of one hand over the sampled frames: same side, the centre within ``max_jump`` hand sizes."""
    chains: list[list[HandSample]] = []
    for frame in sorted({h.frame_index for h in hands}):
        current = [h for h in hands if h.frame_index == frame]
        open_chains = [c for c in chains if c[-1].frame_index < frame]
        used: set[int] = set()
        for hand in sorted(current, key=lambda h: -h.score):
            best, best_cost = None, np.inf
            for k, chain in enumerate(open_chains):
                if k in used:
                    continue
                last = chain[-1]
                jump = np.linalg.norm(_centre(last.box) - _centre(hand.box)) / max(hand_size(last.landmarks), 1.0)
                cost = jump + (0.5 if last.side != hand.side else 0.0)
                if jump <= max_jump and cost < best_cost:
                    best, best_cost = k, cost
            if best is None:
                chains.append([hand])
            else:
                used.add(best)
                open_chains[best].append(hand)
    return chains


def interpolate(chains: list[list[HandSample]], requested: np.ndarray, shape: tuple[int, int],
                with_objects: bool = True, max_gap: int = MAX_GAP, frames: np.ndarray | None = None,
                sample: np.ndarray | None = None, keyframes: np.ndarray | None = None) -> Tracks:  # fmt: skip
    """Hand and object boxes at every requested frame a chain spans (gaps up to ``max_gap`` frames bridged).

    With ``frames`` and ``sample`` the held object of the chain that holds one most often is also followed
    (:func:`follow`) through the sampled frames where its hand was not found. Object boxes that were not
    measured (interpolated, or bridging a dropped box) score 0.5 instead of 1 and are left out at the
    ``keyframes``, where the selection picks its instances: a guessed box is never the crop."""
    height, width = shape
    diagonal = float(np.hypot(height, width))
    frames_out, boxes, kinds, scores, contacts, sides, ids = [], [], [], [], [], [], []
    next_id = [0]

    def add(frame, box, kind, score, contact, side):
        ids.append(next_id[0])
        frames_out.append(int(frame))
        boxes.append(box)
        kinds.append(kind)
        scores.append(score)
        contacts.append(contact)
        sides.append(side)

    held: list[dict[int, np.ndarray]] = []
    measured: list[set[int]] = []
    for chain in chains:
        at = np.array([h.frame_index for h in chain])
        objects = _bridge([h.object_box for h in chain], at, max_gap) if with_objects else [None] * len(chain)
        held.append({int(f): box for f, box in zip(at, objects, strict=True) if box is not None})
        kept = _consistent([h.object_box for h in chain]) if with_objects else []
        measured.append({int(f) for f, box in zip(at, kept, strict=False) if box is not None})
        contact = []
        for k, obj in enumerate(objects):
            if obj is None:
                contact.append("none")
                continue
            shifts = [np.linalg.norm(_centre(obj) - _centre(objects[j])) for j in (k - 1, k + 1)
                      if 0 <= j < len(objects) and objects[j] is not None]  # fmt: skip
            contact.append("portable" if shifts and max(shifts) > MOVING_FRACTION * diagonal else "stationary")
        for k, hand in enumerate(chain):
            add(hand.frame_index, hand.box, "hand", hand.score, contact[k], hand.side)
            if k + 1 == len(chain) or at[k + 1] - at[k] > max_gap:
                continue
            between = requested[(requested > at[k]) & (requested < at[k + 1])]
            for frame in between:
                w = (frame - at[k]) / (at[k + 1] - at[k])
                near = k if w <= 0.5 else k + 1
                add(frame, (1 - w) * hand.box + w * chain[k + 1].box, "hand", min(hand.score, chain[k + 1].score),
                    contact[near], chain[near].side)  # fmt: skip
        next_id[0] += 1
    keep = [k for k, track in enumerate(held) if track]
    chains, held, measured = [chains[k] for k in keep], [held[k] for k in keep], [measured[k] for k in keep]
    if held and frames is not None and sample is not None:
        main = max(range(len(held)), key=lambda k: len(held[k]))
        before = set(held[main])
        held[main] = follow(frames, held[main], sample, [c for k, c in enumerate(chains) if k != main])
        measured[main] |= set(held[main]) - before
    pick = set() if keyframes is None else {int(f) for f in np.asarray(keyframes).ravel()}
    for track, sure in zip(held, measured, strict=True):
        at = np.array(sorted(track))
        for k, frame in enumerate(at):
            if int(frame) in sure or int(frame) not in pick:
                add(frame, track[int(frame)], "object", 1.0 if int(frame) in sure else 0.5, None, None)
            if k + 1 == len(at) or at[k + 1] - frame > max_gap:
                continue
            for between in requested[(requested > frame) & (requested < at[k + 1])]:
                if int(between) in pick:
                    continue
                w = (between - frame) / (at[k + 1] - frame)
                add(between, (1 - w) * track[int(frame)] + w * track[int(at[k + 1])], "object", 0.5, None, None)
        next_id[0] += 1
    if not frames_out:
        return Tracks.empty()
    return Tracks.from_boxes(frames_out, np.asarray(boxes), kinds, track_id=ids, score=scores, contact=contacts,
                             side=sides)  # fmt: skip


def follow(frames: np.ndarray, boxes: dict[int, np.ndarray], sample: np.ndarray,
           others: list[list[HandSample]]) -> dict[int, np.ndarray]:  # fmt: skip
    """``boxes`` (sampled frame -> the held object's box) extended to the sampled frames without one, forward
    and backward from the nearest box: GrabCut in a window around the last box (the object has not gone
    far in one sampled step), its largest foreground part, kept when it stands out from its surroundings
    (:func:`contrast`) and its size stays near the last box found beside the hand; a step that fails ends
    the run. Frames where another
    hand holds something are skipped."""
    height, width = frames.shape[1:3]
    out = dict(boxes)
    busy = {h.frame_index for chain in others for h in chain if h.object_box is not None}
    order = [int(i) for i in sample]
    for path in (order, order[::-1]):
        last = anchor = None
        for frame in path:
            if frame in out:
                last = out[frame]
                anchor = boxes.get(frame, anchor)
                continue
            if frame in busy:
                last = None
            if last is None or anchor is None:
                continue
            grow = FOLLOW_REACH * np.array([last[2] - last[0], last[3] - last[1]])
            window = _window(_centre(last), (last[2:] - last[:2]) / 2 + grow, width, height)
            box = segment_region(frames[frame], window)
            if (
                box is None
                or contrast(frames[frame], box, None) < MIN_CONTRAST
                or not 1 / FOLLOW_SIZE_RATIO <= _size_ratio(box, anchor) <= FOLLOW_SIZE_RATIO
            ):
                last = None
                continue
            out[frame] = box
            last = box
    return out


def segment_region(frame: np.ndarray, window: tuple[int, int, int, int]) -> np.ndarray | None:
    """GrabCut of ``window`` against a ring of context around it (no hand): the box of the largest
    foreground part, or None."""
    height, width = frame.shape[:2]
    w1, h1, w2, h2 = window
    if w2 - w1 < 8 or h2 - h1 < 8:
        return None
    ring = CONTEXT * max(w2 - w1, h2 - h1)
    x1, y1 = int(max(w1 - ring, 0)), int(max(h1 - ring, 0))
    x2, y2 = int(min(w2 + ring, width)), int(min(h2 + ring, height))
    scale = SEGMENT_SIDE / max(x2 - x1, y2 - y1)
    crop = cv2.resize(frame[y1:y2, x1:x2], None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    mask = np.full(crop.shape[:2], cv2.GC_BGD, np.uint8)
    ix1, iy1, ix2, iy2 = (np.array([w1 - x1, h1 - y1, w2 - x1, h2 - y1]) * scale).round().astype(int)
    mask[max(iy1, 0) : iy2, max(ix1, 0) : ix2] = cv2.GC_PR_FGD
    if (mask == cv2.GC_BGD).sum() < 16:
        return None
    fg = _grabcut_foreground(crop, mask)
    if fg is None:
        return None
    count, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if count < 2:
        return None
    x, y, w, h, _ = stats[1 + int(np.argmax(stats[1:, 4]))]
    box = np.array([x, y, x + w, y + h], np.float64) / scale + [x1, y1, x1, y1]
    return np.clip(box, 0, [width, height, width, height])


def _bridge(boxes: list[np.ndarray | None], at: np.ndarray, max_gap: int) -> list[np.ndarray | None]:
    """A chain's object boxes with the outliers dropped (:func:`_consistent`) and the misses filled from the
    nearest boxes on both sides when those are at most ``max_gap`` frames apart.

    >>> box = np.array([0.0, 0, 10, 10])
    >>> [None if b is None else float(b[0]) for b in _bridge([box, None, None, box + 6], np.arange(4), 5)]
    [0.0, 2.0, 4.0, 6.0]
    """
    out = _consistent(boxes)
    known = [k for k, box in enumerate(out) if box is not None]
    for left, right in zip(known, known[1:], strict=False):
        if right - left < 2 or at[right] - at[left] > max_gap:
            continue
        for k in range(left + 1, right):
            w = (at[k] - at[left]) / (at[right] - at[left])
            out[k] = (1 - w) * out[left] + w * out[right]
    return out


def _consistent(boxes: list[np.ndarray | None], reach: int = OUTLIER_REACH) -> list[np.ndarray | None]:
    """``boxes`` with those whose area is far from the median area of their neighbours (``reach`` boxes on
    either side) dropped: a part of the object (split by the fingers) or the background leaking in.

    >>> box = np.array([0.0, 0, 10, 10])
    >>> [b is None for b in _consistent([box, box, np.array([0.0, 0, 3, 3]), box, box])]
    [False, False, True, False, False]
    """
    areas = np.array([box_math.area(b)[0] if b is not None else np.nan for b in boxes])
    out = list(boxes)
    for k, area in enumerate(areas):
        if np.isnan(area):
            continue
        around = areas[max(k - reach, 0) : k + reach + 1]
        around = around[~np.isnan(around)]
        if len(around) >= 3 and not (
            OUTLIER_RATIO_LOW <= area / max(float(np.median(around)), 1.0) <= OUTLIER_RATIO_HIGH
        ):
            out[k] = None
    return out


def _size_ratio(box: np.ndarray, other: np.ndarray) -> float:
    return float(box_math.area(box)[0] / max(box_math.area(other)[0], 1.0))


def _centre(box: np.ndarray) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])


# ---- loading ---------------------------------------------------------------------------------------
INSTALL_HINT = "pip install --no-deps mediapipe==0.10.21 absl-py attrs flatbuffers 'protobuf>=4.25,<6'"


def _import_mediapipe():
    try:
        import mediapipe as mp
        from mediapipe.python.solutions import hands  # noqa: F401  (the legacy solution, with bundled models)
    except ImportError as err:
        message = f"detector hands needs MediaPipe with its bundled hand models ({err}); {INSTALL_HINT}"
        raise DetectorError(message) from err
    return mp


def _mediapipe_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("mediapipe")
    except Exception:  # noqa: BLE001  (not installed: the detector says so when it runs)
        return None


def available() -> bool:
    """True when MediaPipe hands can run here."""
    try:
        _import_mediapipe()
    except DetectorError:
        return False
    return True


SPEC_KEYS = ("stride", "model", "min_conf", "max_hands", "objects", "window", "pad", "mirrored", "static")


def parse_options(options: list[str]) -> tuple[dict, list[str]]:
    """Split ``key=value`` options into the hands' settings and the rest (for a combined detector).

    >>> parse_options(["stride=2", "model=lite", "object_threshold=0.2"])
    ({'stride': 2, 'model': 'lite'}, ['object_threshold=0.2'])
    """
    kwargs: dict = {}
    rest: list[str] = []
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or key not in SPEC_KEYS:
            rest.append(option)
            continue
        try:
            if key in ("stride", "max_hands"):
                kwargs[key] = int(value)
            elif key in ("min_conf", "window", "pad"):
                kwargs[key] = float(value)
            elif key in ("mirrored", "static"):
                if value not in ("true", "false"):
                    raise ValueError("expected true or false")
                kwargs[key] = value == "true"
            else:
                kwargs[key] = value
        except ValueError as err:
            raise DetectorError(f"hands option {option!r}: {err}") from err
    return kwargs, rest


def parse_spec(arg: str) -> HandsDetector:
    """``key=value,...`` (the part after ``hands:``) -> a :class:`HandsDetector`.

    >>> d = parse_spec("stride=2,model=lite")
    >>> d.stride, d.model, d.objects
    (2, 'lite', 'grabcut')
    """
    options = [part.strip() for part in arg.split(",") if part.strip()]
    kwargs, rest = parse_options(options)
    if rest:
        raise DetectorError(f"hands option {rest[0]!r}: expected key=value with key one of {', '.join(SPEC_KEYS)}")
    return HandsDetector(**kwargs)


@dataclass
class HandsZeroShotDetector:
    """``hands+zero-shot:MODEL``: hands (boxes, side, contact) from MediaPipe, objects from a zero-shot detector."""

    hands: HandsDetector
    objects: object  # a ZeroShotDetector
    name: str = "hands+zero-shot"
    needs_frames: bool = True
    uses_keyframes: bool = True

    def settings(self) -> dict:
        return {"name": self.name, "hands": self.hands.settings(), "objects": self.objects.settings()}

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str,
               keyframes: np.ndarray | None = None) -> Tracks:  # fmt: skip
        """MediaPipe hands at ``frame_indices`` (linked, interpolated), the zero-shot detector's objects at the
        sampled frames (unlinked: the tracker links them); a hand's contact comes from its overlap with them
        (:func:`~v2c_data.pipeline.detect_zero_shot.with_contact`) at the sampled frames, and from the nearest
        sampled frame of its track in between."""
        from v2c_data.pipeline.detect_zero_shot import with_contact

        requested = requested_frames(frames, frame_indices)
        if not requested.size:
            return Tracks.empty()
        hands = self.hands.detect(frames, requested, clip_id, keyframes)
        sample = sample_frames(requested, self.hands.stride, keyframes)
        found = self.objects.detect(frames, sample, clip_id)
        merged = Tracks.merge([hands[hands.is_hand], found[found.is_object]])
        at_sample = np.isin(merged.frame_index, sample)
        contact = np.full(len(merged), None, dtype=object)
        contact[np.flatnonzero(at_sample)] = with_contact(merged[at_sample]).contact
        for tid in np.unique(merged.track_id[merged.is_hand]):
            rows = np.flatnonzero(merged.is_hand & (merged.track_id == tid))
            known = rows[at_sample[rows]]
            for row in rows[~at_sample[rows]]:
                if known.size:
                    nearest = known[np.argmin(np.abs(merged.frame_index[known] - merged.frame_index[row]))]
                    contact[row] = contact[nearest]
                else:
                    contact[row] = "none"
        return replace(merged, contact=contact)


def parse_combined(arg: str) -> HandsZeroShotDetector:
    """``MODEL[,key=value...]`` (after ``hands+zero-shot:``): the hands' keys go to MediaPipe, the rest to
    the zero-shot detector."""
    from v2c_data.pipeline.detect_zero_shot import parse_spec as parse_zero_shot

    model, *options = [part.strip() for part in arg.split(",")]
    hands_kwargs, rest = parse_options(options)
    hands_kwargs["objects"] = "none"
    return HandsZeroShotDetector(HandsDetector(**hands_kwargs), parse_zero_shot(",".join([model, *rest])))
