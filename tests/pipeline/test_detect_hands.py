"""The ``hands`` detector: MediaPipe's real hand models on real footage (Debian opencv-doc's clips), checked
against boxes drawn by hand (``tests/data/opencv_doc_boxes.json``), plus its pure parts on small inputs.

The real-footage tests need ``mediapipe`` (installed by ``make test``, see detect_hands' docstring) and the
opencv-doc clips (``make test`` unpacks them into ``.cache/opencv-doc``); they skip when either is missing.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from v2c_data.pipeline import detect_hands
from v2c_data.pipeline.boxes import iou
from v2c_data.pipeline.detect import DetectorError, load_detector
from v2c_data.pipeline.detect_hands import HandSample, HandsDetector, interpolate, link_hands, sample_frames
from v2c_data.testing import boxes_in_two_orders, opencv_doc_clip

LABELS = json.loads((Path(__file__).resolve().parents[1] / "data" / "opencv_doc_boxes.json").read_text())["clips"]
needs_mediapipe = pytest.mark.skipif(not detect_hands.available(), reason="mediapipe (hands models) not installed")


# ---- pure parts ------------------------------------------------------------------------------------
def test_specs_parse_and_bad_ones_are_named():
    detector = load_detector("hands:stride=2,model=lite,min_conf=0.4,objects=none")
    assert (detector.name, detector.stride, detector.model, detector.min_conf, detector.objects) == (
        "hands", 2, "lite", 0.4, "none")  # fmt: skip
    assert load_detector("hands").settings()["model"] == "full"
    with pytest.raises(DetectorError, match="model must be one of lite, full"):
        load_detector("hands:model=huge")
    with pytest.raises(DetectorError, match="stride must be >= 1"):
        load_detector("hands:stride=0")
    with pytest.raises(DetectorError, match="option 'colour=red'"):
        load_detector("hands:colour=red")
    combined = load_detector("hands+zero-shot:some/model,stride=4,object_threshold=0.2")
    assert combined.hands.stride == 4 and combined.hands.objects == "none"
    assert combined.objects.model == "some/model" and combined.objects.object_threshold == 0.2
    with pytest.raises(DetectorError, match="needs a model"):
        load_detector("hands+zero-shot")


def test_sampled_frames_are_the_stride_the_last_and_the_keyframes():
    assert sample_frames(np.arange(0, 20), 5).tolist() == [0, 5, 10, 15, 19]
    assert sample_frames(np.arange(0, 20), 5, np.array([7, 30])).tolist() == [0, 5, 7, 10, 15, 19]


def _hand(frame: int, x: float, side: str = "right", obj: bool = True) -> HandSample:
    points = np.array([[x, 50.0]] * 21) + np.linspace(0, 20, 21)[:, None]
    box = np.array([x, 50, x + 20, 70], float)
    return HandSample(frame, points, side, 0.9, box, np.array([x - 30, 40, x, 90], float) if obj else None)


def test_hands_are_linked_and_interpolated_with_their_objects_between_sampled_frames():
    hands = [_hand(0, 100), _hand(4, 108), _hand(8, 116, obj=False), _hand(12, 124), _hand(8, 400, "left", False)]
    chains = link_hands(hands)
    assert sorted(len(c) for c in chains) == [1, 4]
    tracks = interpolate(chains, np.arange(13), (240, 320))
    right = tracks[(tracks.kind == "hand") & (tracks.side == "right")]
    assert right.frame_index.tolist() == list(range(13)) and len(set(right.track_id.tolist())) == 1
    assert right.xyxy[2, 0] == pytest.approx(104)  # halfway between frames 0 and 4
    objects = tracks[tracks.is_object]
    assert objects.frame_index.tolist() == list(range(13))  # the miss at frame 8 is bridged
    assert objects.xyxy[8, 0] == pytest.approx(116 - 30)
    assert set(right.contact.tolist()) == {"portable"}  # its object moves 8 px per sampled step
    lone = tracks[(tracks.kind == "hand") & (tracks.side == "left")]
    assert lone.frame_index.tolist() == [8] and lone.contact.tolist() == ["none"]


def test_without_mediapipe_the_error_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)
    detector = HandsDetector()
    with pytest.raises(DetectorError, match=r"pip install --no-deps mediapipe==0\.10\.21"):
        detector.detect(np.zeros((3, 32, 32, 3), np.uint8), np.arange(3), "self:x")
    assert HandsDetector().detect(None, np.arange(3), "self:x").num_hands == 0


@needs_mediapipe
def test_mediapipe_imports_beside_ray_transformers_and_torch():
    code = "import mediapipe, ray, transformers, torch, google.protobuf as p, numpy, cv2; print(p.__version__)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


# ---- real footage ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def footage(request):
    if not detect_hands.available():
        pytest.skip("mediapipe (hands models) not installed")
    return request.getfixturevalue("opencv_doc_footage")


@pytest.fixture(scope="module")
def predicted(footage, tmp_path_factory):
    """Both clips ingested and predicted with ``--detector hands`` (no namer): the rows and the workspace."""
    from v2c_data.ingest import ingest_recorded
    from v2c_data.pipeline.predict import PredictSettings, predict
    from v2c_data.pipeline.runs import load_predictions
    from v2c_data.workspace import Workspace

    (footage / "labels.csv").write_text("file,command\ncup.mp4,move cup\nbox.mp4,move box\n")
    ws_root = tmp_path_factory.mktemp("ws") / "ws"
    ingest_recorded(footage, ws_root, labels=footage / "labels.csv", jobs=1, progress=False)
    report = predict(ws_root, PredictSettings(run="hands", detector="hands", jobs=2), progress=False)
    ws = Workspace.open(ws_root)
    names = {row["clip_id"]: Path(row["video_path"]).name for row in ws.load_clips().to_pylist()}
    rows = {names[row["clip_id"]]: row for row in load_predictions(ws, "hands").to_pylist()}
    return ws, rows, report


def _boxes_near(track: dict, frame: int, tolerance: int = 2) -> np.ndarray | None:
    """The track's box at the analysis frame nearest ``frame`` (within ``tolerance`` source frames)."""
    at = np.asarray(track["frame_index"])
    if not at.size:
        return None
    k = int(np.argmin(np.abs(at - frame)))
    return np.asarray(track["xyxy"][k], float) if abs(int(at[k]) - frame) <= tolerance else None


