"""Something-Else box annotations (Materzynska et al., CVPR 2020) as a detector for SSv2 clips.

The annotation files (``bounding_box_smthsmth_part*.json``) map an SSv2 video id to one record per
annotated frame (all frames of the 12 fps video); ``standard_category`` "0000", "0001", ... is the
object's identity in the order of the clip's placeholders (``gt_placeholders``), "hand" a hand. A record
reads like::

    "151201": [{"name": "151201/0001.jpg", "gt_placeholders": ["bottle"], "nr_instances": 2,
                "labels": [{"box2d": {"x1": 16.6, "y1": 95.5, "x2": 137.2, "y2": 178.6},
                            "category": "bottle", "standard_category": "0000"},
                           {"box2d": {...}, "category": "hand", "standard_category": "hand"}]}, ...]

Frame ``NNNN.jpg`` is frame index ``NNNN - 1``. Object boxes keep their annotated identity as track id
(``0000`` -> 0); hand boxes come unlinked (-1) and are linked by the tracker. Clips are looked up by
the SSv2 id of ``ssv2:<id>``; a clip with no record gets no boxes.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np
import orjson

from v2c_data.pipeline.detect_base import DetectorError
from v2c_data.pipeline.tracks import Tracks

_FRAME_NAME = re.compile(r"(\d+)\.\w+$")


@functools.lru_cache(maxsize=2)
def load_annotations(path: str) -> dict[str, list[dict]]:
    """The parsed annotation file (cached per path); raise :class:`DetectorError` naming it if unreadable."""
    try:
        data = orjson.loads(Path(path).read_bytes())
    except OSError as err:
        raise DetectorError(f"something-else annotations {path}: cannot read ({err})") from err
    except orjson.JSONDecodeError as err:
        raise DetectorError(f"something-else annotations {path}: not JSON ({err})") from err
    if not isinstance(data, dict):
        raise DetectorError(f"something-else annotations {path}: expected an object of video id -> frames")
    return data


def records_to_tracks(video_id: str, records: list[dict], where: str = "something-else") -> Tracks:
    """Convert one video's frame records into :class:`Tracks` (all annotated frames)."""
    frames, boxes, ids, kinds, labels = [], [], [], [], []
    for position, record in enumerate(records):
        match = _FRAME_NAME.search(str(record.get("name", "")))
        if match is None:
            raise DetectorError(f"{where}: video {video_id} frame record {position}: bad name {record.get('name')!r}")
        frame = int(match.group(1)) - 1
        for label in record.get("labels", []):
            try:
                box = label["box2d"]
                xyxy = [float(box["x1"]), float(box["y1"]), float(box["x2"]), float(box["y2"])]
            except (KeyError, TypeError, ValueError) as err:
                raise DetectorError(
                    f"{where}: video {video_id} frame {frame}: box2d needs numeric x1, y1, x2, y2 ({err!r})"
                ) from err
            xyxy = [min(xyxy[0], xyxy[2]), min(xyxy[1], xyxy[3]), max(xyxy[0], xyxy[2]), max(xyxy[1], xyxy[3])]
            identity = str(label.get("standard_category", ""))
            is_hand = identity == "hand" or label.get("category") == "hand"
            frames.append(frame)
            boxes.append(xyxy)
            kinds.append("hand" if is_hand else "object")
            ids.append(-1 if is_hand or not identity.isdigit() else int(identity))
            labels.append(label.get("category"))
    if not frames:
        return Tracks.empty()
    return Tracks.from_boxes(frames, boxes, kinds, track_id=ids, label=labels)


class SomethingElseDetector:
    """Reads boxes from a Something-Else annotation file; needs no video."""

    name = "something-else"
    needs_frames = False

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise DetectorError(f"something-else annotations {self.path}: no such file")

    def settings(self) -> dict:
        return {"name": self.name, "path": str(self.path.resolve())}

    def detect(self, frames: np.ndarray | None, frame_indices: np.ndarray | None, clip_id: str) -> Tracks:
        """Boxes of ``clip_id`` at ``frame_indices`` (all annotated frames when None)."""
        video_id = clip_id.partition(":")[2] or clip_id
        records = load_annotations(str(self.path)).get(video_id)
        if not records:
            return Tracks.empty()
        tracks = records_to_tracks(video_id, records, where=str(self.path))
        if frame_indices is None:
            return tracks
        return tracks[np.isin(tracks.frame_index, np.asarray(frame_indices))]

    def frame_indices(self, clip_id: str) -> np.ndarray:
        """The annotated frames of ``clip_id`` (used when the clip has no video)."""
        return np.unique(self.detect(None, None, clip_id).frame_index)
