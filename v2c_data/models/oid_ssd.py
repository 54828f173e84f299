"""The Open Images SSD: MediaPipe Objectron's first stage, an SSD-MobileNetV2 (300x300, fp16 TFLite) trained on 24
Open Images classes (Box, Mug, Coffee cup, Bottle, Book, Person, ...), run with LiteRT (``ai-edge-litert``, no
TensorFlow).

The weights ship in the npm package ``@mediapipe/objectron`` (Apache-2.0) inside
``objectron_solution_packed_assets.data``: bytes 0-184 are the label map (one name a line, ``???`` the
background), bytes 184-9,987,912 the ``.tflite`` (offsets from the package's
``objectron_solution_packed_assets_loader.js``). ``make weights`` cuts it out into ``.cache/models/``
(:mod:`.weights`).

The network outputs, per anchor of its 1,917 SSD anchors, a box encoding ``(dy, dx, dh, dw)`` and 24 class
logits; decoding follows MediaPipe's ``object_detection_oid_v4_cpu.pbtxt``: anchors of six feature maps
(strides 16-512, scales 0.2-0.95, aspect ratios 1, 2, 1/2, 3, 1/3 plus one interpolated scale; three anchors in
the lowest layer), centre offsets divided by 10, sizes ``exp(d / 5)`` times the anchor's, sigmoid scores, input
RGB scaled to [-1, 1].

Its class names are often wrong on held objects (a comb is no class of it): :class:`OidSsd` therefore returns
class-agnostic proposals (each box's best non-person class and score) and the ``Person`` boxes apart (the
arm, to be masked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v2c_data.models.weights import weight_path

INPUT_SIDE = 300
CLASS_NAMES = ("???", "Bicycle", "Boot", "Laptop", "Person", "Chair", "Cattle", "Desk", "Cat", "Computer mouse",
               "Computer monitor", "Box", "Mug", "Coffee cup", "Stationary bicycle", "Table", "Bottle", "High heels",
               "Vehicle", "Footwear", "Dog", "Book", "Camera", "Car")  # fmt: skip
"""The label map (bytes 0-184 of the packed assets), index = the network's class column."""
PERSON = CLASS_NAMES.index("Person")
NMS_IOU = 0.5  # boxes overlapping more are one proposal (raising it keeps near-duplicates)


def ssd_anchors(side: int = INPUT_SIDE) -> np.ndarray:
    """The (1917, 4) anchors ``(x_centre, y_centre, width, height)``, normalised, in the network's output order.

    >>> a = ssd_anchors()
    >>> a.shape, a[0].round(4).tolist()
    ((1917, 4), [0.0263, 0.0263, 0.1, 0.1])
    """
    num_layers, min_scale, max_scale = 6, 0.2, 0.95
    strides, ratios = (16, 32, 64, 128, 256, 512), (1.0, 2.0, 0.5, 3.0, 1.0 / 3.0)

    def scale(layer: int) -> float:
        return min_scale + (max_scale - min_scale) * layer / (num_layers - 1)

    out = []
    for layer, stride in enumerate(strides):
        cells = int(np.ceil(side / stride))
        if layer == 0:
            shapes = [(0.1, 1.0), (scale(0), 2.0), (scale(0), 0.5)]
        else:
            following = 1.0 if layer == num_layers - 1 else scale(layer + 1)
            shapes = [(scale(layer), r) for r in ratios] + [(float(np.sqrt(scale(layer) * following)), 1.0)]
        sizes = np.array([(s * np.sqrt(r), s / np.sqrt(r)) for s, r in shapes])
        centres = (np.arange(cells) + 0.5) / cells
        cy, cx = np.meshgrid(centres, centres, indexing="ij")
        grid = np.stack([cx.ravel(), cy.ravel()], 1)
        out.append(np.concatenate([np.repeat(grid, len(shapes), 0), np.tile(sizes, (cells * cells, 1))], 1))
    return np.concatenate(out)


