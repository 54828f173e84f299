"""FiftyOne (issue 32): the workspace as a dataset of video samples, built in FiftyOne's own environment with its
own MongoDB, loaded back; its counts and fields match the workspace."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from v2c_data.interop.base import load_clip_records
from v2c_data.review.store import ReviewStore

HELPER = Path(__file__).with_name("fiftyone_dataset.py")
ROOT = Path(__file__).resolve().parents[2]


def test_the_dataset_holds_every_clip_its_boxes_and_reviews(predicted_workspace, tool_python, tmp_path):
    python = tool_python("fiftyone")
    ws = predicted_workspace
    corrected, rejected = ws.predicted[:2]
    with ReviewStore.open(ws) as store:  # one correction, one rejection: what the dataset must show
        store.record(corrected, "ana", "corrected", action="put", object="apple", preposition="into", target="bowl")
        store.record(rejected, "ben", "rejected")
    records = {r.clip_id: r for r in load_clip_records(ws)}
    env = {**os.environ, "PYTHONPATH": str(ROOT), "FIFTYONE_DATABASE_DIR": str(tmp_path / "db"),
           "FIFTYONE_DO_NOT_TRACK": "true", "FIFTYONE_DATABASE_VALIDATION": "false"}  # fmt: skip
    done = subprocess.run([str(python), str(HELPER), str(ws.root), "v2c-test"], capture_output=True, text=True,
                          env=env, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    seen = json.loads(done.stdout.strip().splitlines()[-1])
    assert (seen["samples"], seen["media_type"]) == (len(records), "video")
    assert set(seen["fields"]) == set(records)
    for clip_id, record in records.items():
        fields = seen["fields"][clip_id]
        assert (fields["split"], fields["label_command"]) == (record.split, record.label_command)
        assert (fields["proposed_command"], fields["run"]) == (record.proposal["command"], record.run)
    reviewed = {k: seen["fields"][corrected][k] for k in ("review_status", "reviewer", "reviewed_command")}
    assert reviewed == {"review_status": "corrected", "reviewer": "ana", "reviewed_command": "put apple into bowl"}
    assert (seen["fields"][rejected]["review_status"], seen["fields"][rejected]["reviewer"]) == ("rejected", "ben")
    assert seen["changed"] == [corrected]
    boxes = sum(len(t.frame_index) for r in records.values() for t in r.tracks)
    assert seen["detections"]["predicted"] == boxes > 0
    relabelled = sum(len(t.frame_index) for t in records[corrected].tracks if t.role != "hand")
    assert seen["detections"]["reviewed"] == relabelled
    assert set(seen["labels"]["reviewed"]) <= {"apple", "bowl"}
    assert seen["frames"] == len({(c, f) for c, r in records.items() for t in r.tracks for f in t.frame_index})
