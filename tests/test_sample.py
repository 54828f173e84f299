import json

import cv2

from v2c_data.sample import FPS, HEIGHT, NUM_FRAMES, write_sample
from v2c_data.video import read_frames


def test_sample_is_deterministic_and_in_the_official_format(tmp_path):
    a = write_sample(tmp_path / "a", num_train=6, num_validation=3, num_test=2)
    b = write_sample(tmp_path / "b", num_train=6, num_validation=3, num_test=2)
    for name in ("labels.json", "train.json", "validation.json", "test.json"):
        assert (a.root / name).read_bytes() == (b.root / name).read_bytes()
    raw = a.train.read_bytes()
    assert raw.startswith(b"[\r\n{") and b"\r\n" in raw
    train = json.loads(raw)
    assert set(train[0]) == {"id", "label", "template", "placeholders"}
    assert all(set(e) == {"id"} for e in json.loads(a.test.read_bytes()))
    assert len(json.loads(a.labels.read_bytes())) == 174


def test_sample_videos_decode_at_ssv2_size(tmp_path):
    paths = write_sample(tmp_path, num_train=2, num_validation=1, num_test=0)
    video = sorted(paths.videos.glob("*.webm"))[0]
    frames = read_frames(video)
    assert frames.shape[0] == NUM_FRAMES and frames.shape[1] == HEIGHT
    capture = cv2.VideoCapture(str(video))
    assert capture.get(cv2.CAP_PROP_FPS) == FPS
    capture.release()


def test_sample_workspace_build_has_every_kind_of_place(sample_workspace_readonly):
    report = json.loads((sample_workspace_readonly.reports_dir / "build.json").read_text())
    assert {"train", "test", "test_novel", "unlabelled"} <= set(report["splits"]) and "excluded" not in report["splits"]
    assert report["rejected"] and report["excluded"] and report["videos"]["missing"] == 0
