"""IoU + Hungarian tracking."""

from __future__ import annotations

import numpy as np
import pytest

from v2c_data.pipeline.track import iou_matrix, track
from v2c_data.pipeline.tracks import Tracks


def _moving(num_frames: int, start: tuple[float, float], step: tuple[float, float], size: float = 20.0):
    return [(start[0] + step[0] * f, start[1] + step[1] * f, start[0] + step[0] * f + size,
             start[1] + step[1] * f + size) for f in range(num_frames)]  # fmt: skip


def test_two_crossing_free_objects_keep_their_ids_and_hands_are_separate():
    a, b, hand = _moving(5, (0, 0), (4, 0)), _moving(5, (100, 0), (-4, 2)), _moving(5, (0, 0), (4, 0))
    frames, boxes, kinds = [], [], []
    for f in range(5):  # shuffled order within a frame must not matter
        frames += [f, f, f]
        boxes += [b[f], hand[f], a[f]] if f % 2 else [a[f], b[f], hand[f]]
        kinds += ["object", "hand", "object"] if f % 2 else ["object", "object", "hand"]
    linked = track(Tracks.from_boxes(frames, boxes, kinds))
    assert linked.num_tracks == 3
    for kind in ("hand", "object"):
        part = linked[linked.kind == kind]
        for tid in np.unique(part.track_id):
            xs = part[part.track_id == tid].xyxy[:, 0]
            assert np.all(np.abs(np.diff(np.sort(xs))) <= 4.0 + 1e-9)  # one smooth trajectory per id
    # a hand box exactly on top of an object is never linked into the object's track
    assert set(linked.track_id[linked.is_hand]).isdisjoint(linked.track_id[linked.is_object])


def test_gap_and_min_iou():
    # the first object is missed in frames 1 and 2 (visited: the other object is seen there)
    boxes = [[0, 0, 10, 10], [90, 90, 99, 99], [90, 90, 99, 99], [1, 0, 11, 10]]
    tracks = Tracks.from_boxes([0, 1, 2, 3], boxes, ["object"] * 4)
    assert track(tracks, max_gap=2).track_id.tolist() == [0, 1, 1, 0]
    assert track(tracks, max_gap=1, stitch_gap=0).track_id.tolist() == [0, 1, 1, 2]
    assert track(tracks, max_gap=1).track_id.tolist() == [0, 1, 1, 0]  # fragments of one object stitched
    far = Tracks.from_boxes([0, 1], [[0, 0, 10, 10], [9, 0, 19, 10]], ["object"] * 2)
    assert track(far, min_iou=0.1, stitch_gap=0).track_id.tolist() == [0, 1]  # IoU 1/19 below the threshold
    assert track(far, min_iou=0.01).track_id.tolist() == [0, 0]


def test_known_identities_are_kept_and_new_ids_start_above_them():
    boxes = [[0, 0, 5, 5], [50, 50, 60, 60], [51, 50, 61, 60]]
    tracks = Tracks.from_boxes([0, 0, 1], boxes, ["object", "hand", "hand"], track_id=[7, -1, -1])
    assert track(tracks).track_id.tolist() == [7, 8, 8]


def test_iou_matrix_values():
    iou = iou_matrix(np.array([[0, 0, 10, 10]]), np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]]))
    assert iou.round(4).tolist() == [[1.0, 0.3333, 0.0]]


def test_bad_parameters():
    with pytest.raises(ValueError, match="min_iou"):
        track(Tracks.empty(), min_iou=2)


