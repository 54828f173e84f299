"""``Tracks``: the boxes of one clip, as columns, passed between detect, track and select.

One row per box: the frame it is in, its ``xyxy`` corners in pixels, the trajectory it belongs to
(``track_id``; -1 until :func:`v2c_data.pipeline.track.track` links it), the detector's ``score`` and its
``kind`` (``hand`` or ``object``). Optional per-box columns keep what some detectors add: ``contact`` and
``side`` (Shan et al.'s hand-object detector), ``label`` (a category given by the annotation, e.g.
Something-Else), ``blur`` (the crop's variance of the Laplacian, filled by
:func:`v2c_data.pipeline.select.with_blur`).

It is not a video, a set of crops, or the selection result; it only holds boxes. It never changes in
place: indexing and ``with_*`` return new objects.

>>> t = Tracks.from_boxes(frame_index=[0, 0, 1], xyxy=[[0, 0, 10, 10], [5, 5, 9, 9], [1, 0, 11, 10]],
...                       kind=["hand", "object", "hand"])
>>> len(t), t.num_hands, t.track_id.tolist()
(3, 2, [-1, -1, -1])
>>> t[t.is_hand].frame_index.tolist()
[0, 1]
>>> len(Tracks.merge([t, Tracks.empty()]))
3
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from v2c_data.errors import V2CError

KINDS: tuple[str, ...] = ("hand", "object")
CONTACT_STATES: tuple[str, ...] = ("none", "self", "other", "portable", "stationary")
"""Shan et al.'s hand contact states, in the order of their class ids 0..4."""
SIDES: tuple[str, ...] = ("left", "right")
"""Shan et al.'s hand side, in the order of their class ids 0..1."""

_OPTIONAL = ("contact", "side", "label", "blur")


class TracksError(V2CError, ValueError):
    """Columns of a :class:`Tracks` do not fit together."""


