"""Names and actions before any review: the zero-shot namers on real crops, the trajectory prior on the sample.

Names (per namer; ``imagenet``: EfficientNet-Lite0 through ``annotations/names_imagenet.csv``, its threshold
``IMAGENET_UNKNOWN_BELOW``): on real crops with known names (``benchmarks/real_crops.py``: the 13 Something-Else
clips at their human boxes, opencv-doc's cup and box at their drawn boxes, scikit-image's and opencv-doc's photos),
  proposed_right_share (top-1 right among the proposals that are not ``unknown``; target >= 0.6),
  mean_score_right_vs_wrong (target: right > wrong), unknown_share_without_class (crops whose category the namer
  has no class for that end ``unknown``; target >= 0.5), top5_right_share, the share right on the Something-Else
  crops alone, and the opencv-doc clips' crops (cup, box). The threshold and the table were set looking at all of
  these crops: they are a development set, not a held-out one.
Actions: the trajectory prior alone (``v2c predict`` without ``--action``: ``action_source`` prior / label_prior,
the prior times the workspace's label base rates) right on the labelled clips of the sample (bench_loop's seeds;
target >= 0.6), and on the real clips whose label has a primitive, from their human-drawn object boxes.

    python benchmarks/bench_names.py                       # every crop, seeds 0,7,3,11,19
    python benchmarks/bench_names.py --seeds 0 --workspace /tmp/ws   # keep the sample workspaces
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402
from real_crops import boxes_file, opencv_doc_crops, photo_crops, real_dir, something_else_crops  # noqa: E402

from v2c_data.schema import PRIMITIVES  # noqa: E402

REAL_LABELLED = {"57082": "drop", "80962": "push"}  # the real clips whose label's template has a primitive


def name_figures(report: Report, crops, smoke: bool) -> None:
    from v2c_data.models.imagenet import available
    from v2c_data.pipeline.vlm import ImageNetNamer

    if not available() or not crops:
        report.add("imagenet_crops", 0, unit="crops", note="EfficientNet-Lite0 not installed or no crops: skipped")
        return
    namer = ImageNetNamer()
    mass, _, _ = namer.name_scores([c.rgb for c in crops])
    known = set(namer.names)
    proposals = namer.propose([np.ascontiguousarray(c.rgb[..., ::-1]) for c in crops])
    truth = np.array([c.truth for c in crops], object)
    name = np.array([p.name for p in proposals], object)
    score = np.array([p.score for p in proposals], float)
    proposed = name != None  # noqa: E711 - elementwise
    right = proposed & (name == truth)
    has_class = np.array([t in known for t in truth])
    top5 = np.array([t in [namer.names[k] for k in np.argsort(-m)[:5]] for t, m in zip(truth, mass, strict=True)])
    groups = sorted({c.group for c in crops})
    note = f"{len(crops)} crops ({', '.join(f'{g} {sum(c.group == g for c in crops)}' for g in groups)})"
    report.add("proposed_right_share", right.sum() / max(1, proposed.sum()), unit="", target=">= 0.6",
               note=f"{right.sum()} of {proposed.sum()} proposals; {note}")  # fmt: skip
    wrong = proposed & ~right
    if right.any() and wrong.any():
        report.add("mean_score_right_vs_wrong", score[right].mean(), unit="", baseline=score[wrong].mean(),
                   baseline_name="wrong proposals", target="right > wrong")  # fmt: skip
    report.add("unknown_share_without_class", (~proposed & ~has_class).sum() / max(1, (~has_class).sum()), unit="",
               target=">= 0.5", note=f"{(~has_class).sum()} crops of a category without an ImageNet class")
    report.add("top5_right_share", top5[has_class].mean() if has_class.any() else 0.0, unit="",
               note="crops whose category has a class: the right name among the five best")  # fmt: skip
    se = np.array([c.group == "something_else" for c in crops])
    if se.any():
        report.add("something_else_proposed_right_share", (right & se).sum() / max(1, (proposed & se).sum()), unit="",
                   note=f"SSv2's small crops alone: {(right & se).sum()} of {(proposed & se).sum()} proposals, "
                        f"{se.sum()} crops")  # fmt: skip
    for clip in ("cup.mp4", "box.mp4"):
        mine = np.array([c.key.startswith(f"opencv-doc:{clip}:") for c in crops])
        if mine.any():
            said = [str(n) for n in name[mine] if n is not None]
            best = max(set(said), key=said.count) if said else "unknown"
            report.add(f"opencv_doc_{clip.split('.')[0]}_right_share", float((right & mine).sum() / mine.sum()),
                       unit="", note=f"most said: {best}; drawn boxes (today's crops, no detector class)")


def prior_on_sample(seed: int, smoke: bool, workspace: Path | None) -> tuple[int, int]:
    """(right, labelled clips) of the prior's top action on the sample built with ``seed``."""
    from bench_loop import build_workspace

    from v2c_data.pipeline.runs import load_predictions

    root = workspace or Path(tempfile.mkdtemp(prefix=f"bench-names-{seed}-"))
    try:
        ws = build_workspace(root, seed, smoke)
        primitive = dict(zip(*ws.load_clips().select(["clip_id", "primitive"]).to_pydict().values(), strict=True))
        right = labelled = 0
        for row in load_predictions(ws, "default").to_pylist():
            if not primitive.get(row["clip_id"]):
                continue
            labelled += 1
            if row["action_source"] in ("prior", "label_prior"):
                right += row["action_topk"][0]["action"] == primitive[row["clip_id"]]
        return right, labelled
    finally:
        if workspace is None:
            shutil.rmtree(root, ignore_errors=True)


