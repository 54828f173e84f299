"""The ``hands+oid`` detector: MediaPipe hands and the Open Images SSD's proposal that the hand touches.

Made for real, hand-held footage (SSv2 clips, phone recordings), where frame differences (``motion``) see the
camera move and GrabCut beside the fingers (``hands``) cuts a patch out of the clutter.

**Sparse detection.** Both models run on every ``stride``-th requested frame only (the first and the last
included): MediaPipe's hand landmarker in static-image mode (every frame on its own: no state from frame to
frame or from clip to clip, so a clip gives the same boxes whatever ran before it in the worker), and the Open
Images SSD (:mod:`v2c_data.models.oid_ssd`), whose boxes are used class-agnostically (its 24 class names are
often wrong for a held object; the best one is kept as the track's ``label``) with its ``Person`` boxes (the
arm) apart.

**Association.** In each sampled frame every proposal gets a score (:func:`proposal_scores`): how many
fingertips lie on it (the hand touches it), how near it is to the fingers otherwise, how much of it lies outside
the hand (an object reaches past the fingers, the hand does not), the detector's confidence and how much of it
moves against the background (:func:`moving_share`), minus penalties for being the hand itself (a box the hand
fills), the arm (a ``Person`` box) or the background (most of the frame). One path through the sampled
frames, one proposal (or none) a frame, is then chosen by dynamic programming (:func:`choose_path`): the sum
of the scores plus how well consecutive boxes overlap once the camera's own motion between the frames is
undone (a homography from background corners tracked with optical flow, RANSAC; :func:`camera_motion`). Each
frame also offers the previous frame's best boxes again, moved with the camera, at a fraction of their score:
where the SSD loses the object (hidden by the hand, small, blurred) the path can carry it on. So the object
stays chosen while the hand hides it or leaves it for a moment, and a camera pan does not move it to another
box.

**The target.** The paper's second role (P2, the stationary object the held one ends near: the box it is
dropped into, the mirror it is held to) gets a track of its own (:func:`choose_target`): the proposal beside
the held object's path that best holds it, is not the object, a hand or the arm, does not move and is seen
again in the other sampled frames, carried to every sampled frame with the camera's motion alone. It is offered
only while its path length and vertical variance stay below the object's (:func:`stays_placeable`), so that it
never changes which track the selection takes as the object.

**Tracking between.** Hand boxes are linked over the sampled frames (same side, near), the object's boxes
come as one track and the target's as another; the frames in between get boxes interpolated linearly, and
the ends are held for up to ``stride - 1`` frames (these boxes and the carried ones score 0.5: not
measured). Where MediaPipe finds no hand, a confident, hand-sized ``Person`` box of the SSD that moves (camera
motion undone; the one that moves most) is taken as one (:func:`arm_hands`). The selection (:mod:`.select`,
the paper's Eq. 8-10) then chooses from these tracks as from any detector's.

Spec: ``hands+oid`` or ``hands+oid:key=value,...``, keys ``stride`` (default 6), ``model`` (``lite`` |
``full``), ``min_conf`` (0.3), ``min_score`` (the SSD's, 0.03), ``pad`` (0.2), ``target`` (1; 0: no target
track). Needs ``mediapipe`` (see :mod:`.detect_hands`), ``ai-edge-litert`` and the SSD's weights
(``make weights``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from v2c_data.pipeline import boxes as box_math
from v2c_data.pipeline.detect_base import DetectorError
from v2c_data.pipeline.detect_hands import (
    FINGERTIPS,
    HandSample,
    HandsDetector,
    hand_size,
    link_hands,
    requested_frames,
)
from v2c_data.pipeline.tracks import Tracks

TOUCH_REACH = 0.15  # of the hand's size: a fingertip this close to a box touches it
NEAR_SCALE = 1.0  # hand sizes over which the nearness to the fingers falls by 1/e
HAND_FILL = 0.8  # a proposal this much covered by a hand box, and not much larger than it, is the hand
ARM_IOU = 0.7  # a proposal overlapping a ``Person`` box this much is the arm
BACKGROUND_FRAC = 0.55  # of the frame's area: larger proposals are penalised (a table, the floor)
CONTINUITY = 1.0  # weight of consecutive boxes' overlap in the path
SIZE_CHANGE = 0.3  # penalty per unit of |log area ratio| between consecutive boxes
CANDIDATES = 8  # proposals a sampled frame offers the path (the best scored)
ARM_HAND_SCORE, ARM_HAND_FRAC = 0.2, 0.5  # a Person box this confident and at most this large is a hand
ARM_HAND_MOVING = 0.15  # ... when at least this share of it moves (camera motion undone): a hand moves
CARRY, CARRIED = 0.3, 2  # the previous frame's best CARRIED boxes are offered again, at CARRY times their score
MAX_GAP = 30  # frames between two measured boxes of one track that are bridged by interpolation
CORNERS = 120  # background corners tracked for the camera motion
MOVING_GREY = 30  # grey change (0-255) of a pixel, camera motion undone, that counts as the scene moving
WEIGHTS = {"touch": 1.0, "near": 0.5, "outside": 1.0, "score": 1.0, "moving": 0.5, "hand": 0.8, "arm": 0.5,
           "background": 2.0}
"""How the proposal score weighs its terms (see :func:`proposal_scores`)."""
TARGET_WEIGHTS = {"score": 1.0, "near": 0.5, "holds": 0.5, "moving": 1.0, "same": 2.0, "hand": 0.8, "arm": 0.5}
"""How the target's score weighs its terms (see :func:`target_scores`)."""
SAME_IOU = 0.5  # a proposal overlapping the held object's box this much is the object, not the target
TARGET_SUPPORT = 1.0  # weight of the other frames' agreement with a target box
SUPPORT_FRAMES = 8  # sampled frames on either side that are asked for that agreement (linear cost in long clips)


