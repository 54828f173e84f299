"""Adapter for Shan et al., "Understanding Human Hands in Contact at Internet Scale" (CVPR 2020).

Their detector (https://github.com/ddshan/hand_object_detector) is a Faster R-CNN (ResNet-101) with extra
heads for the hand's contact state, hand side and an offset to the object in contact. It needs their
code, built (``cd lib && python setup.py build develop``), and their weights
(``faster_rcnn_1_8_132028.pth``); neither ships with v2c nor is downloaded. Point ``$HAND_OBJECT_DETECTOR``
at the clone and pass the weights as ``hand-object:WEIGHTS``.

Their demo writes per image two arrays, ``hand_dets`` and ``obj_dets``, one row per box::

    x1, y1, x2, y2, score, contact_state (0..4), offset_dx, offset_dy, offset_magnitude, side (0 left, 1 right)

:func:`dets_to_tracks` turns them into :class:`Tracks`, keeping contact state and side for hands.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from v2c_data.pipeline.detect_base import DetectorError
from v2c_data.pipeline.tracks import CONTACT_STATES, SIDES, Tracks

CLASSES = ("__background__", "targetobject", "hand")
DEFAULT_THRESH_HAND = 0.5
DEFAULT_THRESH_OBJECT = 0.5


def dets_to_tracks(frame_index: int, hand_dets: np.ndarray | None, obj_dets: np.ndarray | None) -> Tracks:
    """Convert one frame's ``hand_dets`` / ``obj_dets`` (N, 10) arrays (or None) into unlinked :class:`Tracks`.

    >>> hands = np.array([[10, 20, 50, 60, 0.9, 3, 0.1, 0.2, 30.0, 1]])
    >>> objects = np.array([[40, 40, 80, 90, 0.8, 0, 0, 0, 0, 0]])
    >>> t = dets_to_tracks(5, hands, objects)
    >>> t.kind.tolist(), t.contact.tolist(), t.side.tolist()
    (['hand', 'object'], ['portable', None], ['right', None])
    """
    parts = []
    for dets, kind in ((hand_dets, "hand"), (obj_dets, "object")):
        if dets is None or len(dets) == 0:
            continue
        dets = np.asarray(dets, dtype=np.float64)
        if dets.ndim != 2 or dets.shape[1] < 10:
            raise DetectorError(f"hand-object {kind} detections: expected (N, 10) rows, got shape {dets.shape}")
        is_hand = kind == "hand"
        contact = [CONTACT_STATES[int(s)] if is_hand else None for s in dets[:, 5]]
        side = [SIDES[int(s)] if is_hand else None for s in dets[:, 9]]
        parts.append(
            Tracks.from_boxes(
                [frame_index] * len(dets), dets[:, :4], [kind] * len(dets), score=dets[:, 4], contact=contact, side=side
            )
        )
    return Tracks.merge(parts)


class HandObjectDetector:
    """Runs Shan et al.'s detector on the requested frames (see the module docstring)."""

    name = "hand-object"
    needs_frames = True

    def __init__(self, weights: str | Path, thresh_hand: float = DEFAULT_THRESH_HAND,
                 thresh_object: float = DEFAULT_THRESH_OBJECT):  # fmt: skip
        self.weights = Path(weights)
        self.thresh_hand, self.thresh_object = thresh_hand, thresh_object
        if not self.weights.is_file():
            raise DetectorError(
                f"hand-object weights {self.weights}: no such file; download faster_rcnn_1_8_132028.pth as "
                f"described at https://github.com/ddshan/hand_object_detector and pass hand-object:PATH"
            )
        self._model = None

    def settings(self) -> dict:
        return {"name": self.name, "weights": str(self.weights.resolve()), "thresh_hand": self.thresh_hand,
                "thresh_object": self.thresh_object}  # fmt: skip

    def _import(self):
        repo = os.environ.get("HAND_OBJECT_DETECTOR")
        if not repo or not (Path(repo) / "lib" / "model").is_dir():
            raise DetectorError(
                "hand-object: set $HAND_OBJECT_DETECTOR to a built clone of "
                "https://github.com/ddshan/hand_object_detector (its lib/model package is needed)"
            )
        sys.path.insert(0, str(Path(repo) / "lib"))
        try:
            from model.faster_rcnn.resnet import resnet  # type: ignore[import-not-found]
            from model.roi_layers import nms  # type: ignore[import-not-found]
            from model.rpn.bbox_transform import bbox_transform_inv, clip_boxes  # type: ignore[import-not-found]
            from model.utils.config import cfg, cfg_from_file  # type: ignore[import-not-found]
        except ImportError as err:
            raise DetectorError(f"hand-object: cannot import its code from {repo}/lib ({err}); build it first") from err
        cfg_from_file(str(Path(repo) / "cfgs" / "res101.yml"))
        return resnet, bbox_transform_inv, clip_boxes, nms, cfg

    def setup(self) -> None:
        """Build the network and load the weights (once)."""
        if self._model is not None:
            return
        import torch

        resnet, *self._ops = self._import()
        model = resnet(np.asarray(CLASSES), 101, pretrained=False, class_agnostic=False)
        model.create_architecture()
        checkpoint = torch.load(self.weights, map_location="cpu")
        model.load_state_dict(checkpoint["model"])
        self._ops[-1].POOLING_MODE = checkpoint.get("pooling_mode", "align")
        self._device = "cuda" if torch.cuda.is_available() else "cpu"
        self._model = model.to(self._device).eval()

    def _detect_frame(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``hand_dets``, ``obj_dets`` of one BGR frame, as their demo computes them."""
        import torch

        bbox_transform_inv, clip_boxes, nms, cfg = self._ops
        image = frame.astype(np.float32) - cfg.PIXEL_MEANS
        scale = float(cfg.TEST.SCALES[0]) / min(image.shape[:2])
        scale = min(scale, float(cfg.TEST.MAX_SIZE) / max(image.shape[:2]))
        import cv2

        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR)
        data = torch.from_numpy(image).permute(2, 0, 1)[None].to(self._device)
        info = torch.tensor([[image.shape[0], image.shape[1], scale]], device=self._device)
        zeros = torch.zeros((1, 1, 5), device=self._device)
        with torch.inference_mode():
            rois, cls_prob, bbox_pred, *_, loss_list = self._model(
                data, info, zeros, torch.zeros(1, device=self._device), zeros
            )
        scores, boxes = cls_prob[0], rois[0, :, 1:5]
        contact = torch.argmax(loss_list[0][0], 2)[0].float()[:, None]
        offset = loss_list[1][0][0].detach()
        side = (torch.sigmoid(loss_list[2][0][0].detach()) > 0.5).float()
        stds = torch.tensor(cfg.TRAIN.BBOX_NORMALIZE_STDS, device=self._device).repeat(len(CLASSES))
        means = torch.tensor(cfg.TRAIN.BBOX_NORMALIZE_MEANS, device=self._device).repeat(len(CLASSES))
        deltas = (bbox_pred[0] * stds + means).view(1, -1, 4 * len(CLASSES))
        pred = clip_boxes(bbox_transform_inv(boxes[None], deltas, 1), info, 1)[0] / scale
        out = []
        for j, thresh in ((2, self.thresh_hand), (1, self.thresh_object)):
            keep = torch.nonzero(scores[:, j] > thresh).view(-1)
            if keep.numel() == 0:
                out.append(np.zeros((0, 10)))
                continue
            dets = torch.cat(
                [pred[keep][:, 4 * j : 4 * j + 4], scores[keep, j, None], contact[keep], offset[keep], side[keep]], 1
            )
            dets = dets[torch.argsort(dets[:, 4], descending=True)]
            dets = dets[nms(dets[:, :4], dets[:, 4], cfg.TEST.NMS).view(-1).long()]
            out.append(dets.cpu().numpy())
        return out[0], out[1]

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str) -> Tracks:
        """Boxes at ``frame_indices`` of ``frames`` with contact state and side for hands."""
        if frames is None:
            return Tracks.empty()
        self.setup()
        return Tracks.merge([dets_to_tracks(int(i), *self._detect_frame(frames[int(i)])) for i in frame_indices])
