"""The ``zero-shot:MODEL`` detector: hands and objects from an open-vocabulary detector in transformers.

Any model that ``AutoModelForZeroShotObjectDetection`` loads with its processor (a hub id, downloaded once
by transformers, or a local folder): Grounding DINO (``IDEA-Research/grounding-dino-tiny``), OWLv2
(``google/owlv2-base-patch16-ensemble``), OWL-ViT. Each requested frame is asked for the prompt ``hand``
and one prompt per object name: the object vocabulary (``annotations/objects.yaml``: apple, bottle, cup,
...), or the single generic prompt ``object`` (``objects=generic``, for scenes with things outside it).

Per frame and query the best-scoring prompt decides the kind (hand or object); a box is kept when its
score exceeds that kind's threshold, then per kind non-maximum suppression and a cap (two hands, ten
objects) apply. An object box that is mostly a hand box (IoU above :data:`HAND_DUPLICATE_IOU`) is the
hand seen as an object and is dropped. Boxes are mapped back to the frame's own pixels: OWLv2 pads every
image to a square (bottom and right) before resizing, so its normalised boxes are scaled by the longer
side; Grounding DINO and OWL-ViT boxes are relative to the image itself.

Contact (the ``contact`` column of hand boxes, :data:`~v2c_data.pipeline.tracks.CONTACT_STATES`) is
estimated from overlap over time: a hand box is in contact when an object box overlaps it (intersection
over the smaller box at least ``contact_overlap``) in its frame and in a neighbouring requested frame
(a flicker of one frame is not contact); ``portable`` when that object's box moves between the two frames
by more than :data:`MOVING_FRACTION` of the frame diagonal, ``stationary`` when it does not, ``none``
otherwise. The selection uses hand-object overlap itself (an object track that touches a hand box is an
interacting object), so these boxes feed it like the motion detector's.

Spec: ``zero-shot:MODEL`` with optional ``,key=value`` settings, e.g.
``zero-shot:IDEA-Research/grounding-dino-tiny,hand_threshold=0.4,objects=generic``; keys are
``hand_threshold``, ``object_threshold``, ``objects`` (``vocabulary`` | ``generic``), ``batch_size`` and
``device`` (default ``cuda`` when a GPU is present, else ``cpu``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from v2c_data.pipeline.boxes import intersection_over_smaller, iou
from v2c_data.pipeline.detect_base import DetectorError
from v2c_data.pipeline.tracks import Tracks

HAND_PROMPT = "hand"
GENERIC_OBJECT_PROMPT = "object"
DEFAULT_HAND_THRESHOLD = 0.3
"""Score a ``hand`` box must exceed. Raising it drops blurred, cut-off and gloved hands (then objects never
touch a hand and contact is lost); lowering it lets arms, sleeves and skin-coloured objects in as hands."""
DEFAULT_OBJECT_THRESHOLD = 0.25
"""Score an object box must exceed. Raising it keeps only clear, well-named objects (small or unusual ones are
missed and the clip gets ``no_usable_track``); lowering it adds background clutter, which the selection
must sort out (more ``too_many_objects``). Open-vocabulary scores are low in absolute terms: OWLv2's
best boxes often score 0.2-0.5, Grounding DINO's 0.3-0.6."""
NMS_IOU = 0.5  # boxes of one kind overlapping more than this are one detection
HAND_DUPLICATE_IOU = 0.7
MAX_HANDS, MAX_OBJECTS = 2, 10  # per frame, best first
DEFAULT_CONTACT_OVERLAP = 0.2
MOVING_FRACTION = 0.01  # of the frame diagonal, between two requested frames
DEFAULT_BATCH_SIZE = 8
_PADS_TO_SQUARE = ("owlv2",)  # model types whose processor pads images to a square before resizing