@dataclass
class HandsOidDetector:
    """MediaPipe hands plus the touched Open Images SSD proposal (see the module docstring).

    stride: run both models on every ``stride``-th requested frame. Raising it makes detection cheaper but
        interpolated boxes lag fast hands and objects; 1 runs them on every frame.
    model, min_conf, pad: the MediaPipe hand model (``lite`` | ``full``), its detection confidence (raising it
        drops blurred, cut-off hands; lowering it lets hand-like clutter in) and the hand box's padding.
    min_score: the SSD's lowest proposal confidence. Raising it keeps only boxes of classes it knows; lowering
        it offers more clutter to the association.
    target: propose a target (P2) track beside the held object (see the module docstring); False gives the
        object and hand tracks only.
    """

    stride: int = 6
    model: str = "full"
    min_conf: float = 0.3
    min_score: float = 0.03
    pad: float = 0.2
    target: bool = True
    name: str = "hands+oid"
    needs_frames: bool = True
    _ssd: object = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise DetectorError(f"hands+oid stride must be >= 1, got {self.stride}")
        if not 0 <= self.min_score < 1:
            raise DetectorError(f"hands+oid min_score must lie in [0, 1), got {self.min_score}")
        self._hands = HandsDetector(stride=1, model=self.model, min_conf=self.min_conf, objects="none", pad=self.pad,
                                    static=True)  # fmt: skip

    def settings(self) -> dict:
        from v2c_data.models.weights import WEIGHTS as FILES

        return {"name": self.name, "stride": self.stride, "min_score": self.min_score, "target": self.target,
                "hands": self._hands.settings(), "oid_ssd_sha256": FILES["oid-ssd"].sha256}  # fmt: skip

    def ssd(self):
        """The Open Images SSD, loaded once per process (:class:`DetectorError` naming ``make weights`` when its
        weights or LiteRT are missing)."""
        if self._ssd is None:
            from v2c_data.models.oid_ssd import OidSsd
            from v2c_data.models.weights import WeightsError

            try:
                self._ssd = OidSsd(min_score=self.min_score)
            except (WeightsError, ImportError) as err:
                raise DetectorError(f"detector {self.name}: {err}") from err
        return self._ssd

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str) -> Tracks:
        """Hand and object boxes at ``frame_indices`` of ``frames`` (T, H, W, 3) BGR."""
        requested = requested_frames(frames, frame_indices)
        if not requested.size:
            return Tracks.empty()
        ssd = self.ssd()
        sample = np.unique(np.r_[requested[:: self.stride], requested[-1]])
        hands = self._hands.hands_at(frames, sample)
        by_frame = {int(f): [h for h in hands if h.frame_index == f] for f in sample}
        proposals = {int(f): ssd.propose(frames[int(f)]) for f in sample}
        shape = frames.shape[1:3]
        motion = camera_motion(frames, sample, by_frame)
        moving, person_moving = moving_share(frames, sample, motion, proposals)
        path = choose_path(sample, proposals, by_frame, shape, motion, moving)
        target = choose_target(sample, proposals, by_frame, path, motion, moving) if self.target else {}
        hold = self.stride - 1
        parts = []
        for track_id, chain in enumerate(link_hands(hands)):
            at = [h.frame_index for h in chain]
            rows = spread(at, [h.box for h in chain], requested, hold)
            sides = {h.frame_index: h.side for h in chain}
            parts.append(_rows_to_tracks(rows, "hand", track_id, side=lambda f, s=sides, a=at: s[_nearest(a, f)]))
        for chain in arm_hands(proposals, by_frame, shape, person_moving):
            at = sorted(chain)
            parts.append(_rows_to_tracks(spread(at, [chain[f] for f in at], requested, hold), "hand", len(parts)))
        object_rows: list = []
        for track in (path, target):  # the held object, then the target where it stays placeable
            if not track:
                continue
            at = sorted(track)
            rows = spread(at, [track[f][0] for f in at], requested, hold)
            rows = [(f, box, measured and track[f][2]) for f, box, measured in rows]  # a carried box: not measured
            if track is target and not stays_placeable(rows, object_rows):
                break
            object_rows = rows
            labels = {f: track[f][1] for f in at if track[f][2]}
            parts.append(_rows_to_tracks(rows, "object", len(parts),
                                         label=lambda f, m, lb=labels: lb.get(f) if m else None))  # fmt: skip
        return Tracks.merge(parts) if parts else Tracks.empty()