def prior_on_real(real: Path) -> tuple[int, int, list[str]]:
    """The prior's top action on the real clips with a primitive, from their human boxes (object, target)."""
    import json

    from v2c_data.action.head import trajectory_prior

    path = boxes_file(real)
    if path is None:
        return 0, 0, []
    annotations = json.loads(path.read_text(encoding="utf-8"))
    right, said = 0, []
    for clip_id, primitive in REAL_LABELLED.items():
        frames = annotations.get(clip_id) or []
        slots = (frames[0]["gt_placeholders"] if frames else [])[:2]
        tracks = []
        for track_id, category in enumerate(slots, start=1):
            found = [(int(f["name"].split("/")[1][:4]) - 1, lab["box2d"]) for f in frames for lab in f["labels"]
                     if lab["category"] == category]  # fmt: skip
            tracks.append({"track_id": track_id, "kind": "object", "frame_index": [i for i, _ in found],
                           "xyxy": [[b["x1"], b["y1"], b["x2"], b["y2"]] for _, b in found]})  # fmt: skip
        if not tracks or not tracks[0]["frame_index"]:
            continue
        row = {"object_selection": {"track_id": 1}, "target_selection": {"track_id": 2} if len(tracks) > 1 else None,
               "tracks": tracks, "height": 240, "num_frames": max(tracks[0]["frame_index"]) + 1}  # fmt: skip
        top = PRIMITIVES[int(np.argmax(trajectory_prior(row)))]
        right += top == primitive
        said.append(f"{clip_id} {primitive}: {top}")
    return right, len(said), said


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--seeds", default="0,7,3,11,19", help="sample seeds for the prior (bench_loop's)")
    parser.add_argument("--per-object", type=int, default=3, help="Something-Else crops per object placeholder")
    parser.add_argument("--workspace", type=Path, help="keep the sample workspaces here (one folder per seed)")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.smoke:
        seeds, args.per_object = seeds[:1], 1
    report = Report("names", args)
    real = real_dir()
    crops = photo_crops() + opencv_doc_crops(Path(tempfile.mkdtemp(prefix="bench-names-clips-")))
    if real is not None:
        crops = something_else_crops(real, args.per_object) + crops
    if args.smoke:
        crops = crops[:: max(1, len(crops) // 8)]
    name_figures(report, crops, args.smoke)
    right = labelled = 0
    for seed in seeds:
        r, n = prior_on_sample(seed, args.smoke, args.workspace / f"seed-{seed}" if args.workspace else None)
        report.add(f"seed{seed}_prior_action_right_share", r / max(1, n), unit="", target=">= 0.6",
                   note=f"{r} of {n} labelled clips")  # fmt: skip
        right, labelled = right + r, labelled + n
    report.add("prior_action_right_share_pooled", right / max(1, labelled), unit="", target=">= 0.6",
               note=f"{right} of {labelled} labelled clips, seeds {args.seeds if not args.smoke else seeds[0]}")
    if real is not None:
        r, n, said = prior_on_real(real)
        report.add("real_prior_action_right", r, unit="clips", baseline=n, baseline_name="labelled real clips",
                   note="; ".join(said))  # fmt: skip
    report.finish()


if __name__ == "__main__":
    main()
