"""The closed loop on the sample: a simulated reviewer replays the labels in queue order, the loop retrains every K.

It builds the bundled sample (``v2c sample`` with ``--seed``, ``v2c ssv2 build``, ``v2c predict``: the base run with
the crops), then for each order (``uncertainty``, the loop's; ``id``, the baseline) starts a fresh journal and
replays: take the first unreviewed clip of the review queue (:class:`ReviewQueue`, the order the page uses) that
has a label, record the label's fields (accepted when the proposal shown was the label's command, else corrected),
and every K decisions run ``v2c learn`` (:func:`v2c_data.learn.learn`), which re-ranks the queue. After each
training it scores the proposals on the labelled clips **not yet reviewed**: action, object and whole-command
accuracy, the mean confidence of right and wrong proposals, and how many of the wrong proposals the first 20% of
the remaining queue holds in uncertainty order against id order.

Figures (targets of issue 20 at half of the labelled clips reviewed, uncertainty order):
  action_accuracy_at_half, object_accuracy_at_half (>= 0.6 each; chance 0.1), command_accuracy_at_half;
  confidence_right_vs_wrong (mean confidence of right vs wrong proposals, a clip without a command scoring 0 as in
  the queue; ratio > 1: mistakes scored lower), confidence_right_vs_wrong_proposed (the same over the proposals
  that have a command); errors_in_first_20pct (uncertainty vs id order,
  >= 1.5x; both on the uncertainty replay's remaining clips, summed over the retrains; also as a share of the errors the
  first 20% could hold, and against id order on its own replay); corrections_per_100_clips (uncertainty order vs
  id order); learn_seconds (a retrain, CPU).
``--png`` draws the accuracy curves against the number of clips reviewed (the figure of docs/guides/loop.md).

    python benchmarks/bench_loop.py --png benchmarks/figures/loop.png      # the sample, seed 0, K = 5
    python benchmarks/bench_loop.py --seed 7                               # a held-out simulation
"""

from __future__ import annotations

import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402

from v2c_data.learn import LearnSettings, learn  # noqa: E402
from v2c_data.pipeline.predict import PredictSettings, predict  # noqa: E402
from v2c_data.pipeline.runs import RunPaths, load_predictions  # noqa: E402
from v2c_data.review.queue import QueueFilter, ReviewQueue  # noqa: E402
from v2c_data.review.store import ReviewStore  # noqa: E402
from v2c_data.sample import write_sample  # noqa: E402
from v2c_data.ssv2 import build_ssv2  # noqa: E402
from v2c_data.workspace import Workspace  # noqa: E402

FIRST_SHARE = 0.2  # "the first 20% of the queue"


def build_workspace(root: Path, seed: int, smoke: bool) -> Workspace:
    """The sample, built and pre-annotated in ``root``; a ``--workspace`` that has its base run is reused as it is."""
    if (root / "workspace.json").is_file() and (root / "predictions" / "default.parquet").is_file():
        return Workspace.open(root)
    sizes = {"num_train": 6, "num_validation": 3, "num_test": 0} if smoke else {}
    paths = write_sample(root, seed=seed, **sizes)
    build_ssv2(workspace=root, labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos)  # fmt: skip
    predict(root, PredictSettings(run="default", jobs=2), progress=False)
    return Workspace.open(root)


def _score(clips: dict[str, dict], pending: list[str], predictions: dict[str, dict]) -> dict:
    """Accuracy of the proposals on the ``pending`` labelled clips, their confidence, the errors the first 20%
    of the remaining queue holds by confidence (uncertainty) and by clip id."""
    if not pending:
        return {}
    right_action, right_object, right_command, confidence = [], [], [], []
    for clip_id in pending:
        clip, pred = clips[clip_id], predictions.get(clip_id) or {}
        right_action.append(pred.get("action") == clip["primitive"])
        right_object.append(pred.get("object") == clip["object"])
        right_command.append(pred.get("command") == clip["command"])
        score = pred.get("action_score")
        for role in ("object", "target"):
            name_score = (pred.get(f"{role}_selection") or {}).get("score")
            if score is not None and name_score is not None and not math.isnan(name_score):
                score *= name_score
        confidence.append(0.0 if score is None or pred.get("command") is None else float(score))  # as the queue
    wrong = ~np.asarray(right_command)
    confidence = np.asarray(confidence)
    proposed = np.asarray([(predictions.get(c) or {}).get("command") is not None for c in pending])
    first = max(1, math.ceil(FIRST_SHARE * len(pending)))
    by_uncertainty = np.argsort(confidence, kind="stable")[:first]
    by_id = np.argsort(np.asarray(pending), kind="stable")[:first]
    return {
        "action": float(np.mean(right_action)),
        "object": float(np.mean(right_object)),
        "command": float(np.mean(right_command)),
        "confidence_right": float(confidence[~wrong].mean()) if (~wrong).any() else None,
        "confidence_wrong": float(confidence[wrong].mean()) if wrong.any() else None,  # no command: 0
        # the same over the proposals that have a command (the ones a reviewer could accept)
        "confidence_right_proposed": float(confidence[~wrong & proposed].mean()) if (~wrong & proposed).any() else None,
        "confidence_wrong_proposed": float(confidence[wrong & proposed].mean()) if (wrong & proposed).any() else None,
        "without_command": int((~proposed).sum()),
        "errors_first_uncertainty": int(wrong[by_uncertainty].sum()),
        "errors_first_id": int(wrong[by_id].sum()),
        "errors_first_possible": int(min(first, wrong.sum())),  # the most the first 20% can hold
    }


