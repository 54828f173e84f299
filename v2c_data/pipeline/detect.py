"""Detection: per-frame hand and object boxes of one clip, behind one small interface.

A detector is chosen by name, ``NAME[:ARG]``:

- ``auto`` (the default): ``hands+oid`` on self-recorded clips (``self:`` ids: real, hand-held footage) and
  ``motion`` on the others (SSv2 clips, the generated sample); see :class:`AutoDetector`;
- ``motion`` (offline, no weights): moving regions from frame differences against the clip's
  background; the hand is the moving region entering from the frame edge (:mod:`.detect_motion`);
- ``something-else:PATH``: the Something-Else box annotations of SSv2 clips (:mod:`.detect_something_else`);
- ``hand-object:WEIGHTS``: Shan et al. (CVPR 2020) hand-object detector, when its code and weights are
  installed (:mod:`.detect_hand_object`); keeps its contact state and hand side.
- ``hands[:key=value,...]`` (offline, real weights): MediaPipe hands (boxes, side, contact) and the object
  held beside them, segmented with GrabCut seeded by the fingers (:mod:`.detect_hands`; keys ``stride``,
  ``model`` = lite | full, ``min_conf``, ``max_hands``, ``objects`` = grabcut | none, ``window``,
  ``mirrored``); needs ``mediapipe`` 0.10.14-0.10.21 (see there how to install it);
- ``hands+oid[:key=value,...]`` (offline, real weights; the default for self-recorded clips): MediaPipe hands
  and the Open Images SSD proposal the hand touches, detected sparsely and interpolated between
  (:mod:`.detect_hands_oid`; keys ``stride``, ``model``, ``min_conf``, ``min_score``, ``pad``); needs the SSD's
  weights (``make weights``) and ``ai-edge-litert``;
- ``hands+zero-shot:MODEL[,key=value...]``: MediaPipe hands with a zero-shot detector's objects;
- ``zero-shot:MODEL[,key=value...]``: an open-vocabulary detector of transformers (Grounding DINO, OWLv2,
  OWL-ViT; a hub id or a local folder) prompted for ``hand`` and the object names
  (:mod:`.detect_zero_shot`); contact is estimated from hand-object overlap over time.

Every detector follows :class:`.detect_base.Detector` (the interface and :class:`.detect_base.DetectorError`
live there, so detector modules never import this one). A detector with ``uses_keyframes = True`` also
takes ``keyframes=`` (the clip's keyframes) in ``detect``, to run its model there.

>>> detector = load_detector("motion")
>>> detector.name, detector.needs_frames
('motion', True)
>>> load_detector("auto").for_clip("self:0123abcd").name
'hands+oid'
>>> load_detector("yolo")
Traceback (most recent call last):
...
v2c_data.pipeline.detect_base.DetectorError: unknown detector 'yolo'; expected one of auto, motion, hands, ...
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from v2c_data.pipeline.detect_base import Detector, DetectorError
from v2c_data.pipeline.tracks import Tracks

__all__ = ["DETECTOR_NAMES", "AutoDetector", "Detector", "DetectorError", "load_detector"]

DETECTOR_NAMES = ("auto", "motion", "hands", "hands+oid", "something-else:PATH", "hand-object:WEIGHTS",
                  "zero-shot:MODEL", "hands+zero-shot:MODEL")  # fmt: skip


def load_detector(spec: str) -> Detector:
    """Build the detector named by ``spec`` (``motion``, ``hands[:...]``, ``something-else:PATH``,
    ``hand-object:WEIGHTS``, ``zero-shot:MODEL``, ``hands+zero-shot:MODEL``). Models are loaded on first use,
    not here."""
    name, _, arg = spec.partition(":")
    if name == "auto":
        if arg:
            raise DetectorError(f"detector auto takes no options, got {spec!r}; name the detector to set its options")
        return AutoDetector()
    if name == "motion":
        from v2c_data.pipeline.detect_motion import MotionDetector

        return MotionDetector()
    if name == "something-else":
        from v2c_data.pipeline.detect_something_else import SomethingElseDetector

        if not arg:
            raise DetectorError("detector something-else needs the annotation file: something-else:PATH")
        return SomethingElseDetector(arg)
    if name == "hand-object":
        from v2c_data.pipeline.detect_hand_object import HandObjectDetector

        if not arg:
            raise DetectorError("detector hand-object needs its weights: hand-object:WEIGHTS")
        return HandObjectDetector(arg)
    if name == "zero-shot":
        from v2c_data.pipeline.detect_zero_shot import parse_spec

        return parse_spec(arg)
    if name == "hands":
        from v2c_data.pipeline.detect_hands import parse_spec as parse_hands

        return parse_hands(arg)
    if name == "hands+oid":
        from v2c_data.pipeline.detect_hands_oid import parse_spec as parse_hands_oid

        return parse_hands_oid(arg)
    if name == "hands+zero-shot":
        from v2c_data.pipeline.detect_hands import parse_combined

        if not arg:
            raise DetectorError("detector hands+zero-shot needs a model: hands+zero-shot:MODEL")
        return parse_combined(arg)
    raise DetectorError(f"unknown detector {spec!r}; expected one of {', '.join(DETECTOR_NAMES)}")


@dataclass
class AutoDetector:
    """The default detector: by the clip's source, ``hands+oid`` for self-recorded clips (real footage, often
    hand-held, where frame differences see the camera move) and ``motion`` for the rest (SSv2 clips; the
    generated sample, on which the motion detector was built). It is not a detector of its own: each clip's
    boxes are exactly those of the detector :meth:`for_clip` names."""

    name: str = "auto"
    needs_frames: bool = True
    _detectors: dict = field(default_factory=dict, repr=False)

    def for_clip(self, clip_id: str) -> Detector:
        """The detector that runs on ``clip_id`` (built once per process)."""
        spec = "hands+oid" if clip_id.startswith("self:") else "motion"
        if spec not in self._detectors:
            self._detectors[spec] = load_detector(spec)
        return self._detectors[spec]

    def settings(self) -> dict:
        """The two detectors' names and the motion detector's settings; hands+oid's parameters are its defaults in
        this version of v2c (stored with the run), and are not read here: that would import OpenCV and MediaPipe's
        metadata into the main process of ``v2c predict`` (~0.1 s) for no box."""
        from v2c_data.models.weights import WEIGHTS

        return {"name": self.name, "self": {"name": "hands+oid", "oid_ssd_sha256": WEIGHTS["oid-ssd"].sha256},
                "other": self.for_clip("ssv2:").settings()}  # fmt: skip

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str, **hints) -> Tracks:
        """The boxes of :meth:`for_clip`'s detector. The pipeline asks :meth:`for_clip` itself before decoding, so
        that only the motion detector's clips are downscaled on the way (``hints``: what that detector takes)."""
        return self.for_clip(clip_id).detect(frames, frame_indices, clip_id, **hints)
