"""The motion detector on drawn clips whose boxes are known: a skin-coloured arm entering from the left edge
carries an object towards a box that stays on the table (pipeline/detect_motion.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from v2c_data.pipeline.detect import load_detector
from v2c_data.pipeline.detect_motion import MotionDetector, median_frame

T, H, W = 30, 120, 160
SKIN = (120, 150, 200)  # BGR; YCrCb (162, 155, 104) is inside the detector's skin range
BACKGROUND = 90
STATIC = (98, 40, 128, 70)  # the box that never moves (drawn inclusive: 98..128, 40..70)


def arm_x(t: int) -> int:
    return 20 + 6 * (t - 10)


def scene(*, static: bool = True, carried: bool = True, colour=(255, 40, 40)) -> np.ndarray:
    """(T, H, W, 3) BGR: the arm is in view in frames 10..19 only (so the median is the empty table)."""
    frames = np.full((T, H, W, 3), BACKGROUND, np.uint8)
    for t, frame in enumerate(frames):
        if static:
            cv2.rectangle(frame, STATIC[:2], STATIC[2:], (30, 160, 30), -1)
        if 10 <= t < 20:
            x = arm_x(t)
            cv2.rectangle(frame, (0, 45), (x, 60), SKIN, -1)
            if carried:
                cv2.rectangle(frame, (x + 1, 42), (x + 15, 63), colour, -1)
    return frames


def boxes(tracks, frame: int, hand: bool) -> list[list[int]]:
    keep = (tracks.frame_index == frame) & (tracks.is_hand == hand)
    return tracks.xyxy[keep].round().astype(int).tolist()


def test_hand_from_the_edge_the_object_it_carries_and_the_box_it_reaches():
    tracks = MotionDetector().detect(scene(), np.array([5, 12, 16]), "ssv2:1")
    assert (tracks.track_id == -1).all()  # unlinked: tracking links them
    for t in (12, 16):
        x = arm_x(t)
        assert boxes(tracks, t, hand=True) == [[0, 45, x + 1, 61]]  # the skin part, touching the left edge
        carried = [b for b in boxes(tracks, t, hand=False) if b[0] < STATIC[0]]
        assert carried == [[x + 1, 42, x + 16, 64]]  # the rest of the moving region: the object in the hand
    # the static box is an object in every requested frame (the carried object comes within reach_px of it),
    # in frame 5 too, before the arm is in view
    for t in (5, 12, 16):
        assert [STATIC[0], STATIC[1], STATIC[2] + 1, STATIC[3] + 1] in boxes(tracks, t, hand=False)
    assert boxes(tracks, 5, hand=True) == []


def test_a_static_box_nothing_comes_near_is_background():
    tracks = MotionDetector().detect(scene(carried=False), np.array([12, 16]), "ssv2:1")  # the arm stops 24 px short
    assert boxes(tracks, 16, hand=False) == [] and len(boxes(tracks, 16, hand=True)) == 1
    wider = MotionDetector(reach_px=30).detect(scene(carried=False), np.array([16]), "ssv2:1")
    assert boxes(wider, 16, hand=False) == [[STATIC[0], STATIC[1], STATIC[2] + 1, STATIC[3] + 1]]


def test_diff_threshold_decides_whether_a_faint_object_is_foreground():
    faint = scene(static=False, colour=(BACKGROUND + 20,) * 3)  # 20 grey levels above the table
    assert boxes(MotionDetector().detect(faint, np.array([12]), "c"), 12, hand=False) == []
    found = MotionDetector(diff_threshold=10).detect(faint, np.array([12]), "c")
    assert boxes(found, 12, hand=False) == [[arm_x(12) + 1, 42, arm_x(12) + 16, 64]]


def test_a_still_or_missing_clip_has_no_boxes_and_settings_name_the_parameters():
    still = np.full((8, H, W, 3), BACKGROUND, np.uint8)
    assert len(MotionDetector().detect(still, np.arange(8), "c")) == 0
    assert len(MotionDetector().detect(None, np.arange(8), "c")) == 0
    assert len(MotionDetector().detect(still[:0], np.arange(0), "c")) == 0
    detector = load_detector("motion")
    assert detector == MotionDetector() and detector.needs_frames
    assert detector.settings() == {"diff_threshold": 40, "min_area_frac": 0.004, "reach_px": 12, "detect_size": 120,
                                   "name": "motion", "needs_frames": True}  # fmt: skip


def test_a_larger_frame_is_analysed_at_detect_size_and_its_boxes_scaled_back():
    """The drawn scene at twice its size (240 px short side): detected at 120 px, the same boxes to within the
    scale (2 px), in the large frame's pixels; ``detect_size=None`` works at 240 px (the pixel-exact boxes)."""
    large = np.stack([cv2.resize(f, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST) for f in scene()])
    small = MotionDetector().detect(scene(), np.array([5, 12, 16]), "c")
    for detector in (MotionDetector(reach_px=24), MotionDetector(reach_px=24, detect_size=None)):  # twice the reach
        found = detector.detect(large, np.array([5, 12, 16]), "c")
        assert len(found) == len(small)
        for t in (5, 12, 16):
            for hand in (True, False):
                got = sorted(boxes(found, t, hand))
                want = sorted((2 * np.array(boxes(small, t, hand), int).reshape(-1, 4)).tolist())
                assert len(got) == len(want) and np.abs(np.array(got) - np.array(want)).max(initial=0) <= 2
    # the static box the arm does not come near stays background at the larger size too
    still = np.stack([cv2.resize(f, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST) for f in scene(carried=False)])
    assert boxes(MotionDetector(reach_px=24).detect(still, np.array([16]), "c"), 16, hand=False) == []


