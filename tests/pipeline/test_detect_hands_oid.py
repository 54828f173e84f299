"""The ``hands+oid`` detector (and ``auto``, the default, which runs it on self-recorded clips): MediaPipe hands
and the Open Images SSD on real footage (Debian opencv-doc's cup and box clips, boxes drawn by hand in
``tests/data/opencv_doc_boxes.json``), its determinism over clip order and workers, and its pure parts.

The real-footage tests need ``mediapipe``, ``ai-edge-litert`` and the SSD's weights (``make test`` installs
them: ``make weights``) and the opencv-doc clips; they skip when one is missing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from v2c_data.models.oid_ssd import Proposals
from v2c_data.models.weights import has_weights
from v2c_data.pipeline import detect_hands
from v2c_data.pipeline.boxes import iou
from v2c_data.pipeline.detect import AutoDetector, DetectorError, load_detector
from v2c_data.pipeline.detect_hands_oid import (
    HandsOidDetector,
    arm_hands,
    camera_motion,
    choose_path,
    choose_target,
    moving_share,
    parse_spec,
    spread,
    stays_placeable,
)
from v2c_data.testing import boxes_in_two_orders

LABELS = json.loads((Path(__file__).resolve().parents[1] / "data" / "opencv_doc_boxes.json").read_text())["clips"]


def _litert() -> bool:
    try:
        import ai_edge_litert.interpreter  # noqa: F401
    except ImportError:
        return False
    return True


READY = detect_hands.available() and _litert() and has_weights("oid-ssd")


# ---- pure parts ------------------------------------------------------------------------------------
def test_specs_parse_and_bad_ones_are_named():
    assert load_detector("hands+oid:stride=3,min_score=0.1").stride == 3
    with pytest.raises(DetectorError, match="hands\\+oid option 'window=2'"):
        parse_spec("window=2")
    with pytest.raises(DetectorError, match="stride must be >= 1"):
        parse_spec("stride=0")
    with pytest.raises(DetectorError, match="auto takes no options"):
        load_detector("auto:stride=2")


def test_auto_runs_hands_oid_on_self_recorded_clips_and_motion_on_the_others():
    auto = load_detector("auto")
    assert isinstance(auto, AutoDetector)
    assert auto.for_clip("self:ab12").name == "hands+oid"
    assert auto.for_clip("ssv2:1234").name == "motion"
    assert auto.settings()["other"]["name"] == "motion"


def test_missing_weights_are_named_in_one_line_with_the_make_target(tmp_path, monkeypatch):
    monkeypatch.setenv("V2C_MODELS_DIR", str(tmp_path))
    with pytest.raises(DetectorError) as err:
        HandsOidDetector().ssd()
    message = str(err.value)
    assert "make weights" in message and "\n" not in message and str(tmp_path) in message


def test_predict_hints_at_make_weights_when_the_weights_are_missing(tmp_path, monkeypatch):
    from v2c_data.cli import _predict_hints

    monkeypatch.setenv("V2C_MODELS_DIR", str(tmp_path))
    hints = _predict_hints({"detector_error": 2}, "auto")
    assert len(hints) == 1 and hints[0].startswith("2 clips have no boxes") and "`make weights`" in hints[0]
    assert _predict_hints({"detector_error": 2}, "motion") == []


def test_spread_interpolates_between_measured_boxes_and_holds_the_ends():
    rows = spread([10, 20], [np.array([0.0, 0, 10, 10]), np.array([10.0, 0, 20, 10])], np.arange(40), 2)
    frames = [f for f, _, _ in rows]
    assert frames == list(range(8, 23))
    measured = {f for f, _, m in rows if m}
    assert measured == {10, 20}
    assert dict((f, b[0]) for f, b, _ in rows)[15] == pytest.approx(5.0)


def _proposals(*boxes, score=0.2):
    xyxy = np.array(boxes, np.float64)
    return Proposals(xyxy, np.full(len(xyxy), score), np.array(["Box"] * len(xyxy), object), np.zeros((0, 4)),
                     np.zeros(0))  # fmt: skip


def test_path_keeps_the_object_through_frames_without_a_hand_and_under_camera_motion():
    """The object is chosen where no hand is seen, by its overlap with the boxes before and after, once the
    camera's motion (a 30 px pan) is undone; without the motion the other box would be the closer one."""
    sample = np.array([0, 6])
    obj, other = [100.0, 100, 140, 140], [160.0, 100, 200, 140]
    proposals = {0: _proposals(obj, [10.0, 10, 30, 30], score=0.3),
                 6: _proposals([obj[0] + 30, 100, obj[2] + 30, 140], other)}  # fmt: skip
    proposals[6] = Proposals(proposals[6].xyxy, np.array([0.2, 0.25]), proposals[6].label, np.zeros((0, 4)),
                             np.zeros(0))  # fmt: skip
    pan = np.array([[1.0, 0, 30], [0, 1, 0], [0, 0, 1]])
    path = choose_path(sample, proposals, {}, (240, 320), {6: pan})
    assert path[0][0].tolist() == obj
    assert path[6][0].tolist() == [130.0, 100, 170, 140]


