"""Pre-annotation on real footage: hand recall and the selected object against human-drawn boxes, and its cost.

The 13 Something-Else SSv2 clips of ``../shared/real/something_else/videos/`` (or ``$V2C_REAL_DIR``), whose every
frame carries hand and object boxes (``../shared/ssv2/something-else-boxes-sample.json``), are ingested into a
temporary workspace as self-recorded videos (``v2c ingest``) and pre-annotated (``v2c predict``, default jobs,
the default detector unless ``--detector``), as a user would. Per clip and in total, per annotated frame:

- hand recall: annotated hand boxes matched (IoU >= 0.5) by a predicted hand box of the same frame; hand
  precision: predicted hand boxes of the annotated frames that match an annotated hand (a false hand is drawn on
  the review page and counts in the selection's hand overlap);
- object rate: annotated frames of the clip's object (its first placeholder) where the selected object's
  track has a box with IoU >= 0.5; the clip's object is *right* when that holds on at least half its frames;
- the target (second placeholder, where the clip has one) the same way, with the selected target's track, and
  its mean IoU over the annotated frames (0 where no target is selected);
- the run's status and reason per clip (failures counted by reason);
- cost: ``v2c predict``'s wall time end to end against a plain decode of the same clips (PyAV, every frame),
  and the detector's own time per frame (in this process, on the decoded analysis frames) against that decode.

Clips 2, 4, 862, 2003, 3201, 6981, 13201 (the seven lowest ids) are the ones the real-footage detector was
tuned on; 22983, 44862, 57082, 77005, 80962, 151201 were not: totals are reported for both groups apart.
``--smoke`` runs three clips (44862, 2, 3201). Without the footage the script says so and exits with 2.

    python benchmarks/bench_real.py                       # the 13 clips, the default detector
    python benchmarks/bench_real.py --detector hands      # another detector
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402

from v2c_data.pipeline.boxes import iou_few  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TUNED = ("2", "4", "862", "2003", "3201", "6981", "13201")
HELD_OUT = ("22983", "44862", "57082", "77005", "80962", "151201")
SMOKE = ("44862", "2", "3201")
MATCH_IOU = 0.5


def real_dir() -> Path:
    """``$V2C_REAL_DIR`` or ``../shared/real`` beside the checkout."""
    return Path(os.environ.get("V2C_REAL_DIR") or ROOT.parent / "shared" / "real")


def boxes_file(real: Path) -> Path:
    return real.parent / "ssv2" / "something-else-boxes-sample.json"


def iou(a, b) -> float:
    """The pipeline's own IoU (:func:`v2c_data.pipeline.boxes.iou_few`) of two boxes."""
    return float(iou_few([list(map(float, a))], [list(map(float, b))])[0, 0])


def load_truth(path: Path) -> dict[str, dict[int, dict]]:
    """Per SSv2 id, per frame index (``NNNN.jpg`` is frame NNNN - 1): hand boxes, object and target box.

    The file holds, per id, one record a frame like ``{"name": "151201/0001.jpg", "gt_placeholders":
    ["bottle"], "labels": [{"box2d": {"x1": .., "y1": .., "x2": .., "y2": ..}, "category": "hand",
    "standard_category": "hand"}, {..., "category": "bottle", "standard_category": "0000"}]}``."""
    truth: dict[str, dict[int, dict]] = {}
    for video_id, records in json.loads(path.read_text(encoding="utf-8")).items():
        frames = truth.setdefault(video_id, {})
        for record in records:
            index = int(Path(record["name"]).stem) - 1
            entry = frames.setdefault(index, {"hands": [], "object": None, "target": None})
            for label in record["labels"]:
                b = label["box2d"]
                box = (b["x1"], b["y1"], b["x2"], b["y2"])
                if label["category"] == "hand":
                    entry["hands"].append(box)
                elif label.get("standard_category") == "0000" and entry["object"] is None:
                    entry["object"] = box
                elif label.get("standard_category") == "0001" and entry["target"] is None:
                    entry["target"] = box
    return truth


def track_boxes(row: dict, track_id: int | None) -> dict[int, list]:
    if track_id is None:
        return {}
    for track in row["tracks"] or []:
        if track["track_id"] == track_id:
            return dict(zip(track["frame_index"], track["xyxy"], strict=True))
    return {}


