"""What every detector is: the :class:`Detector` interface and :class:`DetectorError`.

Detector modules (``detect_motion``, ``detect_something_else``, ``detect_hand_object``, ``detect_zero_shot``,
...) import this module only; :mod:`.detect` picks one by name and imports them, so nothing imports back.

Every detector is called as ``detector.detect(frames, frame_indices, clip_id) -> Tracks``: ``frames`` is the
whole decoded clip (T, H, W, 3) BGR, or None when the clip has no video (only detectors with
``needs_frames = False`` can work then), and ``frame_indices`` the frames to report boxes for (the
keyframes). Boxes come back unlinked (track id -1) unless the source knows identities.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from v2c_data.errors import V2CError
from v2c_data.pipeline.tracks import Tracks


class DetectorError(V2CError, ValueError):
    """A detector cannot be loaded or cannot read its input."""


class Detector(Protocol):
    """What the pipeline calls; see the module docstring."""

    name: str
    needs_frames: bool

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray, clip_id: str) -> Tracks:
        """Boxes of ``clip_id`` at ``frame_indices``."""
        ...

    def settings(self) -> dict:
        """What identifies this detector and its parameters, stored with the run."""
        ...