def _nearest(at: list[int], frame: int) -> int:
    return min(at, key=lambda f: (abs(f - frame), f))


def _rows_to_tracks(rows: list[tuple[int, np.ndarray, bool]], kind: str, track_id: int, side=None,
                    label=None) -> Tracks:  # fmt: skip
    """One track's ``(frame, box, measured)`` rows as :class:`Tracks` (score 1 measured, 0.5 interpolated)."""
    frames = [f for f, _, _ in rows]
    return Tracks.from_boxes(
        frames, np.array([b for _, b, _ in rows], np.float64), [kind] * len(rows), track_id=[track_id] * len(rows),
        score=[1.0 if m else 0.5 for _, _, m in rows],
        contact=["none" if kind == "hand" else None] * len(rows),
        side=[side(f) if side else None for f in frames],
        label=[label(f, m) if label else None for f, _, m in rows],
    )  # fmt: skip


def spread(at: list[int], boxes: list[np.ndarray], requested: np.ndarray, hold: int,
           max_gap: int = MAX_GAP) -> list[tuple[int, np.ndarray, bool]]:  # fmt: skip
    """``(frame, box, measured)`` at every requested frame from ``hold`` frames before the first measured box
    to ``hold`` after the last: measured boxes as they are, linear interpolation between two measured boxes at
    most ``max_gap`` frames apart, the end boxes held.

    >>> rows = spread([2, 6], [np.zeros(4), np.full(4, 4.0)], np.arange(10), 1)
    >>> [(f, float(b[0]), m) for f, b, m in rows][:3], [(f, float(b[0]), m) for f, b, m in rows][-3:]
    ([(1, 0.0, False), (2, 0.0, True), (3, 1.0, False)], [(5, 3.0, False), (6, 4.0, True), (7, 4.0, False)])
    """
    out: list[tuple[int, np.ndarray, bool]] = []
    first, last = at[0], at[-1]
    for frame in requested[(requested >= first - hold) & (requested < first)]:
        out.append((int(frame), boxes[0], False))
    for k, frame in enumerate(at):
        out.append((int(frame), np.asarray(boxes[k], np.float64), True))
        if k + 1 < len(at) and at[k + 1] - frame <= max_gap:
            nxt = at[k + 1]
            for between in requested[(requested > frame) & (requested < nxt)]:
                w = (between - frame) / (nxt - frame)
                out.append((int(between), (1 - w) * boxes[k] + w * boxes[k + 1], False))
    for frame in requested[(requested > last) & (requested <= last + hold)]:
        out.append((int(frame), boxes[-1], False))
    return out


