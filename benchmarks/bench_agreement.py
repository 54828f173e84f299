"""`v2c agreement` and `v2c export diff` on 150,000 clips and 50,000 decisions, against reading the inputs once.

Target (issue 14): each at most 2x the same-run baseline of reading the journal (``ReviewStore.to_table``,
every row) and the two exports (``load_export`` of every split, checksums verified) once:

* ``write_agreement`` (journal, clips and the prediction run read, kappa with 1,000 bootstrap samples per
  reviewer pair, statistics, JSON, Markdown, CSV and PNG written); also reported against the journal read
  alone, a stricter baseline;
* ``diff_exports`` (journal and both exports read, comparison, the decision lookup) plus writing its JSON
  and Parquet.

The workspace: 150,000 labelled clips, one prediction run, 45,000 first decisions by four reviewers and
5,000 second reviews (10% disagreeing), export ``a`` after 40,000 decisions and ``b`` after all of them.
Each measure is the median of ``--repeats`` runs after one warm-up (the warm-up pays the one-time imports:
scikit-learn ~1.3 s, matplotlib).

    .venv/bin/python benchmarks/bench_agreement.py [--clips 150000] [--decisions 50000] [--repeats 5]
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402

from v2c_data import schema  # noqa: E402
from v2c_data.export import export_workspace, load_export  # noqa: E402
from v2c_data.export_diff import diff_exports  # noqa: E402
from v2c_data.review.agreement import read_journal, write_agreement  # noqa: E402
from v2c_data.review.store import ReviewStore  # noqa: E402
from v2c_data.workspace import Workspace, write_parquet_atomic  # noqa: E402

OBJECTS = ["apple", "cup", "bottle", "spoon", "box", "plate", "knife", "egg"]
REVIEWERS = ["ana", "ben", "cara", "dev"]


def make_workspace(root: Path, num_clips: int, num_decisions: int, seed: int = 0) -> Workspace:
    """Clips, a prediction run, first and second decisions, and the exports ``a`` and ``b``."""
    rng = np.random.default_rng(seed)
    ws = Workspace.create(root, name="bench")
    ids = np.array([f"ssv2:{i:07d}" for i in range(num_clips)])
    primitive = np.array(schema.PRIMITIVES)[rng.integers(0, 10, num_clips)]
    obj = np.array(OBJECTS)[rng.integers(0, len(OBJECTS), num_clips)]
    command = np.char.add(np.char.add(primitive, " "), obj)
    split = np.array(["train", "test"])[rng.integers(0, 2, num_clips)]
    columns = {name: pa.nulls(num_clips, schema.CLIPS.field(name).type) for name in schema.CLIPS.names}
    columns |= {"clip_id": pa.array(ids), "source": pa.array(["ssv2"] * num_clips),
                "source_split": pa.array(np.where(split == "train", "train", "validation")),
                "primitive": pa.array(primitive), "object": pa.array(obj), "command": pa.array(command),
                "split": pa.array(split), "object_set": pa.array(["standard"] * num_clips),
                "video_path": pa.array(np.char.add(ids, ".webm"))}  # fmt: skip
    ws.write_clips(pa.table(columns, schema=schema.CLIPS))
    pred = {name: pa.nulls(num_clips, schema.PREDICTIONS.field(name).type) for name in schema.PREDICTIONS.names}
    pred |= {"clip_id": pa.array(ids), "run": pa.array(["bench"] * num_clips), "status": pa.array(["ok"] * num_clips),
             "action": pa.array(primitive), "object": pa.array(obj), "command": pa.array(command)}  # fmt: skip
    write_parquet_atomic(ws.predictions_dir / "bench.parquet", pa.table(pred, schema=schema.PREDICTIONS),
                         schema.PREDICTIONS)  # fmt: skip
    seconds = num_decisions // 10
    firsts = rng.choice(num_clips, num_decisions - seconds, replace=False)
    first_reviewer = rng.integers(0, len(REVIEWERS), len(firsts))
    decisions = []
    for i, r in zip(firsts, first_reviewer, strict=True):
        action = primitive[i] if rng.random() < 0.8 else schema.PRIMITIVES[rng.integers(0, 10)]
        decisions.append({"clip_id": ids[i], "reviewer": REVIEWERS[r], "status": "corrected", "action": action,
                          "object": obj[i]})  # fmt: skip
    for k in rng.choice(len(firsts), seconds, replace=False):
        first = decisions[k]
        other = REVIEWERS[(REVIEWERS.index(first["reviewer"]) + 1 + rng.integers(0, 3)) % len(REVIEWERS)]
        action = first["action"] if rng.random() < 0.9 else schema.PRIMITIVES[rng.integers(0, 10)]
        # saved on the first decision's revision (rows are numbered from 1 in order): no stale-view conflict
        decisions.append({**first, "reviewer": other, "action": action, "base_revision": int(k) + 1})
    cut = len(decisions) * 4 // 5
    with ReviewStore.open(ws) as store:
        for name, part in (("a", decisions[:cut]), ("b", decisions[cut:])):
            for start in range(0, len(part), 5000):
                store.record_many(part[start : start + 5000])
            export_workspace(ws, name)
    return ws


def _median_times(fns: dict, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """Median wall and CPU seconds of each function, run in turn (interleaved, so a noisy machine
    hits all alike). CPU time (this process, all threads) moves less than wall time on a loaded machine."""
    for fn in fns.values():
        fn()  # warm-up: imports, page cache
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            fn()
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
    return ({n: statistics.median(v) for n, v in wall.items()}, {n: statistics.median(v) for n, v in cpu.items()})


def _read_exports(ws: Workspace) -> None:
    for name in ("a", "b"):
        for split in schema.EXPORT_SPLITS:
            load_export(ws.exports_dir / name, split)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=150_000)
    parser.add_argument("--decisions", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.decisions, args.repeats = 2_000, 600, 1
    report = Report("agreement", args)
    with tempfile.TemporaryDirectory(prefix="bench-agreement-") as tmp:
        start = time.perf_counter()
        ws = make_workspace(Path(tmp) / "ws", args.clips, args.decisions)
        print(f"workspace: {args.clips} clips, {args.decisions} decisions, exports a, b "
              f"({time.perf_counter() - start:.1f} s to build)")  # fmt: skip
        out = Path(tmp) / "out"
        median, cpu = _median_times({
            "journal": lambda: read_journal(ws),
            "journal+exports": lambda: (read_journal(ws), _read_exports(ws)),
            "agreement": lambda: write_agreement(ws, out),
            "diff": lambda: diff_exports("a", "b", ws).write(out),
        }, args.repeats)  # fmt: skip
        result = write_agreement(ws, out).result
        diff = diff_exports("a", "b", ws)
    note = f"{result.double_reviewed} double-reviewed clips, kappa {result.overall.kappa or 0:.3f}"
    for kind, times in (("", median), (" (CPU time)", cpu)):
        journal_s, inputs_s, agreement_s, diff_s = (times[k] for k in ("journal", "journal+exports", "agreement",
                                                                       "diff"))  # fmt: skip
        report.add(f"v2c agreement{kind}", agreement_s, unit="s", baseline=inputs_s,
                   baseline_name="read the journal and both exports", target="<= 2x", note=note)  # fmt: skip
        report.add(f"v2c agreement{kind}, stricter", agreement_s, unit="s", baseline=journal_s,
                   baseline_name="read the journal alone", note="it also reads clips and the prediction run")
        report.add(f"v2c export diff{kind}", diff_s, unit="s", baseline=inputs_s,
                   baseline_name="read the journal and both exports", target="<= 2x", note=f"{diff.totals}")
    report.finish()


if __name__ == "__main__":
    main()