def test_the_person_box_taken_as_a_hand_is_the_one_that_moves():
    """Where MediaPipe finds no hand, of two hand-sized Person boxes the moving one stands in for the hand, though
    the still one (a dark patch the SSD also calls a person) scores higher; a still one alone stands in for none."""
    rng = np.random.default_rng(3)
    scene = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    frames = np.repeat(scene[None], 7, 0)
    for f, x in ((0, 150), (6, 180)):  # a bright "hand" moving 30 px right between the sampled frames
        frames[f, 120:200, x : x + 50] = 250
    still, moving = [10.0, 100, 90, 230], [140.0, 110, 240, 210]
    people = Proposals(np.zeros((0, 4)), np.zeros(0), np.zeros(0, object), np.array([still, moving]),
                       np.array([0.4, 0.3]))  # fmt: skip
    sample = np.array([0, 6])
    proposals = {0: people, 6: people}
    motion = camera_motion(frames, sample, {})
    _, person_moving = moving_share(frames, sample, motion, proposals)
    assert person_moving[0][1] > 0.3 > 0.01 > person_moving[0][0]
    chains = arm_hands(proposals, {}, (240, 320), person_moving)
    assert [{f: b.tolist() for f, b in c.items()} for c in chains] == [{0: moving, 6: moving}]
    assert [{f: b.tolist() for f, b in c.items()} for c in arm_hands(proposals, {}, (240, 320))] == [
        {0: still, 6: still}]  # by score alone
    only_still = Proposals(people.xyxy, people.score, people.label, np.array([still]), np.array([0.4]))
    moving_of_still = {f: m[:1] for f, m in person_moving.items()}
    assert arm_hands({0: only_still, 6: only_still}, {}, (240, 320), moving_of_still) == []  # nothing moves


def test_target_is_the_box_beside_the_object_carried_with_the_camera():
    """Issue 30: the target (P2) is a proposal beside the held object's path, not the object itself nor a far box,
    and it moves only as the camera does (a 30 px pan between the sampled frames)."""
    sample = np.array([0, 6])
    obj, beside, far = [100.0, 100, 140, 140], [140.0, 90, 200, 150], [0.0, 0, 20, 20]
    proposals = {0: _proposals(obj, beside, far), 6: _proposals([130.0, 100, 170, 140], [170.0, 90, 230, 150], far)}
    path = {0: (np.array(obj), "Box", True), 6: (np.array([130.0, 100, 170, 140]), "Box", True)}
    pan = np.array([[1.0, 0, 30], [0, 1, 0], [0, 0, 1]])
    target = choose_target(sample, proposals, {}, path, {6: pan})
    boxes = {f: b.tolist() for f, (b, _, _) in target.items()}
    assert boxes[0] == beside and boxes[6] == pytest.approx([170.0, 90, 230, 150])  # carried with the pan
    assert choose_target(sample, proposals, {}, {}, {6: pan}) == {}


