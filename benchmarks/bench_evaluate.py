"""Speed of ``v2c evaluate`` against calling the pycocoevalcap scorers directly on the same strings.

12,480 generated (reference, hypothesis) command pairs, the size of the paper's SSv2 test set. Baselines,
timed in this script on this machine (wall time, and CPU time with the JVMs', which a busy machine
disturbs less):

- direct: PTBTokenizer on references and hypotheses, then Bleu(4), Meteor() (its JVM start included),
  Rouge(), Cider() once over all pairs, as ``COCOEvalCap.evaluate`` does. This is the target: <= 1.5x.
- direct per set: the same for the standard set, the novel set and all pairs (what our report holds).

Ours: ``CommandScorer.score`` over the three sets (JVM start included), and ``evaluate()`` end to end
from Parquet files to report.md/json/csv. The scores are checked equal to the direct ones.

Run: ``.venv/bin/python benchmarks/bench_evaluate.py [--pairs 12480] [--repeat 1]``
"""

from __future__ import annotations

import random
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
from _common import Report, make_parser

from v2c_data.commands import render_command
from v2c_data.evaluate import CommandScorer, evaluate, java_path
from v2c_data.objects import object_set_of, vocabulary
from v2c_data.schema import PRIMITIVES, TRANSFER_PRIMITIVES


def generate(num_pairs: int, seed: int = 0) -> pd.DataFrame:
    """Ground truth and predictions of ``num_pairs`` clips; about 60% of predicted commands are right."""
    rng = random.Random(seed)
    names = vocabulary().names

    def command() -> tuple[str, str]:
        action, obj = rng.choice(PRIMITIVES), rng.choice(names)
        if action in TRANSFER_PRIMITIVES and rng.random() < 0.6:
            return render_command(action, obj, rng.choice(["into", "onto", "next to"]), rng.choice(names)), obj
        return render_command(action, obj), obj

    rows = []
    for i in range(num_pairs):
        ref, obj = command()
        hyp = ref if rng.random() < 0.6 else command()[0]
        rows.append({"clip_id": f"ssv2:{i}", "command": ref, "object_set": object_set_of(obj), "predicted": hyp})
    return pd.DataFrame(rows)