def score_clip(row: dict, truth: dict[int, dict]) -> dict:
    """The per-frame comparison of one clip's prediction row with its boxes."""
    hands: dict[int, list] = {}
    for track in row["tracks"] or []:
        if track["kind"] == "hand":
            for frame, box in zip(track["frame_index"], track["xyxy"], strict=True):
                hands.setdefault(frame, []).append(box)
    selected = {key: track_boxes(row, (row[f"{key}_selection"] or {}).get("track_id")) for key in ("object", "target")}
    out = {"hand_frames": 0, "hand_hits": 0, "hand_boxes": 0, "hand_true": 0, "object_frames": 0, "object_hits": 0,
           "target_frames": 0, "target_hits": 0, "object_iou": 0.0, "target_iou": 0.0}  # fmt: skip
    for frame, entry in truth.items():
        for found in hands.get(frame, []):  # precision: predicted hand boxes of annotated frames that are a hand
            out["hand_boxes"] += 1
            out["hand_true"] += any(iou(found, box) >= MATCH_IOU for box in entry["hands"])
        for box in entry["hands"]:
            out["hand_frames"] += 1
            out["hand_hits"] += any(iou(p, box) >= MATCH_IOU for p in hands.get(frame, []))
        for key in ("object", "target"):
            if entry[key] is not None:
                out[f"{key}_frames"] += 1
                found = selected[key].get(frame)
                overlap = iou(found, entry[key]) if found is not None else 0.0
                out[f"{key}_hits"] += overlap >= MATCH_IOU
                out[f"{key}_iou"] += overlap
    for key in ("object", "target"):  # the mean IoU over the annotated frames (0 where nothing is selected)
        out[f"{key}_iou"] /= max(out[f"{key}_frames"], 1)
    out["right_object"] = out["object_frames"] > 0 and out["object_hits"] >= out["object_frames"] / 2
    out["has_target"] = out["target_frames"] > 0
    out["right_target"] = out["has_target"] and out["target_hits"] >= out["target_frames"] / 2
    out["status"], out["reason"] = row["status"], row["reason"]
    out["label"] = next((t["label"] for t in row["tracks"] or [] if row["object_selection"]
                         and t["track_id"] == row["object_selection"]["track_id"]), None)  # fmt: skip
    return out


def decode_seconds(paths: list[Path]) -> tuple[float, int]:
    """Seconds to decode every frame of ``paths`` with PyAV (one thread each), and the frames decoded."""
    import av

    started, frames = time.perf_counter(), 0
    for path in paths:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                frame.to_ndarray(format="bgr24")
                frames += 1
    return time.perf_counter() - started, frames


def detector_seconds(spec: str, paths: list[Path]) -> tuple[float, int]:
    """Seconds the detector ``spec`` takes on the analysis frames of ``paths`` (decoded first, not timed)."""
    from v2c_data.pipeline.analyse import PredictSettings, _decode
    from v2c_data.pipeline.detect import load_detector

    detector = load_detector(spec)
    settings = PredictSettings(detector=spec)
    total, frames = 0.0, 0
    for path in paths:
        decoded = _decode(str(path), settings)
        hint = {"keyframes": decoded.positions(decoded.keyframes)} if getattr(detector, "uses_keyframes", False) else {}
        started = time.perf_counter()
        detector.detect(decoded.frames, np.arange(len(decoded.frames)), f"self:{path.stem}", **hint)  # as ingested
        total += time.perf_counter() - started
        frames += len(decoded.frames)
    return total, frames