def test_a_target_moving_like_the_object_is_not_offered():
    """The target must stay placeable: a track that moves and rises as much as the object would become P1."""
    def rows(dx, dy, y0=0.0):
        return [(f, np.array([dx * f, y0 + dy * f, dx * f + 10, y0 + dy * f + 10]), True) for f in range(6)]

    assert stays_placeable(rows(0, 0, 50), rows(8, 4))
    assert not stays_placeable(rows(8, 4, 50), rows(8, 4))
    assert not stays_placeable(rows(1, 1), rows(0, 0))
    assert parse_spec("target=0").target is False and parse_spec("").target is True
    with pytest.raises(DetectorError, match="target=2"):
        parse_spec("target=2")


# ---- real footage ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def footage(request):
    if not READY:
        pytest.skip("mediapipe, ai-edge-litert or the SSD weights (make weights) absent")
    return request.getfixturevalue("opencv_doc_footage")


@pytest.fixture(scope="module")
def predicted(footage, tmp_path_factory):
    """Both clips ingested as self-recorded videos and predicted with the default detector, on 1 and 2 workers."""
    from v2c_data.ingest import ingest_recorded
    from v2c_data.pipeline.predict import PredictSettings, predict
    from v2c_data.pipeline.runs import load_predictions
    from v2c_data.workspace import Workspace

    ws_root = tmp_path_factory.mktemp("ws") / "ws"
    ingest_recorded(footage, ws_root, jobs=1, progress=False)
    ws = Workspace.open(ws_root)
    names = {row["clip_id"]: Path(row["video_path"]).name for row in ws.load_clips().to_pylist()}
    runs = {}
    for jobs in (1, 2):
        predict(ws_root, PredictSettings(run=f"jobs{jobs}", jobs=jobs), progress=False)
        runs[jobs] = {names[row["clip_id"]]: row for row in load_predictions(ws, f"jobs{jobs}").to_pylist()}
    return runs


def _box_at(track: dict, frame: int, tolerance: int = 2) -> np.ndarray | None:
    at = np.asarray(track["frame_index"])
    k = int(np.argmin(np.abs(at - frame)))
    return np.asarray(track["xyxy"][k], float) if abs(int(at[k]) - frame) <= tolerance else None


@pytest.mark.parametrize("name", ["cup.mp4", "box.mp4"])
def test_default_detector_selects_the_held_object_on_real_footage(predicted, name):
    row = predicted[1][name]
    assert row["status"] in ("ok", "partial") and row["object_selection"] is not None, row["detail"]
    tracks = {t["track_id"]: t for t in row["tracks"]}
    obj = tracks[row["object_selection"]["track_id"]]
    assert obj["label"], "the object track keeps the detector's class name"
    hits = []
    for frame, drawn in LABELS[name]["frames"].items():
        box = _box_at(obj, int(frame))
        hits.append(box is not None and iou(np.array([drawn["object"]]), box[None])[0, 0] >= 0.5)
    assert sum(hits) > len(hits) / 2, f"{name}: selected object IoU >= 0.5 on {sum(hits)} of {len(hits)} frames"


def test_one_and_two_workers_give_the_same_predictions(predicted):
    """Issue 30: state carried between clips inside a worker made --jobs 2 differ from --jobs 1."""
    for name in ("cup.mp4", "box.mp4"):
        one, two = predicted[1][name], predicted[2][name]
        for key in ("status", "reason", "tracks", "object_selection", "target_selection", "keyframes"):
            if key.endswith("selection") and one[key] is not None:
                one[key].pop("crop_path"), two[key].pop("crop_path")  # named after the run
            assert one[key] == two[key], f"{name}: {key} differs between --jobs 1 and --jobs 2"


def test_clips_in_either_order_give_the_same_boxes(footage, opencv_doc_frames):
    """The same detector object, used for clip A then B and for B then A (as a worker does), boxes each alike."""
    for name, (first, second) in boxes_in_two_orders(HandsOidDetector(stride=12), opencv_doc_frames).items():
        assert first == second, f"{name}: other boxes after another clip"