def arm_hands(proposals: dict, hands: dict[int, list[HandSample]], shape: tuple[int, int],
              moving: dict | None = None) -> list[dict]:  # fmt: skip
    """Hand boxes where MediaPipe found none: among the SSD's ``Person`` boxes of the frame that are confident
    (:data:`ARM_HAND_SCORE`), no larger than :data:`ARM_HAND_FRAC` of the frame (in a close-up of a manipulation
    the person seen is the hand and its wrist) and moving (``moving[f]``, :func:`moving_share`'s share of moving
    pixels, camera motion undone, at least :data:`ARM_HAND_MOVING`), the one whose score plus moving share is
    highest: a hand moves, the dark patch or the furniture the SSD also calls a person does not (on the tuned
    real clips the stand-ins that were a hand moved 0.23-0.63, the others 0-0.07 but one). They are linked over
    consecutive sampled frames while they overlap. They count as hands for the selection (its hand overlap) but
    do not seed the association, which needs the fingertips. Returns chains of frame -> box."""
    height, width = shape
    chains: list[dict] = []
    last = None
    for f in sorted(proposals):
        p = proposals[f]
        fits = (p.person_score >= ARM_HAND_SCORE) & (box_math.area(p.person_xyxy) <= ARM_HAND_FRAC * height * width)
        if moving is not None:
            fits &= moving[f] >= ARM_HAND_MOVING
        if hands.get(f) or not fits.any():
            last = None
            continue
        rank = p.person_score + (moving[f] if moving is not None else 0.0)
        box = p.person_xyxy[np.flatnonzero(fits)[np.argmax(rank[fits])]]
        if last is not None and box_math.iou(box[None], last[None])[0, 0] > 0.1:
            chains[-1][f] = box
        else:
            chains.append({f: box})
        last = box
    return chains