def replay(ws: Workspace, order: str, every: int, seed: int) -> dict:
    """One simulated review of every labelled clip in ``order``; retrain every ``every`` decisions."""
    for path in (ws.review_db_path, *ws.root.glob("review.sqlite-*")):
        path.unlink(missing_ok=True)
    learned = RunPaths.of(ws, "learned")
    for path in (learned.table, learned.settings):
        path.unlink(missing_ok=True)
    clips = {c["clip_id"]: c for c in ws.load_clips().to_pylist() if c.get("command") and c.get("split") != "excluded"}
    half = len(clips) // 2
    points, corrections, learn_seconds = [], 0, []
    reviewed: list[str] = []
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        predictions = {r["clip_id"]: r for r in queue.predictions.to_pylist()} if queue.run_path else {}
        pending_filter = QueueFilter(status="unreviewed", order=order)
        while len(reviewed) < len(clips):
            clip_id = next(c for c in queue.ids(pending_filter) if c in clips)
            clip = clips[clip_id]
            shown = (predictions.get(clip_id) or {}).get("command")
            status = "accepted" if shown == clip["command"] else "corrected"
            corrections += status == "corrected"
            store.record(clip_id, "simulated", status, action=clip["primitive"], object=clip["object"],
                         preposition=clip["preposition"], target=clip["target"], confirm_new=True)  # fmt: skip
            reviewed.append(clip_id)
            n = len(reviewed)
            if n >= 2 and (n % every == 0 or n == half) and n < len(clips):
                started = time.perf_counter()
                learn(ws, LearnSettings(seed=seed))
                learn_seconds.append(time.perf_counter() - started)
                queue = ReviewQueue(ws, store)  # re-ranked by the new model
                predictions = {r["clip_id"]: r for r in load_predictions(ws, "learned").to_pylist()}
                pending = sorted(set(clips) - set(reviewed))
                points.append({"reviewed": n, **_score(clips, pending, predictions)})
    return {"order": order, "clips": len(clips), "half": half, "points": points, "corrections": corrections,
            "learn_seconds": learn_seconds}  # fmt: skip


def draw(results: dict[str, dict], path: Path, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
    colours = {"action": "tab:blue", "object": "tab:orange", "command": "tab:green"}
    for order, style in (("uncertainty", "-"), ("id", "--")):
        points = results[order]["points"]
        x = [p["reviewed"] for p in points]
        for part, colour in colours.items():
            ax.plot(x, [p[part] for p in points], style, color=colour, marker="o" if style == "-" else None,
                    markersize=3, label=f"{part} ({order} order)")  # fmt: skip
    half = results["uncertainty"]["half"]
    ax.axvline(half, color="grey", lw=0.8, ls=":")
    ax.axhline(0.6, color="grey", lw=0.8, ls=":")
    ax.text(half, 0.02, " half reviewed", color="grey", fontsize=8)
    ax.set_xlabel("labelled clips reviewed (simulated reviewer, retrain every K)")
    ax.set_ylabel("accuracy on clips not yet reviewed")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"v2c learn on the sample (seed {seed}): proposals get better as reviews come in", fontsize=10)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def at_half(result: dict) -> dict:
    return next((p for p in result["points"] if p["reviewed"] == result["half"]), result["points"][-1])


def run_seed(seed: int, every: int, smoke: bool, workspace: Path | None) -> dict[str, dict]:
    """Both replays (uncertainty order, id order) on the sample built with ``seed``."""
    root = workspace or Path(tempfile.mkdtemp(prefix=f"bench-loop-{seed}-"))
    try:
        ws = build_workspace(root, seed, smoke)
        return {order: replay(ws, order, every, seed) for order in ("uncertainty", "id")}
    finally:
        if workspace is None:
            shutil.rmtree(root, ignore_errors=True)


def _summed(result: dict, key: str) -> int:
    return sum(p[key] for p in result["points"] if "action" in p)


