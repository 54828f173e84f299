"""Run in FiftyOne's own virtualenv (.cache/venv-fiftyone, `make fiftyone`) by tests/interop/test_fiftyone.py.

``python fiftyone_dataset.py WS NAME`` builds the FiftyOne dataset of workspace WS with
:func:`v2c_data.interop.to_fiftyone`, loads it back by name and prints what it holds as JSON: samples, their
fields per clip, frames and detections per frame field, and the clips a reviewer changed.
"""

import json
import sys


def main(workspace: str, name: str) -> None:
    import fiftyone as fo  # imported here: pytest collects this file too
    from fiftyone import ViewField as F

    from v2c_data.interop import to_fiftyone

    to_fiftyone(workspace, name)
    dataset = fo.load_dataset(name)
    fields = ["clip_id", "split", "label_command", "proposed_command", "proposal_source", "proposed_score", "run",
              "review_status", "reviewer", "reviewed_command"]
    changed = dataset.match(F("reviewed_command") != None).match(F("proposed_command") != F("reviewed_command"))  # noqa: E711
    print(json.dumps({
        "samples": len(dataset), "media_type": dataset.media_type,
        "fields": {s.clip_id: {f: s[f] for f in fields} for s in dataset},
        "frames": dataset.count("frames"),
        "detections": {f: dataset.count(f"frames.{f}.detections") for f in ("predicted", "reviewed")},
        "labels": {f: sorted(dataset.distinct(f"frames.{f}.detections.label")) for f in ("predicted", "reviewed")},
        "changed": sorted(changed.values("clip_id")),
    }))


if __name__ == "__main__":
    main(*sys.argv[1:3])
