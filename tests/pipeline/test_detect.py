"""Detectors: Something-Else annotations (inline and the real sample), motion, hand-object.

The motion detector on the generated sample videos is checked end to end in test_predict.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from v2c_data.pipeline.detect import DetectorError, load_detector
from v2c_data.pipeline.detect_hand_object import dets_to_tracks
from v2c_data.pipeline.detect_something_else import records_to_tracks
from v2c_data.pipeline.select import select
from v2c_data.pipeline.track import track

RECORDS = [  # two frames of a Something-Else record, as in bounding_box_smthsmth_part*.json
    {"name": "151201/0001.jpg", "gt_placeholders": ["bottle"], "nr_instances": 2, "labels": [
        {"box2d": {"x1": 16.6, "y1": 95.5, "x2": 137.2, "y2": 178.6}, "category": "bottle",
         "standard_category": "0000"},
        {"box2d": {"x1": 0, "y1": 115.8, "x2": 31.6, "y2": 230.7}, "category": "hand", "standard_category": "hand"}]},
    {"name": "151201/0002.jpg", "gt_placeholders": ["bottle"], "nr_instances": 2, "labels": [
        {"box2d": {"x1": 24.5, "y1": 94.4, "x2": 145.3, "y2": 176.1}, "category": "bottle",
         "standard_category": "0000"}]},
]  # fmt: skip


def test_something_else_records_become_tracks():
    tracks = records_to_tracks("151201", RECORDS)
    assert tracks.frame_index.tolist() == [0, 0, 1]
    assert tracks.kind.tolist() == ["object", "hand", "object"]
    assert tracks.track_id.tolist() == [0, -1, 0]  # annotated identity kept, hands linked later
    assert tracks.label.tolist() == ["bottle", "hand", "bottle"]


@pytest.mark.parametrize(
    ("record", "message"),
    [
        pytest.param({"name": "151201/x.jpg", "labels": []}, "frame record 0: bad name", id="bad-name"),
        pytest.param({"name": "1/0001.jpg", "labels": [{"box2d": {"x1": 1}}]}, "frame 0: box2d needs", id="no-y1"),
    ],
)
def test_bad_something_else_records_are_named(record, message):
    with pytest.raises(DetectorError, match=message):
        records_to_tracks("151201", [record])


def test_something_else_detector_reads_a_file_and_missing_file_is_clear(tmp_path):
    path = tmp_path / "boxes.json"
    path.write_text(json.dumps({"151201": RECORDS}))
    detector = load_detector(f"something-else:{path}")
    assert len(detector.detect(None, np.array([1]), "ssv2:151201")) == 1
    assert len(detector.detect(None, np.array([0, 1]), "ssv2:999")) == 0
    with pytest.raises(DetectorError, match="no such file"):
        load_detector(f"something-else:{tmp_path / 'missing.json'}")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(DetectorError, match="bad.json: not JSON"):
        load_detector(f"something-else:{tmp_path / 'bad.json'}").detect(None, None, "ssv2:1")


def test_real_something_else_sample_selection_vs_gt_placeholders(real_ssv2):
    """Per video: which annotated object became the object (P1) and the target (P2), against gt order."""
    path = real_ssv2 / "something-else-boxes-sample.json"
    detector = load_detector(f"something-else:{path}")
    annotations = json.loads(path.read_text())
    agree = total = two_agree = two_total = 0
    lines = []
    for video_id, records in annotations.items():
        boxes = detector.detect(None, None, f"ssv2:{video_id}")
        annotated = boxes.track_id.copy()
        relinked = track(boxes.with_track_id(np.full(len(boxes), -1)))  # our tracker, identities hidden
        selection = select(relinked)

        def slot(choice, relinked=relinked, annotated=annotated):
            if choice is None:
                return None
            ids = annotated[(relinked.track_id == choice.track_id) & relinked.is_object]
            return int(np.bincount(ids).argmax())  # the annotated identity of the chosen track

        chosen = (slot(selection.object), slot(selection.target))
        placeholders = records[0]["gt_placeholders"]
        expected = (0, 1 if len(placeholders) > 1 else None)
        ok = selection.status == "ok" and chosen == expected
        if len(placeholders) <= 2:
            total += 1
            agree += ok
            if len(placeholders) == 2:
                two_total += 1
                two_agree += ok
        verdict = "agree" if ok else "recorded, not guessed" if len(placeholders) > 2 else "DISAGREE"
        lines.append(f"{video_id:>7} {placeholders!s:45} status={selection.status:16} object=slot {chosen[0]} "
                     f"target=slot {chosen[1]} {verdict}")  # fmt: skip
        if len(placeholders) > 2:
            assert selection.status == "too_many_objects"
    print("\nSomething-Else sample: chosen track (annotated slot) vs gt_placeholders order")
    print("\n".join(lines))
    print(f"agreement: {agree}/{total} clips with <= 2 objects; {two_agree}/{two_total} with two objects")
    assert agree >= total - 2  # the real sample: one two-object clip moves the container more than the object


def test_motion_on_a_still_clip_finds_nothing():
    frames = np.full((10, 60, 80, 3), 120, np.uint8)
    assert len(load_detector("motion").detect(frames, np.arange(10), "ssv2:1")) == 0


def test_hand_object_converter_keeps_contact_and_side():
    hands = np.array([[10, 20, 50, 60, 0.9, 4, 0.1, 0.2, 30.0, 0]])
    tracks = dets_to_tracks(3, hands, np.zeros((0, 10)))
    assert tracks.contact.tolist() == ["stationary"] and tracks.side.tolist() == ["left"]
    assert tracks.frame_index.tolist() == [3] and tracks.score.tolist() == [0.9]
    with pytest.raises(DetectorError, match=r"expected \(N, 10\) rows"):
        dets_to_tracks(0, np.zeros((1, 5)), None)


def test_hand_object_without_weights_or_code_is_a_clear_error(tmp_path, monkeypatch):
    with pytest.raises(DetectorError, match="weights .*missing.pth: no such file; download"):
        load_detector(f"hand-object:{tmp_path / 'missing.pth'}")
    weights = tmp_path / "w.pth"
    weights.write_bytes(b"x")
    monkeypatch.delenv("HAND_OBJECT_DETECTOR", raising=False)
    detector = load_detector(f"hand-object:{weights}")
    with pytest.raises(DetectorError, match=r"set \$HAND_OBJECT_DETECTOR"):
        detector.detect(np.zeros((1, 8, 8, 3), np.uint8), np.array([0]), "ssv2:1")


@pytest.mark.parametrize("spec", ["something-else", "hand-object", "yolo:x"])
def test_bad_detector_names(spec):
    with pytest.raises(DetectorError, match="needs|unknown detector"):
        load_detector(spec)


@pytest.mark.parametrize("count", [1, 2, 3, 8, 29, 30, 48])
def test_motion_background_is_numpys_median(count):
    from v2c_data.pipeline.detect_motion import median_frame

    frames = np.random.default_rng(count).integers(0, 256, (count, 7, 9, 3), dtype=np.uint8)
    np.testing.assert_array_equal(median_frame(frames), np.median(frames, axis=0).astype(np.uint8))


def test_default_jobs_is_the_cores_this_process_may_use():
    import os

    from v2c_data.run import Executor, default_jobs

    assert default_jobs() == len(os.sched_getaffinity(0))
    assert Executor().jobs is None  # resolved when the work starts; --jobs 1 keeps one worker
