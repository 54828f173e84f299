"""Factories for tests and doctests: small, valid instances of the shared nouns.

>>> make_tracks().num_tracks
3
"""

from __future__ import annotations

import numpy as np

from v2c_data.pipeline.tracks import Tracks


def make_tracks(num_frames: int = 6, lift: float = 40.0, slide: float = 0.0, with_hand: bool = True) -> Tracks:
    """A linked put-like clip: track 0 a hand, track 1 an object lifted by ``lift`` px (and slid by
    ``slide`` px) over ``num_frames`` frames with the hand on it, track 2 a static container.

    >>> t = make_tracks(num_frames=3)
    >>> t.track_id.tolist()
    [0, 1, 2, 0, 1, 2, 0, 1, 2]
    """
    rows = []
    for frame in range(num_frames):
        step = frame / max(num_frames - 1, 1)
        x, y = 40.0 + slide * step, 120.0 - lift * np.sin(np.pi * step)
        rows.append((frame, (x - 14, y - 18, x + 16, y + 12), 0, "hand"))
        rows.append((frame, (x - 10, y - 10, x + 10, y + 10), 1, "object"))
        rows.append((frame, (150.0, 110.0, 200.0, 150.0), 2, "object"))
    if not with_hand:
        rows = [row for row in rows if row[3] != "hand"]
    return Tracks.from_boxes(
        frame_index=[r[0] for r in rows],
        xyxy=[r[1] for r in rows],
        track_id=[r[2] for r in rows],
        kind=[r[3] for r in rows],
    )


def crash_once(marker: str, value: object) -> object:
    """Return ``value``; but the first time (``marker`` does not exist yet) create ``marker`` and kill this
    process with SIGKILL, as ``kill -9`` of a worker mid-run would (the executors' fault tests)."""
    import os
    import signal
    from pathlib import Path

    path = Path(marker)
    if not path.exists():
        path.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return value


def crash_always(value: object) -> object:
    """Kill this process with SIGKILL, every time: a file that crashes its decoder (the executors' tests)."""
    import os
    import signal

    os.kill(os.getpid(), signal.SIGKILL)
    return value


class CountingModel:
    """A model stage for the executors' tests: multiplies results by ``factor`` and tags each with the id of
    this instance (one per process or actor), so a test can count how often the model was loaded."""

    def __init__(self, factor: int):
        import uuid

        self.factor, self.instance = factor, uuid.uuid4().hex

    def __call__(self, results: list) -> list:
        return [(value * self.factor, self.instance) for value in results]
