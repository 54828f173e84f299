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
from v2c_data.pipeline.detect_hands_oid import HandsOidDetector, choose_path, parse_spec, spread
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
