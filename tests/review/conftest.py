"""Fixtures of the review UI tests: a sample workspace with one prediction run, and a running app."""

from __future__ import annotations

import shutil
from types import SimpleNamespace

import cv2
import pytest

from v2c_data import schema
from v2c_data.review.app import launch
from v2c_data.testing import free_port
from v2c_data.video import read_frames
from v2c_data.workspace import Workspace, write_parquet_atomic

NUM_PREDICTED = 6



def add_predictions(ws: Workspace) -> list[str]:
    """Write ``predictions/run1.parquet`` for the first labelled clips (scores falling, keyframes, crops).

    The last predicted clip gets a command that disagrees with its label. Returns the predicted clip ids.
    """
    labelled = [c for c in ws.load_clips().to_pylist() if c["command"] and c["video_path"]][:NUM_PREDICTED]
    rows, updated = [], []
    for i, row in enumerate(labelled):
        clip = SimpleNamespace(**row)
        frames = read_frames(ws.resolve_video(row), max_frames=8)
        height, width = frames.shape[1:3]
        media = ws.clip_media_dir(clip.clip_id)
        media.mkdir(parents=True, exist_ok=True)
        box = [width * 0.25, height * 0.25, width * 0.6, height * 0.7]
        cv2.imwrite(str(media / "kf_3.jpg"), frames[3])
        x0, y0, x1, y1 = (int(v) for v in box)
        cv2.imwrite(str(media / "crop_object.jpg"), frames[3][y0:y1, x0:x1])
        relative = str((media / "crop_object.jpg").relative_to(ws.media_dir))
        score = 0.9 - 0.1 * i
        action = clip.primitive
        command = clip.command if i < NUM_PREDICTED - 1 else f"touch {clip.object}"
        others = [p for p in schema.PRIMITIVES if p != action][:4]
        rows.append({
            "clip_id": clip.clip_id, "run": "run1", "status": "ok", "num_frames": len(frames),
            "width": width, "height": height, "keyframes": [3], "tracks": [], "candidates": [],
            "object_selection": {"role": "object", "track_id": 1, "frame_index": 3, "xyxy": box,
                                 "crop_path": relative, "answer": "a <b>shiny</b> thing", "name": clip.object,
                                 "name_set": clip.object_set},
            "action": action if i < NUM_PREDICTED - 1 else "touch", "action_score": score,
            "action_topk": [{"action": action, "score": score}] + [{"action": o, "score": 0.01} for o in others],
            "action_source": "model", "object": clip.object, "preposition": clip.preposition,
            "target": clip.target, "command": command,
        })  # fmt: skip
        updated.append(
            {**row, "keyframes": [3], "keyframe_paths": [str((media / "kf_3.jpg").relative_to(ws.media_dir))]}
        )
    ws.replace_clips(schema.from_rows(updated, schema.CLIPS, "test clips"))
    write_parquet_atomic(ws.predictions_dir / "run1.parquet", schema.from_rows(rows, schema.PREDICTIONS, "run1"),
                         schema.PREDICTIONS)  # fmt: skip
    return [r["clip_id"] for r in rows]


@pytest.fixture(scope="module")
def review_workspace(sample_workspace_readonly, tmp_path_factory) -> Workspace:
    """A private copy of the sample workspace with one prediction run (shared by one test module)."""
    root = tmp_path_factory.mktemp("review") / "ws"
    shutil.copytree(sample_workspace_readonly.root, root)
    ws = Workspace.open(root)
    ws.predicted = add_predictions(ws)
    return ws


@pytest.fixture(scope="module")
def running_app(review_workspace):
    """The review app of ``review_workspace`` listening on a free port: yields (url, ReviewApp)."""
    port = free_port()
    demo, app = launch(review_workspace.root, port=port, block=False)
    try:
        yield f"http://127.0.0.1:{port}/", app
    finally:
        demo.close()
        app.close()
