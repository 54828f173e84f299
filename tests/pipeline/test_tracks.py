"""Tracks: shapes checked, boolean indexing, empty/merge, copies not mutation."""

from __future__ import annotations

import numpy as np
import pytest

from v2c_data.pipeline.tracks import Tracks, TracksError
from v2c_data.testing import make_tracks


def test_boolean_indexing_returns_new_tracks_with_all_columns():
    tracks = make_tracks(num_frames=4).with_blur(np.arange(12.0))
    objects = tracks[tracks.is_object]
    assert isinstance(objects, Tracks) and len(objects) == 8
    assert objects.blur.tolist() == [b for b, k in zip(range(12), tracks.kind, strict=True) if k == "object"]
    assert len(tracks) == 12  # unchanged


def test_with_track_id_is_a_copy():
    tracks = make_tracks(num_frames=2)
    moved = tracks.with_track_id(np.zeros(len(tracks)))
    assert moved.track_id.tolist() == [0] * 6 and tracks.track_id.tolist() == [0, 1, 2, 0, 1, 2]


def test_merge_keeps_optional_columns_and_fills_the_rest():
    a = Tracks.from_boxes([0], [[0, 0, 1, 1]], ["hand"], contact=["portable"], side=["right"])
    b = Tracks.from_boxes([1], [[0, 0, 2, 2]], ["object"])
    merged = Tracks.merge([a, Tracks.empty(), b])
    assert merged.frame_index.tolist() == [0, 1]
    assert merged.contact.tolist() == ["portable", None] and merged.side.tolist() == ["right", None]
    assert len(Tracks.merge([])) == 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        pytest.param({"xyxy": np.zeros((2, 3))}, r"xyxy must be an array of shape \(2, 4\)", id="xyxy-shape"),
        pytest.param({"score": np.ones(3)}, r"score must be an array of shape \(2,\)", id="score-length"),
        pytest.param({"kind": np.array(["hand", "face"], object)}, "kind must be one of", id="bad-kind"),
        pytest.param({"xyxy": np.array([[5, 0, 1, 1], [0, 0, 1, 1.0]])}, "x1 <= x2", id="inverted-box"),
    ],
)
def test_bad_columns_are_named(kwargs, message):
    good = {
        "frame_index": np.zeros(2, np.int64), "xyxy": np.zeros((2, 4)), "track_id": np.zeros(2, np.int64),
        "score": np.ones(2), "kind": np.array(["hand", "object"], object),
    }  # fmt: skip
    with pytest.raises(TracksError, match=message):
        Tracks(**{**good, **kwargs})


def test_unknown_optional_column_is_rejected():
    with pytest.raises(TracksError, match="no column 'colour'"):
        Tracks.from_boxes([0], [[0, 0, 1, 1]], ["hand"], colour=["red"])


def test_sorted_orders_by_track_then_frame():
    tracks = Tracks.from_boxes([2, 0, 1], [[0, 0, 1, 1]] * 3, ["object"] * 3, track_id=[1, 1, 0])
    ordered = tracks.sorted()
    assert ordered.track_id.tolist() == [0, 1, 1] and ordered.frame_index.tolist() == [1, 0, 2]
