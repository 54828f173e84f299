"""The pictures of the docs that are drawn from a real run (``make docs-pictures``; tests/test_docs.py draws
them into its own temp folder on every run, so the code cannot rot).

``predicted_boxes_picture`` runs ``v2c predict``'s pipeline (the default motion detector) on a transfer clip of
a workspace and draws the frame the object was selected on, with every track's box at that frame: the selected
object in green, the selected target in orange, hands in blue, other objects in grey.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

OBJECT, TARGET, HAND, OTHER = (60, 200, 60), (0, 150, 255), (230, 120, 40), (170, 170, 170)  # BGR
SCALE = 3  # the sample's clips are 240 px high: drawn larger so that the boxes read on a page


def _boxes_at(row: dict, frame: int) -> list[tuple[tuple[int, int, int, int], tuple[int, int, int]]]:
    """``(xyxy, colour)`` of every track's box at ``frame``; the selections are drawn last, on top."""
    chosen = {sel["track_id"]: colour for sel, colour in ((row["object_selection"], OBJECT),
                                                          (row["target_selection"], TARGET)) if sel}  # fmt: skip
    drawn = []
    for track in row["tracks"]:
        if frame in track["frame_index"]:
            xyxy = track["xyxy"][track["frame_index"].index(frame)]
            colour = chosen.get(track["track_id"], HAND if track["kind"] == "hand" else OTHER)
            drawn.append((tuple(int(round(v)) for v in xyxy), colour))
    return sorted(drawn, key=lambda item: item[1] in (OBJECT, TARGET))


def predicted_boxes_picture(workspace: str | Path, out: str | Path, run: str = "docs-boxes") -> dict:
    """Predict the workspace's ``put`` clips with a video (run ``run``), draw the first one that has an object
    and a target, write it to ``out`` (JPEG) and return its prediction row."""
    from v2c_data.pipeline.analyse import PredictSettings
    from v2c_data.pipeline.predict import predict
    from v2c_data.pipeline.runs import load_predictions
    from v2c_data.video import read_frames
    from v2c_data.workspace import Workspace

    ws = Workspace.open(workspace)
    clips = {c["clip_id"]: c for c in ws.load_clips().to_pylist() if c["primitive"] == "put" and c["video_path"]}
    predict(ws.root, PredictSettings(run=run, jobs=1), clip_ids=sorted(clips), progress=False)
    rows = [r for r in load_predictions(ws, run).to_pylist() if r["object_selection"] and r["target_selection"]]
    if not rows:
        raise RuntimeError(f"{ws.root}: no put clip has both an object and a target in run {run!r}")
    row = rows[0]
    frame_index = row["object_selection"]["frame_index"]
    frame = np.ascontiguousarray(read_frames(ws.resolve_video(clips[row["clip_id"]]))[frame_index])
    image = cv2.resize(frame, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)
    for (x1, y1, x2, y2), colour in _boxes_at(row, frame_index):
        cv2.rectangle(image, (x1 * SCALE, y1 * SCALE), (x2 * SCALE, y2 * SCALE), colour, 2 * SCALE)
    label = f"{row['clip_id']} frame {frame_index}: object (green), target (orange), hand (blue)"
    cv2.putText(image, label, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2, cv2.LINE_AA)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), image, [cv2.IMWRITE_JPEG_QUALITY, 88]):
        raise OSError(f"{out}: could not write the picture")
    return row
