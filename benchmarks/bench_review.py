"""Review UI speed with 150,000 clips and 50,000 decisions, measured through gradio_client on a running app.

Targets (issue 3): open the next clip < 300 ms, save a decision < 50 ms at the 99th percentile, export < 5 s.
Baseline, in the same run: ``/compose`` (a pure function: the round trip gradio_client itself costs).
Saves also report the store's commit time that the app puts in its "Saved" message.

    .venv/bin/python benchmarks/bench_review.py [--clips 150000] [--decisions 50000] [--calls 200]
"""

from __future__ import annotations

import argparse
import re
import socket
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from v2c_data import schema
from v2c_data.review.app import launch
from v2c_data.review.store import ReviewStore
from v2c_data.workspace import Workspace, write_parquet_atomic

OBJECTS = ["apple", "cup", "bottle", "spoon", "box", "banana", "carrot", "plate"]
ANY = ["any", "any", "any", "any", False, "uncertainty"]


def make_workspace(root: Path, num_clips: int, num_decisions: int, seed: int = 0) -> Workspace:
    """A workspace of ``num_clips`` labelled clips, one prediction run and ``num_decisions`` decisions."""
    rng = np.random.default_rng(seed)
    ws = Workspace.create(root)
    ids = np.array([f"ssv2:{i}" for i in range(1, num_clips + 1)])
    primitive = np.array(schema.PRIMITIVES)[rng.integers(0, 10, num_clips)]
    obj = np.array(OBJECTS)[rng.integers(0, len(OBJECTS), num_clips)]
    command = np.char.add(np.char.add(primitive, " "), obj)
    split = np.array(["train", "test", "test_novel"])[rng.integers(0, 3, num_clips)]
    columns = {name: pa.nulls(num_clips, schema.CLIPS.field(name).type) for name in schema.CLIPS.names}
    columns |= {"clip_id": pa.array(ids), "source": pa.array(["ssv2"] * num_clips),
                "source_split": pa.array(["train"] * num_clips), "primitive": pa.array(primitive),
                "object": pa.array(obj), "command": pa.array(command), "split": pa.array(split),
                "object_set": pa.array(["standard"] * num_clips), "label": pa.array(command)}  # fmt: skip
    ws.write_clips(pa.table(columns, schema=schema.CLIPS))
    score = rng.random(num_clips)
    predicted = np.where(rng.random(num_clips) < 0.1, np.char.add("touch ", obj), command)
    topk = [[{"action": a, "score": float(s)}] for a, s in zip(primitive, score, strict=True)]
    pred = {name: pa.nulls(num_clips, schema.PREDICTIONS.field(name).type) for name in schema.PREDICTIONS.names}
    pred |= {"clip_id": pa.array(ids), "run": pa.array(["bench"] * num_clips), "status": pa.array(["ok"] * num_clips),
             "action": pa.array(primitive), "action_score": pa.array(score), "object": pa.array(obj),
             "command": pa.array(predicted), "action_topk": pa.array(topk, schema.ACTION_TOPK)}  # fmt: skip
    write_parquet_atomic(ws.predictions_dir / "bench.parquet", pa.table(pred, schema=schema.PREDICTIONS),
                         schema.PREDICTIONS)  # fmt: skip
    chosen = rng.choice(num_clips, num_decisions, replace=False)
    with ReviewStore(ws.review_db_path) as store:
        for start in range(0, num_decisions, 5000):
            store.record_many(
                {"clip_id": ids[i], "reviewer": f"r{i % 3}", "status": "accepted", "action": primitive[i],
                 "object": obj[i]} for i in chosen[start : start + 5000]
            )  # fmt: skip
    return ws


def timed(fn, *args, **kwargs) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return 1000 * (time.perf_counter() - start), out


def summary(name: str, ms: list[float], target: str = "") -> str:
    p50, p99 = statistics.median(ms), float(np.percentile(ms, 99))
    return f"{name:<28} n={len(ms):<4} p50 {p50:8.1f} ms  p99 {p99:8.1f} ms  max {max(ms):8.1f} ms  {target}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=150_000)
    parser.add_argument("--decisions", type=int, default=50_000)
    parser.add_argument("--calls", type=int, default=200)
    args = parser.parse_args()
    from gradio_client import Client

    with tempfile.TemporaryDirectory(prefix="v2c-bench-") as tmp:
        t0 = time.perf_counter()
        ws = make_workspace(Path(tmp) / "ws", args.clips, args.decisions)
        print(f"workspace: {args.clips:,} clips, {args.decisions:,} decisions ({time.perf_counter() - t0:.1f} s)")
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        t0 = time.perf_counter()
        demo, app = launch(ws.root, port=port, block=False)
        print(f"app start (load clips, predictions, statuses): {time.perf_counter() - t0:.1f} s")
        try:
            client = Client(f"http://127.0.0.1:{port}/", verbose=False)
            base = [timed(client.predict, "ssv2:1", "pick", "cup", None, "", api_name="/compose")[0]
                    for _ in range(args.calls)]  # fmt: skip
            view = client.predict("any", "any", "any", "unreviewed", False, "uncertainty", api_name="/first")
            nexts, saves, commits = [], [], []
            unreviewed = ["any", "any", "any", "unreviewed", False, "uncertainty"]
            for _ in range(args.calls):
                ms, view = timed(client.predict, view[0], *unreviewed, api_name="/next")
                nexts.append(ms)
            for _ in range(args.calls):
                ms, (message, _) = timed(client.predict, view[0], view[1], view[4], view[5], view[6], view[7], "",
                                         "bench", api_name="/accept")  # fmt: skip
                saves.append(ms)
                commits.append(float(re.search(r"committed in ([\d.]+) ms", message).group(1)))
                view = client.predict(view[0], *unreviewed, api_name="/next")
            pages = [timed(client.predict, p, *ANY, api_name="/queue")[0] for p in range(1, 51)]
            exports = [timed(client.predict, f"bench{i}", api_name="/export")[0] for i in range(3)]
        finally:
            demo.close()
            app.close()
    print(summary("baseline /compose", base))
    print(summary("open next clip /next", nexts, "target < 300 ms"))
    print(summary("save decision /accept", saves, "target p99 < 50 ms"))
    print(summary("  of which store commit", commits))
    print(summary("queue page /queue", pages))
    print(summary("export /export", exports, "target < 5000 ms"))
    b = statistics.median(base)
    ratios = {"next": nexts, "save": saves, "export": exports}
    print("ratios to baseline (p50): " + ", ".join(f"{k} {statistics.median(v) / b:.2f}x" for k, v in ratios.items()))


if __name__ == "__main__":
    main()