@dataclass
class ZeroShotDetector:
    """Open-vocabulary hand and object boxes (see the module docstring)."""

    model: str
    hand_threshold: float = DEFAULT_HAND_THRESHOLD
    object_threshold: float = DEFAULT_OBJECT_THRESHOLD
    objects: tuple[str, ...] | None = None  # None: the object vocabulary
    batch_size: int = DEFAULT_BATCH_SIZE
    device: str | None = None
    contact_overlap: float = DEFAULT_CONTACT_OVERLAP
    name: str = "zero-shot"
    needs_frames: bool = True
    _model: object = field(default=None, repr=False)
    _processor: object = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (0 <= self.hand_threshold <= 1 and 0 <= self.object_threshold <= 1):
            raise DetectorError(f"zero-shot thresholds must lie in [0, 1], got hand {self.hand_threshold}, "
                                f"object {self.object_threshold}")  # fmt: skip
        if self.batch_size < 1:
            raise DetectorError(f"zero-shot batch_size must be >= 1, got {self.batch_size}")
        if self.objects is None:
            from v2c_data.objects import vocabulary

            self.objects = tuple(vocabulary().names)
        self.objects = tuple(self.objects) or (GENERIC_OBJECT_PROMPT,)

    @property
    def prompts(self) -> list[str]:
        """``hand`` first, then the object prompts."""
        return [HAND_PROMPT, *self.objects]

    def settings(self) -> dict:
        return {"name": self.name, "model": self.model, "hand_threshold": self.hand_threshold,
                "object_threshold": self.object_threshold, "objects": list(self.objects),
                "contact_overlap": self.contact_overlap}  # fmt: skip

    # ---- the model ------------------------------------------------------------------------------
    def setup(self) -> None:
        """Load the processor and model once, on the GPU when there is one."""
        if self._model is not None:
            return
        import torch
        from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

        try:
            self._processor = AutoProcessor.from_pretrained(self.model)
            self._model = AutoModelForZeroShotObjectDetection.from_pretrained(self.model)
        except (OSError, ValueError, KeyError) as err:
            raise DetectorError(
                f"zero-shot: cannot load model {self.model!r} ({type(err).__name__}: {err}); give a local folder "
                f"with the model and its processor, or a hub id to download"
            ) from err
        self.device = self.device or ("cuda" if torch.cuda.is_available() else "cpu")
        self._model.to(self.device).eval()

    @property
    def model_type(self) -> str:
        self.setup()
        return str(self._model.config.model_type)

    def _text_inputs(self) -> tuple[object, list[list[int]] | None]:
        """The text given to the processor, and for one-string models (Grounding DINO) the token positions
        of each prompt (None for models with one query per prompt, like OWL)."""
        if self.model_type.startswith("owl"):
            return self.prompts, None
        text, spans, start = "", [], 0
        for prompt in self.prompts:
            text += f"{prompt}. "
            spans.append((start, start + len(prompt)))
            start = len(text)
        encoded = self._processor.tokenizer(text.strip(), return_offsets_mapping=True)
        positions = [[i for i, (a, b) in enumerate(encoded["offset_mapping"]) if b > a and a >= s and b <= e]
                     for s, e in spans]  # fmt: skip
        if any(not p for p in positions):
            raise DetectorError(f"zero-shot {self.model}: a prompt has no tokens in {text.strip()!r}")
        return text.strip(), positions

    def raw_scores(self, images_rgb: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Per image and query, ``(scores (B, Q, P) over the prompts, boxes (B, Q, 4) normalised cx, cy, w, h
        as the model predicts them)``."""
        import torch

        self.setup()
        text, positions = self._text_inputs()
        images = [np.ascontiguousarray(image) for image in images_rgb]
        inputs = self._processor(images=images, text=[text] * len(images), return_tensors="pt")
        inputs = inputs.to(self.device)
        with torch.inference_mode():
            outputs = self._model(**inputs)
        probs = outputs.logits.float().sigmoid().cpu().numpy()
        if positions is not None:  # Grounding DINO: scores per text token; a prompt scores its best token
            probs = np.stack([probs[..., p].max(-1) for p in positions], axis=-1)
        return probs, outputs.pred_boxes.float().cpu().numpy()

    def to_pixels(self, boxes_cxcywh: np.ndarray, height: int, width: int) -> np.ndarray:
        """Normalised ``(cx, cy, w, h)`` boxes of one image -> ``(x1, y1, x2, y2)`` in its pixels, clipped."""
        boxes = np.asarray(boxes_cxcywh, dtype=np.float64).reshape(-1, 4)
        scale_x, scale_y = (max(height, width),) * 2 if self.model_type in _PADS_TO_SQUARE else (width, height)
        cx, cy, w, h = boxes.T
        xyxy = np.stack([(cx - w / 2) * scale_x, (cy - h / 2) * scale_y, (cx + w / 2) * scale_x,
                         (cy + h / 2) * scale_y], axis=1)  # fmt: skip
        xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, width)
        xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, height)
        return xyxy

    # ---- the detector interface -------------------------------------------------------------------
    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str) -> Tracks:
        """Boxes at ``frame_indices`` of ``frames`` (T, H, W, 3) BGR, in batches of ``batch_size``."""
        if frames is None or len(frames) == 0:
            return Tracks.empty()
        requested = [int(i) for i in np.asarray(frame_indices, dtype=np.int64)]
        height, width = frames.shape[1:3]
        parts = []
        for start in range(0, len(requested), self.batch_size):
            chunk = requested[start : start + self.batch_size]
            scores, boxes = self.raw_scores([frames[i][..., ::-1] for i in chunk])
            for frame_index, frame_scores, frame_boxes in zip(chunk, scores, boxes, strict=True):
                parts.append(self._frame_tracks(frame_index, frame_scores, self.to_pixels(frame_boxes, height, width)))
        tracks = Tracks.merge(parts)
        return with_contact(tracks, self.contact_overlap, MOVING_FRACTION * float(np.hypot(height, width)))

    def _frame_tracks(self, frame_index: int, scores: np.ndarray, xyxy: np.ndarray) -> Tracks:
        best = scores.argmax(1)
        score = scores[np.arange(len(scores)), best]
        is_hand = best == 0
        keep = np.where(is_hand, score > self.hand_threshold, score > self.object_threshold)
        keep &= (xyxy[:, 2] - xyxy[:, 0] >= 1) & (xyxy[:, 3] - xyxy[:, 1] >= 1)
        hands = _nms(np.flatnonzero(keep & is_hand), xyxy, score)[:MAX_HANDS]
        objects = _nms(np.flatnonzero(keep & ~is_hand), xyxy, score)
        if hands.size and objects.size:
            objects = objects[iou(xyxy[objects], xyxy[hands]).max(1) <= HAND_DUPLICATE_IOU]
        rows = np.concatenate([hands, objects[:MAX_OBJECTS]])
        prompts = self.prompts
        return Tracks.from_boxes(
            [frame_index] * len(rows), xyxy[rows], ["hand"] * len(hands) + ["object"] * (len(rows) - len(hands)),
            score=score[rows], label=[prompts[best[r]] for r in rows],
        )  # fmt: skip


def _nms(rows: np.ndarray, xyxy: np.ndarray, score: np.ndarray) -> np.ndarray:
    """``rows`` kept by greedy non-maximum suppression, best score first."""
    order = rows[np.argsort(-score[rows], kind="stable")]
    kept: list[int] = []
    for row in order:
        if not kept or iou(xyxy[[row]], xyxy[kept]).max() <= NMS_IOU:
            kept.append(int(row))
    return np.asarray(kept, dtype=np.int64)


def with_contact(tracks: Tracks, min_overlap: float = DEFAULT_CONTACT_OVERLAP, moving_px: float = 2.0) -> Tracks:
    """``tracks`` with a ``contact`` state on every hand box, from hand-object overlap over time (see the
    module docstring); object boxes get None.

    >>> t = Tracks.from_boxes([0, 0, 1, 1, 2, 2], [[0, 0, 10, 10], [5, 5, 15, 15], [0, 0, 10, 10],
    ...                        [3, 3, 13, 13], [0, 0, 10, 10], [40, 40, 50, 50]], ["hand", "object"] * 3)
    >>> with_contact(t).contact.tolist()
    ['portable', None, 'portable', None, 'none', None]
    """
    frames = np.unique(tracks.frame_index)
    hands, objects = np.flatnonzero(tracks.is_hand), np.flatnonzero(tracks.is_object)
    touching: dict[int, int] = {}  # hand row -> the object row it overlaps most, in its own frame
    for row in hands:
        same = objects[tracks.frame_index[objects] == tracks.frame_index[row]]
        if same.size:
            overlap = intersection_over_smaller(tracks.xyxy[[row]], tracks.xyxy[same])[0]
            if overlap.max() >= min_overlap:
                touching[int(row)] = int(same[overlap.argmax()])
    contact = np.full(len(tracks), None, dtype=object)
    contact[hands] = "none"
    for row, held in touching.items():
        position = int(np.searchsorted(frames, tracks.frame_index[row]))
        neighbours = [frames[p] for p in (position - 1, position + 1) if 0 <= p < len(frames)]
        for frame in neighbours:
            other = [r for r, o in touching.items() if tracks.frame_index[r] == frame]
            if not other:
                continue
            near = max(other, key=lambda r: iou(tracks.xyxy[[row]], tracks.xyxy[[r]])[0, 0])
            if iou(tracks.xyxy[[row]], tracks.xyxy[[near]])[0, 0] <= 0:
                continue  # another hand
            shift = np.hypot(*(tracks.centers[touching[near]] - tracks.centers[held]))
            contact[row] = "portable" if shift > moving_px else "stationary"
            if contact[row] == "portable":
                break
        if len(frames) == 1:
            contact[row] = "stationary"  # one frame: contact without a sense of motion
    return Tracks(**{**{f: getattr(tracks, f) for f in ("frame_index", "xyxy", "track_id", "score", "kind")},
                     "contact": contact, "side": tracks.side, "label": tracks.label, "blur": tracks.blur})  # fmt: skip


SPEC_KEYS = ("hand_threshold", "object_threshold", "objects", "batch_size", "device")


def parse_spec(arg: str) -> ZeroShotDetector:
    """``MODEL[,key=value...]`` (the part after ``zero-shot:``) -> a :class:`ZeroShotDetector`.

    >>> d = parse_spec("google/owlv2-base-patch16-ensemble,hand_threshold=0.4,objects=generic")
    >>> d.model, d.hand_threshold, d.prompts
    ('google/owlv2-base-patch16-ensemble', 0.4, ['hand', 'object'])
    """
    model, *options = [part.strip() for part in arg.split(",")]
    if not model:
        raise DetectorError("detector zero-shot needs a model: zero-shot:MODEL (a hub id or a local folder)")
    kwargs: dict = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or key not in SPEC_KEYS:
            keys = ", ".join(SPEC_KEYS)
            raise DetectorError(f"zero-shot option {option!r}: expected key=value with key one of {keys}")
        try:
            if key in ("hand_threshold", "object_threshold"):
                kwargs[key] = float(value)
            elif key == "batch_size":
                kwargs[key] = int(value)
            elif key == "objects":
                if value not in ("vocabulary", "generic"):
                    raise ValueError("expected vocabulary or generic")
                kwargs[key] = (GENERIC_OBJECT_PROMPT,) if value == "generic" else None
            else:
                kwargs[key] = value
        except ValueError as err:
            raise DetectorError(f"zero-shot option {option!r}: {err}") from err
    return ZeroShotDetector(model, **kwargs)
