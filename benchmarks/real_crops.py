"""Real crops with known names, for the namers' benchmark (``bench_names.py``) and its test.

- the Something-Else clips (``REAL/something_else/frames`` + ``../ssv2/something-else-boxes-sample.json``): every
  object placeholder's human box on ``per_object`` evenly spaced annotated frames;
- Debian opencv-doc's cup and box clips at the hand-drawn boxes of ``tests/data/opencv_doc_boxes.json``;
- whole photos: scikit-image's (coffee: cup; chelsea: a cat, rocket, astronaut: no object a command names) and
  opencv-doc's apple and orange.

``REAL`` is ``$V2C_REAL_DIR`` or ``../shared/real`` beside the checkout. Each crop's ``truth`` is
:func:`v2c_data.objects.normalize` of its placeholder (``wireless mouse`` -> mouse).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


@dataclass
class Crop:
    """One RGB crop, where it comes from (``group``: something_else | opencv_doc | photo) and its true name."""

    key: str
    group: str
    truth: str | None
    text: str
    rgb: np.ndarray


def real_dir() -> Path | None:
    """``$V2C_REAL_DIR`` or ``../shared/real`` beside the checkout, when it holds the Something-Else frames."""
    for candidate in ([Path(os.environ["V2C_REAL_DIR"])] if os.environ.get("V2C_REAL_DIR") else []) + [
        ROOT.parent / "shared" / "real", Path("/work/shared/real")]:  # fmt: skip
        if (candidate / "something_else" / "frames").is_dir():
            return candidate
    return None


def boxes_file(real: Path) -> Path | None:
    for candidate in (real.parent / "ssv2" / "something-else-boxes-sample.json",
                      real / "something-else-boxes-sample.json"):  # fmt: skip
        if candidate.is_file():
            return candidate
    return None


def _cut(image: np.ndarray, xyxy, margin: float) -> np.ndarray | None:
    from v2c_data.pipeline.boxes import crop

    x1, y1, x2, y2 = (float(v) for v in xyxy)
    dx, dy = margin * (x2 - x1), margin * (y2 - y1)
    pixels = crop(image, (x1 - dx, y1 - dy, x2 + dx, y2 + dy))
    return None if pixels is None else np.ascontiguousarray(pixels)


def something_else_crops(real: Path, per_object: int = 3, margin: float = 0.0, clips: list[str] | None = None,
                         ) -> list[Crop]:  # fmt: skip
    import cv2

    from v2c_data.objects import normalize

    path = boxes_file(real)
    if path is None:
        return []
    annotations = json.loads(path.read_text(encoding="utf-8"))
    out = []
    for clip_id in sorted(annotations, key=int):
        if clips is not None and clip_id not in clips:
            continue
        frames = annotations[clip_id]
        categories = sorted({lab["category"] for f in frames for lab in f["labels"] if lab["category"] != "hand"})
        for category in categories:
            having = [f for f in frames if any(lab["category"] == category for lab in f["labels"])]
            picks = np.unique(np.linspace(0, len(having) - 1, min(per_object, len(having))).round().astype(int))
            for k in picks:
                frame = having[int(k)]
                image_path = real / "something_else" / "frames" / frame["name"]
                image = cv2.imread(str(image_path))
                if image is None:
                    continue
                box = next(lab["box2d"] for lab in frame["labels"] if lab["category"] == category)
                pixels = _cut(image, (box["x1"], box["y1"], box["x2"], box["y2"]), margin)
                if pixels is None or min(pixels.shape[:2]) < 8:
                    continue
                out.append(Crop(f"se:{frame['name']}:{category}", "something_else", normalize(category).name,
                                category, np.ascontiguousarray(pixels[..., ::-1])))  # fmt: skip
    return out


def opencv_doc_crops(folder: Path, margin: float = 0.0) -> list[Crop]:
    """The cup and box clips at their hand-drawn boxes (None when the clips are not on this machine)."""
    from v2c_data.testing import opencv_doc_clip
    from v2c_data.video import VideoReader

    labels = json.loads((ROOT / "tests" / "data" / "opencv_doc_boxes.json").read_text(encoding="utf-8"))["clips"]
    out = []
    for name, clip in labels.items():
        path = opencv_doc_clip(name, folder)
        if path is None:
            continue
        wanted = {int(i): box["object"] for i, box in clip["frames"].items()}
        with VideoReader(path) as reader:
            for index, frame in reader.frames(only=set(wanted)):
                pixels = _cut(frame, wanted[index], margin)
                if pixels is not None:
                    out.append(Crop(f"opencv-doc:{name}:{index}", "opencv_doc", clip["object"], clip["object"],
                                    np.ascontiguousarray(pixels[..., ::-1])))  # fmt: skip
    return out


def photo_crops() -> list[Crop]:
    """Whole photos: scikit-image's (when installed) and opencv-doc's apple and orange (when unpacked)."""
    import cv2

    out = []
    try:
        import skimage.data as data

        for name, truth in (("coffee", "cup"), ("chelsea", "cat"), ("rocket", "rocket"), ("astronaut", "astronaut")):
            out.append(Crop(f"skimage:{name}", "photo", truth, name, np.ascontiguousarray(getattr(data, name)())))
    except ImportError:
        pass
    from v2c_data.testing import OPENCV_DOC_CACHE

    for name in ("apple", "orange"):
        for path in (OPENCV_DOC_CACHE / f"{name}.jpg", Path("/usr/share/doc/opencv-doc/examples/data") / f"{name}.jpg"):
            image = cv2.imread(str(path))
            if image is not None:
                out.append(Crop(f"opencv-doc:{name}.jpg", "photo", name, name, np.ascontiguousarray(image[..., ::-1])))
                break
    return out