def seed_figures(results: dict[str, dict]) -> dict:
    """The figures of one seed: at half reviewed, and summed over every retrain."""
    loop, base = results["uncertainty"], results["id"]
    half, half_id = at_half(loop), at_half(base)
    return {
        "clips": loop["clips"], "half": loop["half"],
        "action": half["action"], "action_id": half_id["action"],
        "object": half["object"], "object_id": half_id["object"],
        "command": half["command"], "command_id": half_id["command"],
        "confidence_right": half.get("confidence_right"), "confidence_wrong": half.get("confidence_wrong"),
        "confidence_right_proposed": half.get("confidence_right_proposed"),
        "confidence_wrong_proposed": half.get("confidence_wrong_proposed"), "without_command": half["without_command"],
        "half_first_uncertainty": half["errors_first_uncertainty"], "half_first_id": half["errors_first_id"],
        "half_first_possible": half["errors_first_possible"],
        "summed_first_uncertainty": _summed(loop, "errors_first_uncertainty"),
        "summed_first_id": _summed(loop, "errors_first_id"),
        "summed_first_possible": _summed(loop, "errors_first_possible"),
        "own_first_id": _summed(base, "errors_first_id"),
        "corrections": 100 * loop["corrections"] / loop["clips"],
        "corrections_id": 100 * base["corrections"] / base["clips"],
        "learn_seconds": loop["learn_seconds"] + base["learn_seconds"],
    }  # fmt: skip


def report_one(report: Report, f: dict) -> None:
    """One seed: every figure (the issue's targets at half of the labelled clips reviewed first)."""
    report.add("action_accuracy_at_half", f["action"], unit="", baseline=f["action_id"], baseline_name="id order",
               target=">= 0.6", note=f"{f['half']} of {f['clips']} reviewed")  # fmt: skip
    report.add("object_accuracy_at_half", f["object"], unit="", baseline=f["object_id"], baseline_name="id order",
               target=">= 0.6")  # fmt: skip
    report.add("command_accuracy_at_half", f["command"], unit="", baseline=f["command_id"], baseline_name="id order")
    if f["confidence_right"] is not None and f["confidence_wrong"] is not None:
        report.add("confidence_right_vs_wrong", f["confidence_right"], unit="", baseline=f["confidence_wrong"],
                   baseline_name="wrong proposals", target="ratio > 1")  # fmt: skip
    if f["confidence_right_proposed"] is not None and f["confidence_wrong_proposed"] is not None:
        report.add("confidence_right_vs_wrong_proposed", f["confidence_right_proposed"], unit="",
                   baseline=f["confidence_wrong_proposed"], baseline_name="wrong proposals with a command",
                   target="ratio > 1", note=f"{f['without_command']} clips without a command left out")  # fmt: skip
    report.add("errors_in_first_20pct_at_half", f["half_first_uncertainty"], unit="errors",
               baseline=f["half_first_id"], baseline_name="id order", target=">= 1.5x (the issue's target)",
               note=f"of at most {f['half_first_possible']}")  # fmt: skip
    report.add("errors_in_first_20pct", f["summed_first_uncertainty"], unit="errors", baseline=f["summed_first_id"],
               baseline_name="id order", note="summed over every retrain")  # fmt: skip
    possible = max(f["summed_first_possible"], 1)
    report.add("errors_in_first_20pct_share_of_possible", f["summed_first_uncertainty"] / possible, unit="",
               baseline=f["summed_first_id"] / possible, baseline_name="id order",
               note=f"of the {f['summed_first_possible']} errors the first 20% could hold, summed over the retrains")
    report.add("errors_in_first_20pct_own_replays", f["summed_first_uncertainty"], unit="errors",
               baseline=f["own_first_id"], baseline_name="id order on its own replay",
               note="each order's queue after its own reviews")  # fmt: skip
    report.add("corrections_per_100_clips", f["corrections"], unit="", baseline=f["corrections_id"],
               baseline_name="id order")  # fmt: skip


