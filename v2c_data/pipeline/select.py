"""Object selection, the method's two stages, vectorised over the boxes of many clips at once.

**Stage 1, functional roles.** For each object track ``o`` with box centres ``c_t`` (in time order)::

    D(o) = sum_t || c_t - c_{t-1} ||_2          (path length, pixels)
    V(o) = Var_t( c_t^y )                        (vertical variance, pixels^2)

``o`` is pickable (P1) when ``D(o) > tau_D`` and ``V(o) > tau_V``, else placeable (P2). The thresholds are
*relative* to the clip's own tracks, as in the paper: ``tau_D = max(rel_displacement * max_o D(o),
min_displacement)`` and ``tau_V = max(rel_vertical * max_o V(o), min_vertical)``, the maxima taken over
the clip's usable object tracks. The object that moves and lifts most is always P1 unless it barely moves
at all (the absolute floors); an object is P1 alongside it only if it moves comparably.

**Stage 2, instance quality.** Within each role, the instance (a track's box in one frame) maximising
``alpha * B(o) - beta * IoU(o, h)`` is chosen, where ``B`` is the variance of the Laplacian of the crop
(sharpness) and ``IoU(o, h)`` the largest IoU with a hand box in the same frame (occlusion). ``B`` is
divided by the clip's largest ``B`` so both terms lie in [0, 1] and ``alpha = beta = 1`` weighs them
equally, as the paper intends (set ``normalize_blur=False`` for raw variances). Trajectories may be
tracked over more frames than the keyframes (``v2c predict`` tracks every decoded frame so that fast or
briefly hidden objects keep one identity); ``instances`` then restricts the candidate instances to the
keyframe boxes, and a track with no box at a keyframe offers all of its boxes.

The object of the command is the best P1 instance and the target the best P2 instance. When no track is
pickable (a push or a slide: the object moves but does not rise) the object is the best instance of the
track that moved most, and there is no target. The method handles at most two interacting objects: a clip with more than
``max_objects`` usable tracks that touch a hand box is reported as ``too_many_objects`` and nothing is
chosen; a clip whose object tracks are all shorter than ``min_track_boxes`` as ``no_usable_track``.

>>> from v2c_data.testing import make_tracks
>>> sel = select(make_tracks())
>>> sel.status, sel.object.track_id, sel.target.track_id
('ok', 1, 2)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v2c_data.pipeline.boxes import crop as crop_box
from v2c_data.pipeline.boxes import iou_rowwise
from v2c_data.pipeline.tracks import Tracks


@dataclass(frozen=True)
class SelectionParams:
    """Thresholds of the object selection (see the module docstring).

    rel_displacement, rel_vertical: fractions of the clip's largest D and V that make ``tau_D``, ``tau_V``.
        Raising them makes P1 stricter (only the dominant mover is pickable, others become targets);
        lowering them lets more tracks be pickable (a jittering container can compete with the object).
    min_displacement, min_vertical: absolute floors (pixels, pixels^2). Raising them sends slightly moved
        objects to P2 (then the best P2 becomes the object with no target); lowering them lets detector
        jitter count as motion.
    alpha, beta: weights of sharpness and hand overlap (1.0 each in the paper).
    min_track_boxes: boxes a track needs to be usable (capped by the clip's number of frames). Raising it
        drops short, flickering tracks; lowering it lets one-off false detections be chosen.
    max_objects: most interacting objects the method handles (2 in the paper).
    """

    rel_displacement: float = 0.5
    rel_vertical: float = 0.5
    min_displacement: float = 2.0
    min_vertical: float = 1.0
    alpha: float = 1.0
    beta: float = 1.0
    min_track_boxes: int = 2
    max_objects: int = 2
    normalize_blur: bool = True


@dataclass(frozen=True)
class Choice:
    """One chosen instance: the track, the frame of its best box and the terms that chose it."""

    role: str  # object | target
    track_id: int
    frame_index: int
    xyxy: tuple[float, float, float, float]
    blur: float | None
    hand_iou: float
    quality: float


@dataclass(frozen=True)
class TrackStats:
    """Per object track of one clip: D, V, number of boxes and role (P1, P2, or None when unusable)."""

    track_id: np.ndarray
    displacement: np.ndarray
    vertical_variance: np.ndarray
    num_boxes: np.ndarray
    role: np.ndarray


@dataclass(frozen=True)
class Selection:
    """The selection of one clip: status, per-track stats, and the object and target (None when absent)."""

    status: str
    stats: TrackStats
    object: Choice | None
    target: Choice | None


@dataclass(frozen=True)
class BatchSelection:
    """Selection over many clips, as arrays.

    Per clip (length ``num_clips``): ``status``, ``object_row`` and ``target_row`` (rows of the input boxes,
    -1 when none). Per box: ``hand_iou`` and ``quality``. Per object track (``track_*``): ``track_clip``,
    ``track_id``, ``displacement``, ``vertical_variance``, ``num_boxes``, ``role`` (P1 | P2 | "" unusable).
    """

    status: np.ndarray
    object_row: np.ndarray
    target_row: np.ndarray
    hand_iou: np.ndarray
    quality: np.ndarray
    track_clip: np.ndarray
    track_id: np.ndarray
    displacement: np.ndarray
    vertical_variance: np.ndarray
    num_boxes: np.ndarray
    role: np.ndarray


def blur_scores(frames: np.ndarray, tracks: Tracks, objects_only: bool = False) -> np.ndarray:
    """``B``: variance of the Laplacian of each box's gray crop in ``frames`` (T, H, W[, 3]); nan if empty, and
    for hand boxes with ``objects_only`` (selection reads the B of object boxes only: hands are never chosen)."""
    import cv2  # here: the main process of `v2c predict` imports this module for SelectionParams only

    scores = np.full(len(tracks), np.nan)
    rows = np.flatnonzero(tracks.is_object) if objects_only else range(len(tracks))
    for row, frame, box in zip(rows, tracks.frame_index[rows].tolist(), tracks.xyxy[rows], strict=True):
        crop = crop_box(frames[frame], box) if 0 <= frame < len(frames) else None
        if crop is None:
            continue
        gray = crop if crop.ndim == 2 else cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
        scores[row] = cv2.Laplacian(gray, cv2.CV_64F).var()
    return scores


def with_blur(tracks: Tracks, frames: np.ndarray, objects_only: bool = False) -> Tracks:
    """A copy of ``tracks`` with the ``blur`` column computed from ``frames`` (the original is unchanged);
    see :func:`blur_scores`."""
    return tracks.with_blur(blur_scores(frames, tracks, objects_only))


def hand_overlap(clip: np.ndarray, tracks: Tracks) -> np.ndarray:
    """Per box, the largest IoU with a hand box of the same clip and frame (0 for hands, or with no hand)."""
    out = np.zeros(len(tracks))
    hands = np.flatnonzero(tracks.is_hand)
    objects = np.flatnonzero(tracks.is_object)
    if not hands.size or not objects.size:
        return out
    span = int(tracks.frame_index.max()) + 1
    hand_key = clip[hands].astype(np.int64) * span + tracks.frame_index[hands]
    order = np.argsort(hand_key, kind="stable")
    hands, hand_key = hands[order], hand_key[order]
    key = clip[objects].astype(np.int64) * span + tracks.frame_index[objects]
    lo, hi = np.searchsorted(hand_key, key, "left"), np.searchsorted(hand_key, key, "right")
    for k in range(int((hi - lo).max(initial=0))):  # at most a few hands per frame
        has = lo + k < hi
        pair_obj, pair_hand = objects[has], hands[lo[has] + k]
        a, b = tracks.xyxy[pair_obj], tracks.xyxy[pair_hand]
        iou = iou_rowwise(a, b)
        out[pair_obj] = np.maximum(out[pair_obj], iou)
    return out


def _group_max(values: np.ndarray, group: np.ndarray, num_groups: int) -> np.ndarray:
    out = np.full(num_groups, -np.inf)
    np.maximum.at(out, group, values)
    return out


def _best_row(rows: np.ndarray, clip: np.ndarray, quality: np.ndarray, num_clips: int) -> np.ndarray:
    """Per clip, the row of ``rows`` with the highest quality (earliest on ties), -1 when none."""
    best = np.full(num_clips, -1, np.int64)
    if rows.size:
        order = rows[np.lexsort((rows, -quality[rows], clip[rows]))]
        first = np.unique(clip[order], return_index=True)[1]
        best[clip[order[first]]] = order[first]
    return best


def select_batch(
    clip: np.ndarray,
    tracks: Tracks,
    params: SelectionParams = SelectionParams(),
    instances: np.ndarray | None = None,
) -> BatchSelection:
    """Select object and target for every clip at once; ``clip`` (n,) gives each box's clip index 0..C-1.

    ``tracks`` are the linked boxes of all clips concatenated (track ids are per clip); a ``blur`` column
    is used when present (nan or absent = unknown, counted as 0). ``instances`` (n,) bool marks the boxes
    that may be chosen (e.g. those at keyframes; None: all); D and V always use every box of a track.
    """
    clip = np.asarray(clip, dtype=np.int64)
    if clip.shape != (len(tracks),):
        raise ValueError(f"clip must have shape ({len(tracks)},), got {clip.shape}")
    if instances is not None:
        instances = np.asarray(instances, dtype=bool)
        if instances.shape != (len(tracks),):
            raise ValueError(f"instances must have shape ({len(tracks)},), got {instances.shape}")
    num_clips = int(clip.max()) + 1 if clip.size else 0
    hand_iou = hand_overlap(clip, tracks)
    objects = np.flatnonzero(tracks.is_object & (tracks.track_id >= 0))

    # Trajectories: group = (clip, track id); boxes sorted by group then frame.
    tid_span = int(tracks.track_id.max()) + 1 if len(tracks) else 1
    group_key = clip[objects] * tid_span + tracks.track_id[objects]
    keys, group = np.unique(group_key, return_inverse=True)
    num_groups = len(keys)
    order = np.lexsort((tracks.frame_index[objects], group))
    rows, group_sorted = objects[order], group[order]
    centers = tracks.centers[rows]
    same = group_sorted[1:] == group_sorted[:-1]
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1) * same
    displacement = np.bincount(group_sorted[1:], weights=steps, minlength=num_groups)
    num_boxes = np.bincount(group_sorted, minlength=num_groups)
    mean_y = np.bincount(group_sorted, weights=centers[:, 1], minlength=num_groups) / np.maximum(num_boxes, 1)
    vertical = np.bincount(
        group_sorted, weights=(centers[:, 1] - mean_y[group_sorted]) ** 2, minlength=num_groups
    ) / np.maximum(num_boxes, 1)
    track_clip = keys // tid_span
    track_id = keys % tid_span

    # Usable tracks: enough boxes (no more than the clip has frames with object boxes).
    frame_span = int(tracks.frame_index.max(initial=0)) + 1
    frame_key = np.unique(clip[objects] * frame_span + tracks.frame_index[objects])
    frames_per_clip = np.bincount(frame_key // frame_span, minlength=num_clips)
    usable = num_boxes >= np.minimum(params.min_track_boxes, frames_per_clip[track_clip])

    # Interacting tracks: usable and touching a hand box once; clips without hand boxes count all usable.
    touches = np.zeros(num_groups, bool)
    np.logical_or.at(touches, group_sorted, hand_iou[rows] > 0)
    clip_has_hand = np.bincount(clip[tracks.is_hand], minlength=num_clips) > 0
    interacting = usable & (touches | ~clip_has_hand[track_clip])
    num_interacting = np.bincount(track_clip[interacting], minlength=num_clips)
    num_usable = np.bincount(track_clip[usable], minlength=num_clips)
    num_object_boxes = np.bincount(clip[tracks.is_object], minlength=num_clips)

    # Stage 1: relative thresholds per clip.
    max_d = _group_max(np.where(usable, displacement, -np.inf), track_clip, num_clips)
    max_v = _group_max(np.where(usable, vertical, -np.inf), track_clip, num_clips)
    tau_d = np.maximum(params.rel_displacement * max_d, params.min_displacement)
    tau_v = np.maximum(params.rel_vertical * max_v, params.min_vertical)
    pickable = usable & (displacement > tau_d[track_clip]) & (vertical > tau_v[track_clip])
    role = np.where(usable, np.where(pickable, "P1", "P2"), "")

    # Stage 2: quality of every box of a usable track.
    blur = np.zeros(len(tracks)) if tracks.blur is None else np.nan_to_num(tracks.blur, nan=0.0)
    if params.normalize_blur:
        max_blur = _group_max(blur[rows], clip[rows], num_clips) if rows.size else np.zeros(num_clips)
        scale = np.where(max_blur > 0, max_blur, 1.0)
        blur = blur / scale[clip] if num_clips else blur
    quality = params.alpha * blur - params.beta * hand_iou
    status = np.full(num_clips, "ok", dtype=object)
    status[num_usable == 0] = "no_usable_track"
    status[num_object_boxes == 0] = "no_detections"
    status[num_interacting > params.max_objects] = "too_many_objects"
    active = status[clip[rows]] == "ok"
    if instances is not None:  # a track without a marked box offers all of its boxes
        marked = instances[rows]
        active &= marked | (np.bincount(group_sorted, weights=marked, minlength=num_groups) == 0)[group_sorted]
    p1_rows = rows[active & pickable[group_sorted]]
    p2_rows = rows[active & usable[group_sorted] & ~pickable[group_sorted]]
    best_p1 = _best_row(p1_rows, clip, quality, num_clips)
    best_p2 = _best_row(p2_rows, clip, quality, num_clips)
    mover = usable & (displacement == max_d[track_clip])  # the track that moved most (push, pull, slide)
    best_mover = _best_row(rows[active & mover[group_sorted]], clip, quality, num_clips)
    object_row = np.where(best_p1 >= 0, best_p1, best_mover)
    target_row = np.where(best_p1 >= 0, best_p2, -1)
    return BatchSelection(
        status=status,
        object_row=object_row,
        target_row=target_row,
        hand_iou=hand_iou,
        quality=quality,
        track_clip=track_clip,
        track_id=track_id,
        displacement=displacement,
        vertical_variance=vertical,
        num_boxes=num_boxes,
        role=role,
    )


def _choice(tracks: Tracks, batch: BatchSelection, row: int, role: str) -> Choice | None:
    if row < 0:
        return None
    blur = None if tracks.blur is None or np.isnan(tracks.blur[row]) else float(tracks.blur[row])
    return Choice(
        role=role,
        track_id=int(tracks.track_id[row]),
        frame_index=int(tracks.frame_index[row]),
        xyxy=tuple(float(v) for v in tracks.xyxy[row]),
        blur=blur,
        hand_iou=float(batch.hand_iou[row]),
        quality=float(batch.quality[row]),
    )


def select(
    tracks: Tracks, params: SelectionParams = SelectionParams(), instances: np.ndarray | None = None
) -> Selection:
    """Select the object and the target of one clip's linked ``tracks`` (see the module docstring);
    ``instances`` as in :func:`select_batch`."""
    batch = select_batch(np.zeros(len(tracks), np.int64), tracks, params, instances)
    stats = TrackStats(
        track_id=batch.track_id,
        displacement=batch.displacement,
        vertical_variance=batch.vertical_variance,
        num_boxes=batch.num_boxes,
        role=np.where(batch.role == "", None, batch.role).astype(object),
    )
    if not len(batch.status):
        return Selection(status="no_detections", stats=stats, object=None, target=None)
    return Selection(
        status=str(batch.status[0]),
        stats=stats,
        object=_choice(tracks, batch, int(batch.object_row[0]), "object"),
        target=_choice(tracks, batch, int(batch.target_row[0]), "target"),
    )