def test_fragments_are_stitched_only_within_the_size_motion_and_colour_gates():
    # an object carried fast (missed for two frames) and left still: one trajectory, not a second object
    xs = [0, 4, 30, 31, 31]
    carried = Tracks.from_boxes([0, 1, 4, 5, 6], [[x, 0, x + 20, 10] for x in xs], ["object"] * 5)
    assert track(carried).track_id.tolist() == [0] * 5
    bigger = Tracks.from_boxes([0, 1, 4, 5], [[0, 0, 20, 10], [4, 0, 24, 10], [30, 0, 80, 30], [30, 0, 80, 30]],
                               ["object"] * 4)  # fmt: skip
    assert track(bigger).track_id.tolist() == [0, 0, 1, 1]  # another size: a container, not the object
    far = Tracks.from_boxes([0, 1, 3, 4], [[0, 0, 20, 10], [4, 0, 24, 10], [150, 0, 170, 10], [150, 0, 170, 10]],
                            ["object"] * 4)  # fmt: skip
    assert track(far).track_id.tolist() == [0, 0, 1, 1]  # too far for two frames
    frames = np.zeros((7, 20, 60, 3), np.uint8)
    frames[4:, :, 25:] = 200  # the box after the gap has another colour
    assert track(carried, frames=frames).track_id.tolist() == [0, 0, 1, 1, 1]
    with pytest.raises(ValueError, match="stitch_gap"):
        track(carried, stitch_gap=-1)


def test_small_assignments_keep_the_pairs_scipys_solver_keeps():
    """The enumerated assignments (no scipy import) keep exactly the pairs of scipy's optimal assignment, on
    random IoU-like matrices full of zeros and repeated values (ties), square and not, and on gate costs."""
    from scipy.optimize import linear_sum_assignment

    from v2c_data.pipeline.track import _kept_pairs

    rng = np.random.default_rng(0)
    for _ in range(3000):
        rows, cols = rng.integers(1, 6, size=2)
        iou = rng.choice([0.0, 0.0, 0.05, 0.2, 0.5, 0.5, 0.9, rng.random()], size=(rows, cols))
        keep = iou >= 0.1
        expected = sorted((int(i), int(j)) for i, j in zip(*linear_sum_assignment(-iou), strict=True) if keep[i, j])
        assert _kept_pairs(-iou, keep, 1e-9) == expected
        gated = np.where(rng.random((rows, rows)) < 0.4, rng.choice([0.0, 0.25, 0.5, rng.random()]), np.inf)
        finite = np.isfinite(gated)
        cost = np.where(finite, gated, 1e6)
        expected = sorted((int(i), int(j)) for i, j in zip(*linear_sum_assignment(cost), strict=True) if finite[i, j])
        assert _kept_pairs(cost, finite, 1e-6) == expected


def test_two_by_two_assignments_on_python_floats_keep_the_pairs_scipys_solver_keeps():
    """Tracking's most common problem (2 live tracks, 2 boxes) is solved on Python floats, not by the enumeration's
    arrays: the same pairs as scipy's optimal assignment, ties (equal sums within the tolerance) included."""
    from scipy.optimize import linear_sum_assignment

    from v2c_data.pipeline.track import _kept_pairs

    rng = np.random.default_rng(1)
    for trial in range(4000):
        iou = rng.choice([0.0, 0.0, 0.05, 0.2, 0.5, 0.5, 0.9, rng.random()], size=(2, 2))
        keep = iou >= 0.1
        expected = sorted((int(i), int(j)) for i, j in zip(*linear_sum_assignment(-iou), strict=True) if keep[i, j])
        assert _kept_pairs(-iou, keep, 1e-9) == expected, (iou, trial)
        gated = np.where(rng.random((2, 2)) < 0.4, rng.choice([0.0, 0.25, 0.5, rng.random()]), np.inf)
        finite = np.isfinite(gated)
        cost = np.where(finite, gated, 1e6)
        expected = sorted((int(i), int(j)) for i, j in zip(*linear_sum_assignment(cost), strict=True) if finite[i, j])
        assert _kept_pairs(cost, finite, 1e-6) == expected, (gated, trial)


def test_the_trackers_float_iou_equals_iou_matrix():
    from v2c_data.pipeline.boxes import iou_few

    rng = np.random.default_rng(2)
    for _ in range(500):
        a = rng.choice([0.0, 1.5, 10.0, 30.25, 99.0], size=(rng.integers(1, 4), 4))
        b = rng.choice([0.0, 1.5, 10.0, 30.25, 99.0], size=(rng.integers(1, 4), 4))
        a[:, 2:] += a[:, :2] * rng.integers(0, 2)  # some inverted or empty boxes, some proper ones
        assert np.array_equal(iou_few(a.tolist(), b.tolist()), iou_matrix(a, b))