def direct(refs: list[str], hyps: list[str], sets: dict[str, np.ndarray], meteor=None) -> dict[str, dict[str, float]]:
    """pycocoevalcap called directly on each set, one Meteor for all (its own, else the running ``meteor``)."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.meteor.meteor import Meteor
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    meteor = Meteor() if meteor is None else meteor
    results = {}
    for name, rows in sets.items():
        tokenizer = PTBTokenizer()
        gts = tokenizer.tokenize({i: [{"caption": refs[i]}] for i in rows})
        res = tokenizer.tokenize({i: [{"caption": hyps[i]}] for i in rows})
        bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
        scores = dict(zip(("bleu1", "bleu2", "bleu3", "bleu4"), bleu, strict=True))
        scores["rouge_l"] = Rouge().compute_score(gts, res)[0]
        scores["meteor"] = meteor.compute_score(gts, res)[0]
        scores["cider"] = Cider().compute_score(gts, res)[0]
        results[name] = scores
    return results


def cpu_seconds() -> float:
    """User + system CPU time of this process and its reaped children (the JVMs)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed(fn) -> tuple[float, float, object]:
    """Wall seconds, CPU seconds (JVMs included) and the result of ``fn()``."""
    wall, cpu = time.perf_counter(), cpu_seconds()
    result = fn()
    return time.perf_counter() - wall, cpu_seconds() - cpu, result


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--pairs", type=int, default=12_480, help="generated (reference, hypothesis) pairs")
    parser.add_argument("--repeat", type=int, default=1, help="repeats of all four runs; the best counts")
    args = parser.parse_args()
    if args.smoke:
        args.pairs, args.repeat = 40, 1
    report = Report("evaluate", args)
    if java_path() is None:
        raise SystemExit("needs Java (METEOR and the PTB tokenizer): install a JRE")
    frame = generate(args.pairs)
    refs, hyps = frame["command"].tolist(), frame["predicted"].tolist()
    values = frame["object_set"].to_numpy()
    sets = {"standard": np.flatnonzero(values == "standard"), "novel": np.flatnonzero(values == "novel"),
            "overall": np.arange(len(frame))}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        gt_path, pred_path = Path(tmp) / "gt.parquet", Path(tmp) / "run.parquet"
        frame[["clip_id", "command", "object_set"]].to_parquet(gt_path)
        frame[["clip_id", "predicted"]].rename(columns={"predicted": "command"}).to_parquet(pred_path)
        if not args.smoke:  # warm the jars into the page cache, untimed
            direct(refs[:5], hyps[:5], {"overall": np.arange(5)})
        best: dict[str, tuple[float, float]] = {}
        for _ in range(args.repeat):
            runs = {
                "direct (overall only)": lambda: direct(refs, hyps, {"overall": sets["overall"]}),
                "direct per set (3 sets)": lambda: direct(refs, hyps, sets),
                "ours: CommandScorer.score (3 sets)": lambda: _ours(refs, hyps, sets),
                "ours: evaluate() files -> report": lambda: evaluate([pred_path], gt_path, out=Path(tmp) / "out"),
            }
            if args.smoke:  # each run starts METEOR's JVM (~10 CPU-s): smoke runs the fewest that check ours, and the
                runs = _smoke_runs(runs, refs, hyps, sets)  # direct run scores on the JVM of ours (2 starts, not 3)
            results = {}
            for name, fn in runs.items():
                wall, cpu, results[name] = timed(fn)
                best[name] = min(best.get(name, (float("inf"), 0.0)), (wall, cpu))
        ours = results["ours: CommandScorer.score (3 sets)"]
        reference = results.get("direct per set (3 sets)") or results["direct (overall only)"]
        for name in reference:
            for metric, value in reference[name].items():
                if ours[name][metric] != value:
                    raise SystemExit(f"{name} {metric}: ours {ours[name][metric]} != direct {value}")
    print(f"{args.pairs:,} pairs, best of {args.repeat} by wall time; scores equal to direct pycocoevalcap calls")
    base_name = "direct (overall only)"
    base_wall, base_cpu = best.pop(base_name)
    for name, (wall, cpu) in best.items():
        target = "<= 1.5x" if name.startswith("ours") else None
        report.add(f"{name}, wall", wall, "s", baseline=base_wall, baseline_name=base_name, target=target)
        report.add(f"{name}, CPU incl. JVMs", cpu, "s", baseline=base_cpu, baseline_name=base_name, target=target)
    report.finish()


def _ours(refs: list[str], hyps: list[str], sets: dict[str, np.ndarray]) -> dict:
    with CommandScorer() as scorer:
        return scorer.score(refs, hyps, sets)


def _smoke_runs(runs: dict, refs: list[str], hyps: list[str], sets: dict[str, np.ndarray]) -> dict:
    """The smoke run's runs, in order: ours (its scorer, METEOR's JVM with it, kept open), then the direct overall
    run on that JVM (pycocoevalcap's own ``Meteor`` object, the scorer's; then the scorer stops), then
    evaluate() (a JVM of its own). No "direct per set"."""
    scorer: list[CommandScorer] = []

    def ours() -> dict:
        scorer.append(CommandScorer())
        return scorer[0].score(refs, hyps, sets)

    def direct_on_ours() -> dict:
        with scorer[0]:
            return direct(refs, hyps, {"overall": sets["overall"]}, meteor=scorer[0]._jar._meteor)

    return {"ours: CommandScorer.score (3 sets)": ours, "direct (overall only)": direct_on_ours,
            "ours: evaluate() files -> report": runs["ours: evaluate() files -> report"]}  # fmt: skip


if __name__ == "__main__":
    main()