@dataclass(frozen=True)
class Proposals:
    """One frame's boxes (pixels, xyxy): class-agnostic object proposals and the ``Person`` boxes."""

    xyxy: np.ndarray  # (n, 4)
    score: np.ndarray  # (n,) the best non-person class's probability
    label: np.ndarray  # (n,) that class's name
    person_xyxy: np.ndarray  # (m, 4)
    person_score: np.ndarray  # (m,)


class OidSsd:
    """The Open Images SSD on BGR frames, one LiteRT interpreter on one thread (see the module docstring).

    min_score: proposals below it are dropped. Raising it keeps only confident boxes (held objects of classes it
        does not know fall out); lowering it keeps more clutter for the association to sort out.
    """

    def __init__(self, min_score: float = 0.03, max_proposals: int = 30, threads: int = 1):
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError as err:
            raise ImportError(f"the Open Images SSD needs LiteRT ({err}); pip install 'ai-edge-litert==2.4.1'") from err
        self.min_score, self.max_proposals = min_score, max_proposals
        self._net = Interpreter(model_path=str(weight_path("oid-ssd")), num_threads=threads)
        self._net.allocate_tensors()
        self._input = self._net.get_input_details()[0]["index"]
        outputs = {d["name"]: d["index"] for d in self._net.get_output_details()}
        self._boxes = next(i for n, i in outputs.items() if "box" in n)
        self._classes = next(i for n, i in outputs.items() if "class" in n)
        self._anchors = ssd_anchors()

    def raw(self, frame_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every anchor's decoded box (1917, 4) in the frame's pixels and class probabilities (1917, 24)."""
        import cv2

        height, width = frame_bgr.shape[:2]
        rgb = cv2.cvtColor(cv2.resize(frame_bgr, (INPUT_SIDE, INPUT_SIDE), interpolation=cv2.INTER_AREA),
                           cv2.COLOR_BGR2RGB)  # fmt: skip
        self._net.set_tensor(self._input, (rgb.astype(np.float32) / 127.5 - 1.0)[None])
        self._net.invoke()
        code = self._net.get_tensor(self._boxes)[0].astype(np.float64)
        logits = self._net.get_tensor(self._classes)[0].astype(np.float64)
        a = self._anchors
        cx = code[:, 1] / 10.0 * a[:, 2] + a[:, 0]
        cy = code[:, 0] / 10.0 * a[:, 3] + a[:, 1]
        w = np.exp(code[:, 3] / 5.0) * a[:, 2]
        h = np.exp(code[:, 2] / 5.0) * a[:, 3]
        xyxy = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1) * [width, height, width, height]
        xyxy = np.clip(xyxy, 0, [width, height, width, height])
        return xyxy, 1.0 / (1.0 + np.exp(-logits))

    def propose(self, frame_bgr: np.ndarray) -> Proposals:
        """Class-agnostic proposals and person boxes of one frame, each after non-maximum suppression."""
        xyxy, prob = self.raw(frame_bgr)
        person = prob[:, PERSON]
        others = prob.copy()
        others[:, [0, PERSON]] = 0.0
        best = others.argmax(1)
        score = others[np.arange(len(others)), best]
        keep = _nms(xyxy, score, self.min_score, self.max_proposals)
        people = _nms(xyxy, person, 0.2, 5)
        return Proposals(xyxy[keep], score[keep], np.asarray(CLASS_NAMES, object)[best[keep]], xyxy[people],
                         person[people])  # fmt: skip


def _nms(xyxy: np.ndarray, score: np.ndarray, min_score: float, top: int) -> np.ndarray:
    """Rows kept by OpenCV's non-maximum suppression, best first, at most ``top``."""
    import cv2

    wh = xyxy[:, 2:] - xyxy[:, :2]
    ok = (score >= min_score) & (wh > 1).all(1)
    rows = np.flatnonzero(ok)
    if not rows.size:
        return rows
    kept = cv2.dnn.NMSBoxes(np.c_[xyxy[rows, :2], wh[rows]].tolist(), score[rows].tolist(), min_score, NMS_IOU)
    return rows[np.asarray(kept, np.int64).ravel()][:top]
