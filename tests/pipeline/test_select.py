"""Object selection: roles from D and V, quality from blur and hand IoU, statuses, batch == per clip."""

from __future__ import annotations

import numpy as np
import pytest

from v2c_data.pipeline.select import SelectionParams, blur_scores, select, select_batch
from v2c_data.pipeline.tracks import Tracks
from v2c_data.testing import make_tracks


def test_lifted_object_is_p1_and_static_container_p2():
    selection = select(make_tracks())
    roles = dict(zip(selection.stats.track_id.tolist(), selection.stats.role.tolist(), strict=True))
    assert roles == {1: "P1", 2: "P2"}
    assert selection.object.track_id == 1 and selection.target.track_id == 2
    d = dict(zip(selection.stats.track_id.tolist(), selection.stats.displacement.tolist(), strict=True))
    assert d[2] == 0.0 and d[1] > 0


def test_displacement_and_vertical_variance_match_the_formulas():
    ys = [10.0, 30.0, 20.0]
    tracks = Tracks.from_boxes([0, 1, 2], [[0, y - 5, 10, y + 5] for y in ys], ["object"] * 3, track_id=[0, 0, 0])
    stats = select(tracks).stats
    assert stats.displacement.tolist() == [30.0]  # |20| + |10|
    assert stats.vertical_variance[0] == pytest.approx(np.var(ys))


def test_slid_object_without_lift_becomes_the_object_with_no_target():
    selection = select(make_tracks(lift=0.0, slide=60.0))
    assert selection.object.track_id == 1 and selection.target is None  # no P1: the track that moved most


def test_hand_occlusion_lowers_quality_and_picks_the_clear_frame():
    tracks = make_tracks(num_frames=5)
    selection = select(tracks)
    hand = tracks[tracks.is_hand]
    frame = selection.object.frame_index
    obj = tracks[tracks.track_id == 1]
    ious = [_iou(hand.xyxy[hand.frame_index == f][0], obj.xyxy[obj.frame_index == f][0]) for f in range(5)]
    assert selection.object.hand_iou == pytest.approx(min(ious))
    assert 0 <= frame < 5


def _iou(a, b):
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def test_blur_weight_prefers_the_sharp_instance():
    tracks = make_tracks(num_frames=4, with_hand=False)
    blur = np.where((tracks.track_id == 1) & (tracks.frame_index == 2), 100.0, 1.0)
    assert select(tracks.with_blur(blur)).object.frame_index == 2
    assert select(tracks.with_blur(blur), SelectionParams(alpha=0.0)).object.frame_index == 0  # ties: earliest


def test_statuses():
    assert select(Tracks.empty()).status == "no_detections"
    hands_only = make_tracks()[make_tracks().is_hand]
    assert select(hands_only).status == "no_detections"
    flicker = Tracks.from_boxes([0, 1], [[0, 0, 5, 5], [50, 50, 60, 60]], ["object"] * 2, track_id=[0, 1])
    assert select(flicker).status == "no_usable_track"  # two one-box tracks in a two-frame clip
    three = make_tracks()
    extra = Tracks.from_boxes(three.frame_index[three.is_hand], three.xyxy[three.is_hand] + 3,
                              ["object"] * three.num_hands, track_id=[3] * three.num_hands)  # fmt: skip
    crowded = select(Tracks.merge([three, extra, _touching_container(three)]))
    assert crowded.status == "too_many_objects" and crowded.object is None


def _touching_container(tracks: Tracks) -> Tracks:
    hand = tracks[tracks.is_hand]
    return Tracks.from_boxes(hand.frame_index, hand.xyxy + 5, ["object"] * len(hand), track_id=[4] * len(hand))


def test_batch_equals_per_clip():
    rng = np.random.default_rng(0)
    clips = [make_tracks(num_frames=int(rng.integers(2, 8)), lift=float(rng.uniform(0, 60)),
                         slide=float(rng.uniform(-40, 40))) for _ in range(25)]  # fmt: skip
    clips = [c.with_blur(rng.uniform(0, 50, len(c))) for c in clips]
    merged = Tracks.merge(clips)
    batch = select_batch(np.repeat(np.arange(len(clips)), [len(c) for c in clips]), merged)
    offsets = np.cumsum([0] + [len(c) for c in clips])
    for i, clip in enumerate(clips):
        single = select(clip)
        assert batch.status[i] == single.status
        expected = single.object.frame_index if single.object else None
        got = merged.frame_index[batch.object_row[i]] if batch.object_row[i] >= 0 else None
        assert got == expected
        assert batch.object_row[i] < 0 or offsets[i] <= batch.object_row[i] < offsets[i + 1]
        target_row = batch.target_row[i]
        assert (single.target is None) == (target_row < 0)


def test_blur_scores_sharp_beats_flat():
    frames = np.zeros((1, 40, 80, 3), np.uint8)
    frames[0, :, :40] = (np.indices((40, 40)).sum(0) % 2 * 255)[..., None]  # checkerboard on the left
    tracks = Tracks.from_boxes([0, 0, 0], [[0, 0, 40, 40], [40, 0, 80, 40], [79, 39, 80, 40]], ["object"] * 3)
    sharp, flat, tiny = blur_scores(frames, tracks)
    assert sharp > 1000 and flat == 0.0 and np.isnan(tiny)


def test_instances_restrict_the_chosen_boxes_but_not_d_and_v():
    tracks = make_tracks(num_frames=6)
    keyframes = np.isin(tracks.frame_index, [4, 5]) & (tracks.track_id != 2)  # the container has no keyframe box
    full, restricted = select(tracks), select(tracks, instances=keyframes)
    assert restricted.object.frame_index in (4, 5) and restricted.object.track_id == 1
    assert restricted.target.track_id == 2  # a track without a marked box offers all of its boxes
    assert restricted.stats.displacement.tolist() == full.stats.displacement.tolist()
    with pytest.raises(ValueError, match="instances must have shape"):
        select(tracks, instances=np.ones(3, bool))