# ---- association ----------------------------------------------------------------------------------
def proposal_scores(xyxy: np.ndarray, score: np.ndarray, person_xyxy: np.ndarray, hands: list[HandSample],
                    shape: tuple[int, int], moving: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """How likely each proposal (n, 4) is the object a hand in the frame touches (higher is likelier)::

        touch * (share of fingertips on the box) + near * exp(-gap to the fingers / hand size)
        + outside * (share of the box outside the hand, when touched or near) + score * confidence
        + moving * (share of the box that moves against the background, ``moving``)
        - hand * (the box is a hand) - arm * (the box is a Person box) - background * (area beyond 55 %)

    with :data:`WEIGHTS`. Without a hand in the frame only the confidence, the motion and the penalties count.

    >>> hand = HandSample(0, np.array([[50.0, 50], *[[60.0, 40]] * 19, [62.0, 42]]), "right", 1.0,
    ...                   np.array([45.0, 35, 67, 55]))
    >>> boxes = np.array([[58.0, 30, 90, 60], [150.0, 150, 190, 190], [0.0, 0, 200, 200]])
    >>> s = proposal_scores(boxes, np.array([0.1, 0.1, 0.1]), np.zeros((0, 4)), [hand], (200, 200))
    >>> int(np.argmax(s))
    0
    """
    height, width = shape
    n = len(xyxy)
    out = WEIGHTS["score"] * np.asarray(score, np.float64)
    if not n:
        return out
    if moving is not None:
        out += WEIGHTS["moving"] * np.asarray(moving, np.float64)
    areas = box_math.area(xyxy)
    frac = areas / float(height * width)
    out -= WEIGHTS["background"] * np.clip(frac - BACKGROUND_FRAC, 0, None)
    if len(person_xyxy):
        out -= WEIGHTS["arm"] * (box_math.iou(xyxy, person_xyxy).max(1) > ARM_IOU)
    touch = np.zeros(n)
    near = np.zeros(n)
    outside = np.zeros(n)
    is_hand = np.zeros(n, bool)
    for hand in hands:
        size = hand_size(hand.landmarks)
        reach = TOUCH_REACH * size
        tips = hand.landmarks[list(FINGERTIPS)]
        grown = xyxy + np.array([-reach, -reach, reach, reach])
        inside = ((tips[None, :, 0] >= grown[:, None, 0]) & (tips[None, :, 0] <= grown[:, None, 2])
                  & (tips[None, :, 1] >= grown[:, None, 1]) & (tips[None, :, 1] <= grown[:, None, 3]))  # fmt: skip
        touch = np.maximum(touch, inside.mean(1))
        dx = np.maximum(np.maximum(xyxy[:, None, 0] - tips[None, :, 0], tips[None, :, 0] - xyxy[:, None, 2]), 0)
        dy = np.maximum(np.maximum(xyxy[:, None, 1] - tips[None, :, 1], tips[None, :, 1] - xyxy[:, None, 3]), 0)
        gap = np.hypot(dx, dy).min(1)
        near = np.maximum(near, np.exp(-gap / (NEAR_SCALE * size)))
        covered = box_math.intersection_over_smaller(xyxy, hand.box[None])[:, 0]
        inter = covered * np.minimum(areas, box_math.area(hand.box)[0])
        outside = np.maximum(outside, (1.0 - inter / np.maximum(areas, 1.0)) * np.maximum(inside.mean(1), near))
        is_hand |= (covered > HAND_FILL) & (areas < 1.5 * box_math.area(hand.box)[0]) & (
            areas > 0.4 * box_math.area(hand.box)[0]
        )
    return (out + WEIGHTS["touch"] * touch + WEIGHTS["near"] * near + WEIGHTS["outside"] * outside
            - WEIGHTS["hand"] * is_hand)


def choose_path(sample: np.ndarray, proposals: dict, hands: dict[int, list[HandSample]], shape: tuple[int, int],
                motion: dict[int, np.ndarray] | None = None,
                moving: dict[int, np.ndarray] | None = None) -> dict[int, tuple[np.ndarray, str, bool]]:  # fmt: skip
    """The held object over the sampled frames: frame -> (box, class name, measured), by dynamic programming
    over each frame's best :data:`CANDIDATES` proposals, the previous frame's best :data:`CARRIED` boxes moved
    with the camera (not measured) and "none" (see the module docstring). ``motion[f]`` maps the previous sampled
    frame's pixels onto frame ``f``'s (the camera's motion; identity when absent); ``moving[f]`` is
    :func:`moving_share`. Empty when no frame has a proposal."""
    frames = [int(f) for f in sample]
    states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # per frame: boxes, unary, labels
    fresh: list[int] = []  # per frame: how many of its states are its own proposals (the rest are carried)
    for f in frames:
        p = proposals[f]
        unary = proposal_scores(p.xyxy, p.score, p.person_xyxy, hands.get(f, []), shape,
                                None if moving is None else moving.get(f))
        order = np.argsort(-unary, kind="stable")[:CANDIDATES]
        boxes, unary, labels = p.xyxy[order], unary[order], p.label[order]
        fresh.append(len(boxes))
        if states and CARRY > 0 and len(states[-1][0]):
            # the previous frame's best boxes, moved with the camera: the object where the SSD lost it
            prev_boxes, prev_unary, prev_labels = (part[:CARRIED] for part in states[-1])
            carried = _warp(prev_boxes, motion.get(f) if motion else None)
            boxes = np.concatenate([boxes, carried])
            unary = np.concatenate([unary, CARRY * np.minimum(prev_unary, unary.max(initial=0.0))])
            labels = np.concatenate([labels, prev_labels])
        states.append((boxes, unary, labels))
    if not any(len(s[0]) for s in states):
        return {}
    # value[k][j]: best total ending in state j of frame k (the last state of each frame is "none", unary 0)
    value = [np.r_[states[0][1], 0.0]]
    back: list[np.ndarray] = []
    for k in range(1, len(frames)):
        prev_boxes, (boxes, unary, _) = states[k - 1][0], states[k]
        warped = _warp(prev_boxes, motion.get(frames[k]) if motion else None)
        pair = np.zeros((len(prev_boxes) + 1, len(boxes) + 1))
        if len(prev_boxes) and len(boxes):
            overlap = box_math.iou(warped, boxes)
            ratio = np.abs(np.log(np.maximum(box_math.area(boxes), 1.0)[None] / np.maximum(
                box_math.area(warped), 1.0)[:, None]))  # fmt: skip
            pair[:-1, :-1] = CONTINUITY * overlap - SIZE_CHANGE * ratio
        total = value[-1][:, None] + pair
        back.append(np.argmax(total, 0))
        value.append(total.max(0) + np.r_[unary, 0.0])
    j = int(np.argmax(value[-1]))
    path: dict[int, tuple[np.ndarray, str]] = {}
    for k in range(len(frames) - 1, -1, -1):
        boxes, _, labels = states[k]
        if j < len(boxes):
            path[frames[k]] = (boxes[j], str(labels[j]), j < fresh[k])
        if k:
            j = int(back[k - 1][j])
    return path


def target_scores(xyxy: np.ndarray, score: np.ndarray, person_xyxy: np.ndarray, hands: list[HandSample],
                  object_box: np.ndarray | None, moving: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """How likely each proposal (n, 4) is the target (P2: the stationary object the held one is moved to or
    next to), given the held object's box in the frame (``object_box``; None: not known there)::

        score * confidence + near * exp(-gap to the object / the object's size) + holds * (share of the
        object inside the box) - moving * (share of the box that moves) - same * (the box is the object)
        - hand * (the box is a hand) - arm * (the box is a Person box)

    with :data:`TARGET_WEIGHTS`. Unlike the object's score, a box filling the frame is not penalised: a target
    may be the surface the object is put on.

    >>> obj = np.array([100.0, 100, 140, 140])
    >>> boxes = np.array([[100.0, 100, 140, 140], [140.0, 90, 200, 150], [0.0, 0, 20, 20]])
    >>> s = target_scores(boxes, np.full(3, 0.1), np.zeros((0, 4)), [], obj)
    >>> int(np.argmax(s))
    1
    """
    w = TARGET_WEIGHTS
    out = w["score"] * np.asarray(score, np.float64)
    if not len(xyxy):
        return out
    if moving is not None:
        out -= w["moving"] * np.asarray(moving, np.float64)
    if len(person_xyxy):
        out -= w["arm"] * (box_math.iou(xyxy, person_xyxy).max(1) > ARM_IOU)
    areas = box_math.area(xyxy)
    for hand in hands:
        covered = box_math.intersection_over_smaller(xyxy, hand.box[None])[:, 0]
        hand_area = box_math.area(hand.box)[0]
        out -= w["hand"] * ((covered > HAND_FILL) & (areas < 1.5 * hand_area))
    if object_box is None:
        return out
    ob = np.asarray(object_box, np.float64)[None]
    inside = box_math.intersection_over_smaller(xyxy, ob)[:, 0]
    part = (areas <= box_math.area(ob)[0]) & (inside > HAND_FILL)  # a part of the object's box
    out -= w["same"] * ((box_math.iou(xyxy, ob)[:, 0] > SAME_IOU) | part)
    size = max(float(ob[0, 2] - ob[0, 0]), float(ob[0, 3] - ob[0, 1]), 1.0)
    dx = np.maximum(np.maximum(xyxy[:, 0] - ob[0, 2], ob[0, 0] - xyxy[:, 2]), 0)
    dy = np.maximum(np.maximum(xyxy[:, 1] - ob[0, 3], ob[0, 1] - xyxy[:, 3]), 0)
    out += w["near"] * np.exp(-np.hypot(dx, dy) / size)
    inter = box_math.intersection_over_smaller(xyxy, ob)[:, 0] * np.minimum(areas, box_math.area(ob)[0])
    out += w["holds"] * inter / max(float(box_math.area(ob)[0]), 1.0)
    return out


def choose_target(sample: np.ndarray, proposals: dict, hands: dict[int, list[HandSample]], path: dict,
                  motion: dict[int, np.ndarray] | None = None,
                  moving: dict[int, np.ndarray] | None = None) -> dict[int, tuple[np.ndarray, str, bool]]:  # fmt: skip
    """The target (P2) over the sampled frames, frame -> (box, class name, measured): one stationary box, the
    proposal with the best :func:`target_scores` (against the held object's ``path`` box of its frame, the
    nearest one where a frame has none) plus its support (how well the proposals of the :data:`SUPPORT_FRAMES`
    sampled frames on either side overlap it once the camera's motion is undone), carried to every sampled
    frame with the camera's motion (measured in its own frame only). So the target moves only as the camera
    does, and the paper's roles keep it placeable (P2).
    Empty without an object path or a proposal with a positive value."""
    if not path:
        return {}
    at = sorted(path)
    frames = [int(f) for f in sample]
    carried = _carry_all(frames, motion or {})
    best = None  # (value, frame, row)
    for k, f in enumerate(frames):
        p = proposals[f]
        if not len(p.xyxy):
            continue
        unary = target_scores(p.xyxy, p.score, p.person_xyxy, hands.get(f, []), path[_nearest(at, f)][0],
                              None if moving is None else moving.get(f))  # fmt: skip
        support = np.zeros(len(p.xyxy))
        others = [j for j in range(max(k - SUPPORT_FRAMES, 0), min(k + SUPPORT_FRAMES + 1, len(frames))) if j != k]
        for j in others:
            if len(proposals[frames[j]].xyxy):
                moved = _warp(p.xyxy, carried(k, j))
                support += box_math.iou(moved, proposals[frames[j]].xyxy).max(1)
        value = unary + TARGET_SUPPORT * support / max(len(others), 1)
        row = int(np.argmax(value))
        if best is None or value[row] > best[0]:
            best = (float(value[row]), k, row)
    if best is None or best[0] <= 0:
        return {}
    _, k, row = best
    anchor = proposals[frames[k]]
    label = str(anchor.label[row])
    return {g: (anchor.xyxy[row] if j == k else _warp(anchor.xyxy[row][None], carried(k, j))[0], label, j == k)
            for j, g in enumerate(frames)}  # fmt: skip


def stays_placeable(target_rows: list, object_rows: list, rel: float = 0.5) -> bool:
    """Whether a target track of ``(frame, box, measured)`` rows leaves the held object's selection as it is:
    its path length D and vertical variance V of the centre (the selection's, :mod:`.select`) both below the
    object track's and one of them at most ``rel`` of it (the selection's relative thresholds), so that the
    paper's roles keep it placeable (P2) and the object the one that moves most.

    >>> box = lambda x, y: np.array([x, y, x + 10.0, y + 10.0])
    >>> obj = [(f, box(10 * f, 5 * f), True) for f in range(5)]
    >>> stays_placeable([(f, box(100, 100), True) for f in range(5)], obj)
    True
    >>> stays_placeable([(f, box(10 * f, 100 + 5 * f), True) for f in range(5)], obj)
    False
    """

    def stats(rows: list) -> tuple[float, float]:
        centres = np.array([[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2] for _, b, _ in sorted(rows, key=lambda r: r[0])])
        if len(centres) < 2:
            return 0.0, 0.0
        return float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()), float(centres[:, 1].var())

    (d_t, v_t), (d_o, v_o) = stats(target_rows), stats(object_rows)
    return d_t < d_o and v_t < v_o and (d_t <= rel * d_o or v_t <= rel * v_o)


def _carry_all(frames: list[int], motion: dict[int, np.ndarray]):
    """``carried(k, j)``: the homography from sampled frame ``frames[k]``'s pixels to ``frames[j]``'s, chained
    from ``motion`` (identity where a step is missing)."""
    steps = [np.eye(3)] + [motion.get(f, np.eye(3)) for f in frames[1:]]
    to_first = [np.eye(3)]  # frame j -> frame 0
    for j in range(1, len(frames)):
        try:
            to_first.append(to_first[-1] @ np.linalg.inv(steps[j]))
        except np.linalg.LinAlgError:
            to_first.append(to_first[-1])

    def carried(k: int, j: int) -> np.ndarray:
        return np.linalg.inv(to_first[j]) @ to_first[k]

    return carried


def _warp(xyxy: np.ndarray, homography: np.ndarray | None) -> np.ndarray:
    """Boxes moved by a 3x3 homography: the box around their four warped corners."""
    if homography is None or not len(xyxy):
        return xyxy
    corners = np.stack([xyxy[:, [0, 1]], xyxy[:, [2, 1]], xyxy[:, [2, 3]], xyxy[:, [0, 3]]], 1).reshape(-1, 1, 2)
    moved = cv2.perspectiveTransform(corners.astype(np.float64), homography).reshape(-1, 4, 2)
    return np.concatenate([moved.min(1), moved.max(1)], 1)


def camera_motion(frames: np.ndarray, sample: np.ndarray,
                  hands: dict[int, list[HandSample]]) -> dict[int, np.ndarray]:  # fmt: skip
    """Per sampled frame (but the first), the homography from the previous sampled frame's pixels to its own:
    corners away from the hands tracked with pyramidal Lucas-Kanade flow, fitted with RANSAC. Frames where too
    few corners follow are left out (no motion assumed)."""
    out: dict[int, np.ndarray] = {}
    grays = {int(f): cv2.cvtColor(np.asarray(frames[int(f)]), cv2.COLOR_BGR2GRAY) for f in sample}
    height, width = frames.shape[1:3]
    order = [int(f) for f in sample]
    for prev_f, f in zip(order, order[1:], strict=False):
        mask = np.full((height, width), 255, np.uint8)
        for hand in hands.get(prev_f, []):
            x1, y1, x2, y2 = hand.box.astype(int)
            mask[max(y1, 0) : y2, max(x1, 0) : x2] = 0
        points = cv2.goodFeaturesToTrack(grays[prev_f], CORNERS, 0.01, 8, mask=mask)
        if points is None or len(points) < 8:
            continue
        moved, status, _ = cv2.calcOpticalFlowPyrLK(grays[prev_f], grays[f], points, None)
        good = status.ravel() == 1
        if good.sum() >= 8:
            homography, _ = cv2.findHomography(points[good], moved[good], cv2.RANSAC, 3.0)
            if homography is not None:
                out[f] = homography
    return out


def moving_share(frames: np.ndarray, sample: np.ndarray, motion: dict[int, np.ndarray],
                 proposals: dict) -> tuple[dict, dict]:  # fmt: skip
    """Per sampled frame, the share of each proposal's pixels, and of each ``Person`` box's, that changed against
    the neighbouring sampled frame once the camera's motion is undone (:func:`camera_motion`): what moved in the
    scene, not with the camera. The first frame is compared with the second, every other one with the one
    before. Returns ``(proposals' shares, Person boxes' shares)``, frame -> array."""
    order = [int(f) for f in sample]
    out, people = {}, {}
    height, width = frames.shape[1:3]
    for k, f in enumerate(order):
        p = proposals[f]
        if len(order) < 2 or not (len(p.xyxy) or len(p.person_xyxy)):
            out[f], people[f] = np.zeros(len(p.xyxy)), np.zeros(len(p.person_xyxy))
            continue
        other = order[k - 1] if k else order[1]
        homography = motion.get(f if k else other)
        a = cv2.GaussianBlur(cv2.cvtColor(np.asarray(frames[other]), cv2.COLOR_BGR2GRAY), (5, 5), 0)
        b = cv2.GaussianBlur(cv2.cvtColor(np.asarray(frames[f]), cv2.COLOR_BGR2GRAY), (5, 5), 0)
        if homography is not None:
            if not k:  # frame f is before ``other``: bring ``other`` back onto f
                homography = np.linalg.inv(homography)
            a = cv2.warpPerspective(a, homography, (width, height), borderMode=cv2.BORDER_REPLICATE)
        changed = (cv2.absdiff(a, b) > MOVING_GREY).astype(np.float64)
        integral = cv2.integral(changed)
        out[f], people[f] = (_share(integral, xyxy, width, height) for xyxy in (p.xyxy, p.person_xyxy))
    return out, people


def _share(integral: np.ndarray, xyxy: np.ndarray, width: int, height: int) -> np.ndarray:
    """The mean of an image inside each box, from its integral image."""
    x1, y1, x2, y2 = np.round(np.asarray(xyxy).reshape(-1, 4)).astype(int).clip(0, [width, height, width, height]).T
    inside = integral[y2, x2] - integral[y1, x2] - integral[y2, x1] + integral[y1, x1]
    return inside / np.maximum((x2 - x1) * (y2 - y1), 1)


SPEC_KEYS = ("stride", "model", "min_conf", "min_score", "pad", "target")


def parse_spec(arg: str) -> HandsOidDetector:
    """``key=value,...`` (the part after ``hands+oid:``) -> a :class:`HandsOidDetector`.

    >>> d = parse_spec("stride=2,model=lite")
    >>> d.stride, d.model, d.min_score
    (2, 'lite', 0.03)
    """
    kwargs: dict = {}
    for option in (part.strip() for part in arg.split(",") if part.strip()):
        key, sep, value = option.partition("=")
        if not sep or key not in SPEC_KEYS:
            expected = ", ".join(SPEC_KEYS)
            raise DetectorError(f"hands+oid option {option!r}: expected key=value with key one of {expected}")
        try:
            if key == "target":
                if value not in ("0", "1"):
                    raise ValueError("expected 0 or 1")
                kwargs[key] = value == "1"
            else:
                kwargs[key] = int(value) if key == "stride" else value if key == "model" else float(value)
        except ValueError as err:
            raise DetectorError(f"hands+oid option {option!r}: {err}") from err
    return HandsOidDetector(**kwargs)