@pytest.mark.parametrize("name", ["cup.mp4", "box.mp4"])
def test_real_clip_selected_object_and_hand_track_match_the_drawn_boxes(predicted, name):
    _, rows, _ = predicted
    row = rows[name]
    assert row["status"] in ("ok", "partial"), (row["status"], row["reason"], row["detail"])
    selected = row["object_selection"]
    assert selected is not None, row["detail"]
    tracks = {t["track_id"]: t for t in row["tracks"]}
    obj = tracks[selected["track_id"]]
    hands = [t for t in row["tracks"] if t["kind"] == "hand"]
    assert hands and all(t["side"] and set(t["side"]) <= {"left", "right"} for t in hands)
    object_iou, hand_iou = [], []
    for frame, drawn in LABELS[name]["frames"].items():
        box = _boxes_near(obj, int(frame))
        object_iou.append(0.0 if box is None else float(iou(np.array([drawn["object"]]), box[None])[0, 0]))
        best = [iou(np.array([drawn["hand"]]), b[None])[0, 0] for t in hands
                if (b := _boxes_near(t, int(frame))) is not None]  # fmt: skip
        hand_iou.append(float(max(best, default=0.0)))
    good_objects = sum(v >= 0.5 for v in object_iou)
    good_hands = sum(v >= 0.25 for v in hand_iou)
    labelled = len(object_iou)
    assert good_objects > labelled / 2, f"{name}: selected object IoU per labelled frame {np.round(object_iou, 2)}"
    assert good_hands > labelled / 2, f"{name}: hand IoU per labelled frame {np.round(hand_iou, 2)}"


@pytest.mark.parametrize(("name", "colour"), [("cup.mp4", "dark"), ("box.mp4", "yellow")])
def test_real_clip_crop_shows_the_object(predicted, name, colour):
    """The object's crop (cut from the source video) is mostly the cup (dark) / the box (yellow-orange)."""
    ws, rows, _ = predicted
    crop_path = rows[name]["object_selection"]["crop_path"]
    crop = cv2.imread(str(ws.media_dir / crop_path))
    assert crop is not None and min(crop.shape[:2]) >= 32
    hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
    if colour == "dark":
        share = float((hsv[..., 2] < 90).mean())
    else:
        share = float(((hsv[..., 0] >= 8) & (hsv[..., 0] <= 35) & (hsv[..., 1] > 90) & (hsv[..., 2] > 90)).mean())
    assert share > 0.4, f"{name}: only {share:.0%} of the crop is {colour}"


@needs_mediapipe
def test_footage_without_hands_gives_no_hand_track(tmp_path):
    path = opencv_doc_clip("vtest.avi", tmp_path)
    if path is None:
        pytest.skip("Debian opencv-doc's vtest.avi not found")
    from v2c_data.video import VideoReader

    with VideoReader(str(path)) as reader:
        frames = np.stack([frame for index, frame in reader.frames(sample_fps=12.0, short_side=240) if index < 300])
    tracks = HandsDetector().detect(frames, np.arange(len(frames)), "self:vtest")
    assert tracks.num_hands == 0 and tracks.num_objects == 0


def test_hands_with_a_zero_shot_detector_on_real_frames(footage, tmp_path):
    """``hands+zero-shot``: MediaPipe's hands (linked, with side and contact) and the zero-shot detector's
    objects (unlinked) on the cup clip's frames; a tiny random OWLv2 stands in for real weights."""
    from test_detect_zero_shot import tiny_owlv2

    from v2c_data.video import VideoReader

    model = tiny_owlv2(tmp_path / "owlv2")
    with VideoReader(str(footage / "cup.mp4")) as reader:
        frames = np.stack([f for i, f in reader.frames(sample_fps=12.0, short_side=240) if i < 60])
    detector = load_detector(f"hands+zero-shot:{model},stride=2,object_threshold=0.0,hand_threshold=1.0")
    tracks = detector.detect(frames, np.arange(len(frames)), "self:cup", keyframes=np.array([5]))
    hands, objects = tracks[tracks.is_hand], tracks[tracks.is_object]
    assert hands.num_hands >= len(frames) // 2 and set(hands.side) <= {"left", "right"}
    assert (hands.track_id >= 0).all() and set(hands.contact) <= {"none", "portable", "stationary"}
    assert objects.num_objects > 0 and (objects.track_id == -1).all()
    assert set(objects.frame_index.tolist()) <= set(sample_frames(np.arange(len(frames)), 2, np.array([5])).tolist())
    assert detector.settings()["hands"]["stride"] == 2


def test_clips_in_either_order_give_the_same_boxes(footage, opencv_doc_frames):
    """Issue 30: GrabCut draws its k-means start from OpenCV's per-thread RNG, so a clip's object boxes depended on
    the clips a worker had segmented before it (``--jobs 2`` gave other tracks than ``--jobs 1``)."""
    for name, (first, second) in boxes_in_two_orders(HandsDetector(stride=12), opencv_doc_frames).items():
        assert first == second, f"{name}: other boxes after another clip"