def v2c(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "v2c_data", *args], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"v2c {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return done


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--detector", help="v2c predict's --detector (default: its own default)")
    parser.add_argument("--jobs", type=int, help="v2c predict's --jobs (default: its own default)")
    parser.add_argument("--clips", nargs="+", help="SSv2 ids to run (default: all 13; --smoke: 3)")
    args = parser.parse_args()
    real = real_dir()
    videos = real / "something_else" / "videos"
    if not videos.is_dir() or not boxes_file(real).is_file():
        print(f"no real footage at {videos} (or its boxes at {boxes_file(real)}); set $V2C_REAL_DIR", file=sys.stderr)
        sys.exit(2)
    ids = args.clips or (SMOKE if args.smoke else TUNED + HELD_OUT)
    truth = load_truth(boxes_file(real))
    report = Report("real", args)
    with tempfile.TemporaryDirectory(prefix="v2c-bench-real-") as tmp:
        source = Path(tmp) / "videos"
        source.mkdir()
        paths = []
        for video_id in ids:
            path = videos / f"{video_id}.webm"
            if not path.is_file():
                sys.exit(f"{path}: no such clip; expected one of {', '.join(TUNED + HELD_OUT)}")
            (source / path.name).symlink_to(path)
            paths.append(path)
        ws = Path(tmp) / "ws"
        v2c("ingest", str(source), "--workspace", str(ws))
        predict = ["predict", str(ws), "--run", "real"]
        predict += ["--detector", args.detector] if args.detector else []
        predict += ["--jobs", str(args.jobs)] if args.jobs else []
        started = time.perf_counter()
        v2c(*predict)
        predict_s = time.perf_counter() - started
        import pyarrow.parquet as pq

        clips = pq.read_table(ws / "clips.parquet", columns=["clip_id", "video_path"]).to_pylist()
        by_clip = {c["clip_id"]: Path(c["video_path"]).stem for c in clips}
        rows = pq.read_table(ws / "predictions" / "real.parquet").to_pylist()
        run = json.loads((ws / "predictions" / "real.json").read_text(encoding="utf-8"))
    detector = run.get("detector") or args.detector
    results = {by_clip[row["clip_id"]]: score_clip(row, truth[by_clip[row["clip_id"]]]) for row in rows}
    print(f"detector {detector}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'clip':>7} {'group':8} {'hands':>9} {'object':>9} right {'target, IoU':>14} right  status   "
          "reason / label")
    for video_id in ids:
        r = results[video_id]
        group = "tuned" if video_id in TUNED else "held-out"
        target = (f"{r['target_hits']:>3}/{r['target_frames']:<4} {r['target_iou']:.2f}" if r["has_target"]
                  else f"{'-':>14}")  # fmt: skip
        print(f"{video_id:>7} {group:8} {r['hand_hits']:>3}/{r['hand_frames']:<4} {r['object_hits']:>3}/"
              f"{r['object_frames']:<4} {'yes' if r['right_object'] else 'no':5} {target} "
              f"{('yes' if r['right_target'] else 'no') if r['has_target'] else '-':5}  {r['status']:8} "
              f"{r['reason'] or ''} / {r['label'] or ''}")  # fmt: skip
    for group, members in (("tuned", TUNED), ("held-out", HELD_OUT), ("all", TUNED + HELD_OUT)):
        chosen = [results[i] for i in members if i in results]
        if not chosen:
            continue
        total = {k: sum(r[k] for r in chosen) for k in ("hand_frames", "hand_hits", "hand_boxes", "hand_true",
                                                         "object_frames", "object_hits")}  # fmt: skip
        report.add(f"{group}: hand recall", total["hand_hits"] / max(total["hand_frames"], 1), unit="",
                   target=">= 0.85" if group == "all" else None,
                   note=f"{total['hand_hits']}/{total['hand_frames']} annotated hand boxes")  # fmt: skip
        report.add(f"{group}: hand precision", total["hand_true"] / max(total["hand_boxes"], 1), unit="",
                   note=f"{total['hand_true']}/{total['hand_boxes']} predicted hand boxes of annotated frames")
        report.add(f"{group}: object IoU>=0.5 rate", total["object_hits"] / max(total["object_frames"], 1), unit="",
                   target=">= 0.6", note=f"{total['object_hits']}/{total['object_frames']} annotated object frames")
        report.add(f"{group}: right object", sum(r["right_object"] for r in chosen), unit="clips",
                   target=">= 9 of 13" if group == "all" else None, note=f"of {len(chosen)}")
        with_target = [r for r in chosen if r["has_target"]]
        if with_target:
            hits, frames = sum(r["target_hits"] for r in with_target), sum(r["target_frames"] for r in with_target)
            report.add(f"{group}: target IoU>=0.5 rate", hits / max(frames, 1), unit="",
                       note=f"{hits}/{frames} annotated target frames")  # fmt: skip
            report.add(f"{group}: right target", sum(r["right_target"] for r in with_target), unit="clips",
                       note=f"of {len(with_target)} with a target")
        reasons = [r["reason"] or r["status"] for r in chosen if r["status"] == "failed"]
        report.add(f"{group}: failed", len(reasons), unit="clips",
                   note=", ".join(f"{x} {reasons.count(x)}" for x in sorted(set(reasons))) or None)
    decode_s, decoded = decode_seconds(paths)
    report.add("v2c predict, end to end", predict_s, unit="s", baseline=decode_s, baseline_name="decode",
               target="<= 10x decode", note=f"{len(paths)} clips, {decoded} frames")
    if detector:
        detect_s, frames = detector_seconds(detector, paths)
        report.add("detector per frame", 1000 * detect_s / max(frames, 1), unit="ms",
                   baseline=1000 * decode_s / max(decoded, 1), baseline_name="decode per frame")
    report.finish()


if __name__ == "__main__":
    main()