@dataclass(frozen=True, eq=False)
class Tracks:
    """Boxes of one clip as parallel columns (n rows). See the module docstring."""

    frame_index: np.ndarray  # (n,) int64
    xyxy: np.ndarray  # (n, 4) float64, x1 <= x2, y1 <= y2
    track_id: np.ndarray  # (n,) int64, -1 = not linked yet
    score: np.ndarray  # (n,) float64
    kind: np.ndarray  # (n,) str: hand | object
    contact: np.ndarray | None = None  # (n,) str or None entries
    side: np.ndarray | None = None  # (n,) str or None entries
    label: np.ndarray | None = None  # (n,) str or None entries
    blur: np.ndarray | None = None  # (n,) float64, nan = unknown

    def __post_init__(self) -> None:
        n = len(self.frame_index)
        checks = {
            "frame_index": (self.frame_index, (n,)),
            "xyxy": (self.xyxy, (n, 4)),
            "track_id": (self.track_id, (n,)),
            "score": (self.score, (n,)),
            "kind": (self.kind, (n,)),
        }
        checks.update({name: (getattr(self, name), (n,)) for name in _OPTIONAL if getattr(self, name) is not None})
        for name, (column, shape) in checks.items():
            if not isinstance(column, np.ndarray) or column.shape != shape:
                found = getattr(column, "shape", type(column).__name__)
                raise TracksError(f"Tracks.{name} must be an array of shape {shape}, got {found}")
        bad_kind = set(self.kind.tolist()) - set(KINDS)  # not np.unique: it sorts, and imports numpy.ma (~10 ms)
        if bad_kind:
            raise TracksError(f"Tracks.kind must be one of {KINDS}, got {sorted(bad_kind)}")
        if n and bool(((self.xyxy[:, 2] < self.xyxy[:, 0]) | (self.xyxy[:, 3] < self.xyxy[:, 1])).any()):
            raise TracksError("Tracks.xyxy must have x1 <= x2 and y1 <= y2 in every row")

    # ---- building ------------------------------------------------------------------------------
    @classmethod
    def from_boxes(
        cls,
        frame_index: Sequence[int] | np.ndarray,
        xyxy: Sequence[Sequence[float]] | np.ndarray,
        kind: Sequence[str] | np.ndarray,
        track_id: Sequence[int] | np.ndarray | None = None,
        score: Sequence[float] | np.ndarray | None = None,
        **optional: Sequence | np.ndarray | None,
    ) -> Tracks:
        """Build from lists or arrays; ``track_id`` defaults to -1 (unlinked), ``score`` to 1."""
        frame_index = np.asarray(frame_index, dtype=np.int64).reshape(-1)
        n = len(frame_index)
        extra = {}
        for name, column in optional.items():
            if name not in _OPTIONAL:
                raise TracksError(f"Tracks has no column {name!r}; optional columns are {_OPTIONAL}")
            if column is not None:
                extra[name] = np.asarray(column, dtype=np.float64 if name == "blur" else object)
        return cls(
            frame_index=frame_index,
            xyxy=np.asarray(xyxy, dtype=np.float64).reshape(n, 4) if n else np.zeros((0, 4)),
            track_id=np.full(n, -1, np.int64) if track_id is None else np.asarray(track_id, dtype=np.int64),
            score=np.ones(n) if score is None else np.asarray(score, dtype=np.float64),
            kind=np.asarray(kind, dtype=object).reshape(-1) if n else np.zeros(0, dtype=object),
            **extra,
        )

    @classmethod
    def empty(cls) -> Tracks:
        """No boxes."""
        return cls.from_boxes([], np.zeros((0, 4)), [])

    @classmethod
    def merge(cls, parts: Sequence[Tracks]) -> Tracks:
        """Concatenate ``parts`` in order; an optional column present in any part is kept (None elsewhere)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        columns = {
            name: np.concatenate([getattr(p, name) for p in parts])
            for name in ("frame_index", "xyxy", "track_id", "score", "kind")
        }
        for name in _OPTIONAL:
            if any(getattr(p, name) is not None for p in parts):
                fill = np.nan if name == "blur" else None
                dtype = np.float64 if name == "blur" else object
                columns[name] = np.concatenate(
                    [
                        getattr(p, name) if getattr(p, name) is not None else np.full(len(p), fill, dtype=dtype)
                        for p in parts
                    ]
                )
        return cls(**columns)

    # ---- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.frame_index)

    def __getitem__(self, index: np.ndarray | slice | Sequence[int]) -> Tracks:
        """Rows selected by a boolean mask, an index array or a slice, as a new :class:`Tracks`."""
        if isinstance(index, int | np.integer):
            index = [int(index)]
        columns = {}
        for f in fields(self):
            column = getattr(self, f.name)
            columns[f.name] = None if column is None else column[index]
        return Tracks(**columns)

    @property
    def is_hand(self) -> np.ndarray:
        return self.kind == "hand"

    @property
    def is_object(self) -> np.ndarray:
        return self.kind == "object"

    @property
    def num_hands(self) -> int:
        return int(self.is_hand.sum())

    @property
    def num_objects(self) -> int:
        return int(self.is_object.sum())

    @property
    def num_tracks(self) -> int:
        """Distinct linked trajectories (ids >= 0)."""
        return int(np.unique(self.track_id[self.track_id >= 0]).size)

    @property
    def centers(self) -> np.ndarray:
        """(n, 2) box centres ``(cx, cy)``."""
        return np.stack([(self.xyxy[:, 0] + self.xyxy[:, 2]) / 2, (self.xyxy[:, 1] + self.xyxy[:, 3]) / 2], 1)

    def with_track_id(self, track_id: np.ndarray) -> Tracks:
        """A copy with new track ids (the original is unchanged)."""
        return replace(self, track_id=np.asarray(track_id, dtype=np.int64))

    def with_blur(self, blur: np.ndarray) -> Tracks:
        """A copy with a per-box blur score column (the original is unchanged)."""
        return replace(self, blur=np.asarray(blur, dtype=np.float64))

    def clipped(self, width: int, height: int) -> Tracks:
        """The boxes cut to the frame (``0..width`` x ``0..height``); rows left with no area (a box carried or
        padded wholly off the frame) are dropped.

        >>> t = Tracks.from_boxes([0, 1], np.array([[-5.0, 10, 20, 30], [330, 0, 350, 9]]), ["hand", "object"])
        >>> c = t.clipped(320, 240)
        >>> c.xyxy.tolist(), c.frame_index.tolist()
        ([[0.0, 10.0, 20.0, 30.0]], [0])
        """
        xyxy = self.xyxy.clip(0, [width, height, width, height])
        keep = (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
        return replace(self, xyxy=xyxy)[keep]

    def sorted(self) -> Tracks:
        """A copy sorted by (track_id, frame_index) - the order trajectories are read in."""
        return self[np.lexsort((self.frame_index, self.track_id))]

    def __repr__(self) -> str:
        boxes = f"{len(self)} boxes: {self.num_hands} hand, {self.num_objects} object, {self.num_tracks} tracks"
        return f"Tracks({boxes})"