@pytest.mark.parametrize("num_frames", [1, 2, 5, 30])
def test_median_background_matches_numpy_on_the_drawn_clip(num_frames):
    frames = scene(static=False)[10 - num_frames // 3 : 10 - num_frames // 3 + num_frames]
    assert np.array_equal(median_frame(frames), np.median(frames, axis=0).astype(np.uint8))


def test_a_clip_downscaled_as_one_tall_image_has_the_pixels_of_frame_by_frame():
    from v2c_data.pipeline.detect_motion import _downscaled

    frames = np.random.default_rng(1).integers(0, 256, (5, 240, 426, 3), np.uint8)
    for size in ((213, 120), (142, 80), (200, 113)):  # whole factors (one call) and not (frame by frame)
        expected = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
        assert np.array_equal(_downscaled(frames, size), expected)


def test_components_labelled_in_the_box_of_the_mask_are_the_whole_masks_in_the_same_order():
    """The labelling within the nonzero pixels' box (started at even coordinates): the same components, in the
    same label order, with the same stats (moved by the box's origin) and label images, as on the whole mask."""
    from v2c_data.pipeline.detect_motion import _components, _components_in_box

    rng = np.random.default_rng(7)
    for trial in range(300):
        height, width = rng.integers(3, 60, 2)
        mask = np.zeros((height, width), np.uint8)
        for _ in range(rng.integers(0, 8)):  # blobs and specks anywhere, some at the edges, some touching
            x, y = rng.integers(0, width), rng.integers(0, height)
            mask[y : y + rng.integers(1, 9), x : x + rng.integers(1, 9)] = 1
        if trial % 3 == 0:
            mask &= (rng.random(mask.shape) < 0.6).astype(np.uint8)  # ragged shapes
        count, labels, stats, _ = _components(mask)
        got_count, got_labels, got_stats, (ox, oy) = _components_in_box(mask)
        assert got_count == count
        if count == 1:
            continue
        assert ox % 2 == 0 and oy % 2 == 0
        moved = got_stats.copy()
        moved[1:, 0] += ox
        moved[1:, 1] += oy
        assert np.array_equal(moved[1:], stats[1:])
        whole = np.zeros_like(labels)
        whole[oy : oy + got_labels.shape[0], ox : ox + got_labels.shape[1]] = got_labels
        assert np.array_equal(whole, labels)


def test_median_background_matches_numpy_for_every_count_of_frames():
    """Every padding of the network (counts just above and below powers of two), random and two-valued frames."""
    rng = np.random.default_rng(3)
    for count in [*range(1, 41), 63, 64, 65, 100]:
        frames = rng.integers(0, 256, (count, 4, 6, 3), np.uint8)
        if count % 2:
            frames = np.where(frames < 128, 0, 255).astype(np.uint8)  # many ties with the padding's values
        assert np.array_equal(median_frame(frames), np.median(frames, axis=0).astype(np.uint8)), count


def test_opened_and_closed_in_three_passes_is_morphology_open_then_close():
    """Erode 3, dilate 7, erode 5 == open 3 x 3 then close 5 x 5 (OpenCV's default borders), on random masks
    of every shape from 1 px wide up, blobs touching the edges included."""
    from v2c_data.pipeline.detect_motion import _opened_closed

    rng = np.random.default_rng(11)
    kernel3, kernel5 = np.ones((3, 3), np.uint8), np.ones((5, 5), np.uint8)
    for trial in range(400):
        height, width = rng.integers(1, 50, 2)
        mask = (rng.random((height, width)) < rng.choice([0.05, 0.3, 0.6, 0.9])).astype(np.uint8)
        if trial % 4 == 0:
            mask[: rng.integers(0, height + 1), : rng.integers(0, width + 1)] = 1  # a block at the corner
        expected = cv2.morphologyEx(cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel3), cv2.MORPH_CLOSE, kernel5)
        assert np.array_equal(_opened_closed(mask), expected), (trial, height, width)


def test_frames_handed_over_downscaled_give_the_boxes_of_the_frames():
    """``v2c predict`` hands the detector its frames downscaled while decoding (``downscaled=``): the same boxes
    as the frames alone (which the detector downscales itself); frames of another size are not used."""
    frames = np.stack([cv2.resize(f, (2 * W, 2 * H), interpolation=cv2.INTER_NEAREST) for f in scene(static=True)])
    detector = MotionDetector()
    size = detector.detection_size(*frames.shape[1:3])
    assert size == (W, H) and detector.detection_size(H, W) is None  # 240 px: downscaled to 120; 120 px: not
    small = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA) for f in frames])
    expected = detector.detect(frames, np.arange(len(frames)), "c")
    assert len(expected) > 0
    for given in (small, small[:, :-2], None):  # the right size, a wrong one (ignored), none
        got = detector.detect(frames, np.arange(len(frames)), "c", downscaled=given)
        assert got.frame_index.tolist() == expected.frame_index.tolist()
        assert np.array_equal(got.xyxy, expected.xyxy) and got.kind.tolist() == expected.kind.tolist()