def report_pooled(report: Report, figures: dict[int, dict]) -> None:
    """Several seeds: each seed's figures at half, then the errors pooled over the seeds (the verdict)."""
    for seed, f in figures.items():
        report.add(f"seed{seed}_action_accuracy_at_half", f["action"], unit="", baseline=f["action_id"],
                   baseline_name="id order", target=">= 0.6", note=f"{f['half']} of {f['clips']} reviewed")
        report.add(f"seed{seed}_object_accuracy_at_half", f["object"], unit="", baseline=f["object_id"],
                   baseline_name="id order", target=">= 0.6")  # fmt: skip
        report.add(f"seed{seed}_command_accuracy_at_half", f["command"], unit="", baseline=f["command_id"],
                   baseline_name="id order")  # fmt: skip
        if f["confidence_right"] is not None and f["confidence_wrong"] is not None:
            report.add(f"seed{seed}_confidence_right_vs_wrong", f["confidence_right"], unit="",
                       baseline=f["confidence_wrong"], baseline_name="wrong proposals", target="ratio > 1")
        report.add(f"seed{seed}_errors_in_first_20pct_at_half", f["half_first_uncertainty"], unit="errors",
                   baseline=f["half_first_id"], baseline_name="id order", note=f"of at most {f['half_first_possible']}")
        report.add(f"seed{seed}_errors_in_first_20pct_summed", f["summed_first_uncertainty"], unit="errors",
                   baseline=f["summed_first_id"], baseline_name="id order", note="summed over every retrain")
    values = list(figures.values())
    seeds = ",".join(str(s) for s in figures)
    report.add("errors_in_first_20pct_at_half_pooled", sum(f["half_first_uncertainty"] for f in values),
               unit="errors", baseline=sum(f["half_first_id"] for f in values), baseline_name="id order",
               target=">= 1.5x (the issue's target)",
               note=f"seeds {seeds}; of at most {sum(f['half_first_possible'] for f in values)}")  # fmt: skip
    report.add("errors_in_first_20pct_summed_pooled", sum(f["summed_first_uncertainty"] for f in values),
               unit="errors", baseline=sum(f["summed_first_id"] for f in values), baseline_name="id order",
               note=f"seeds {seeds}, summed over every retrain; of at most "
                    f"{sum(f['summed_first_possible'] for f in values)}")  # fmt: skip
    report.add("action_accuracy_at_half_lowest", min(f["action"] for f in values), unit="",
               baseline=min(f["action_id"] for f in values), baseline_name="id order", target=">= 0.6",
               note="the lowest seed")  # fmt: skip
    report.add("object_accuracy_at_half_lowest", min(f["object"] for f in values), unit="",
               baseline=min(f["object_id"] for f in values), baseline_name="id order", target=">= 0.6",
               note="the lowest seed")  # fmt: skip
    ratios = [f["confidence_right"] / f["confidence_wrong"] for f in values
              if f["confidence_right"] is not None and f["confidence_wrong"]]  # fmt: skip
    if ratios:
        report.add("confidence_right_over_wrong_lowest", min(ratios), unit="", target="> 1",
                   note="the lowest seed's ratio of mean confidences")  # fmt: skip
    report.add("corrections_per_100_clips_mean", float(np.mean([f["corrections"] for f in values])), unit="",
               baseline=float(np.mean([f["corrections_id"] for f in values])), baseline_name="id order")


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--seed", type=int, default=0, help="sample and learning seed (another seed: a held-out run)")
    parser.add_argument("--seeds", help="several seeds, comma-separated (e.g. 0,7,3,11,19): each seed's figures "
                        "and the errors pooled over them")  # fmt: skip
    parser.add_argument("--every", type=int, default=5, help="retrain every K decisions")
    parser.add_argument("--workspace", type=Path, help="keep the workspace here (default: a temporary folder; with "
                        "--seeds, one folder per seed under it)")  # fmt: skip
    parser.add_argument("--png", type=Path, help="write the accuracy curves here (the first seed)")
    parser.add_argument("--points", type=Path, help="write every retrain's scores (both orders) here as JSON")
    args = parser.parse_args()
    if args.smoke:
        args.every = 2
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else [args.seed]
    report = Report("loop", args)
    runs: dict[int, dict] = {}
    for seed in seeds:
        workspace = args.workspace if len(seeds) == 1 or args.workspace is None else args.workspace / f"seed-{seed}"
        runs[seed] = run_seed(seed, args.every, args.smoke, workspace)
        print(f"seed {seed}: done", flush=True)
    figures = {seed: seed_figures(results) for seed, results in runs.items()}
    if len(seeds) == 1:
        report_one(report, figures[seeds[0]])
    else:
        report_pooled(report, figures)
    seconds = [s for f in figures.values() for s in f["learn_seconds"]]
    report.add("learn_seconds", float(np.median(seconds)), unit="s", baseline=float(np.max(seconds)),
               baseline_name="slowest (the first: embeds every clip)", target="< 300 s on CPU")  # fmt: skip
    if args.points:
        import json

        payload = runs[seeds[0]] if len(seeds) == 1 else {str(seed): results for seed, results in runs.items()}
        args.points.write_text(json.dumps(payload, indent=1) + "\n", encoding="utf-8")
    if args.png:
        draw(runs[seeds[0]], args.png, seeds[0])
        print(f"curve written to {args.png}")
    report.finish()


if __name__ == "__main__":
    main()
