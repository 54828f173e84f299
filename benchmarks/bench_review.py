"""Review UI speed with 150,000 clips and 50,000 decisions, measured against a running app.

Targets (issue 3): open the next clip < 300 ms, save a decision < 50 ms at the 99th percentile, export < 5 s.

Each call is measured three ways, interleaved round by round so that a noisy machine hits all alike:

* ``gradio_client``: what the issue asks for. It always joins Gradio's queue and polls for the answer
  every 50 ms (gradio_client 2.x), so its round trip has a floor of about 50 ms whatever the app does.
* ``http``: one POST to ``/gradio_api/run/NAME`` on a kept-alive connection: the path the browser takes
  for the app's per-clip events, which skip the queue (``queue=False``).
* ``server``: the app's handler alone (timed inside the server process), and for saves the store's
  fsync'd commit that the app reports in its "Saved" message.

Baseline, in the same run through the same clients: ``/ping``, a no-op endpoint. Ratios are to it.

    .venv/bin/python benchmarks/bench_review.py [--clips 150000] [--decisions 50000] [--calls 200]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa

from v2c_data import schema
from v2c_data.review.app import ReviewApp, launch
from v2c_data.review.store import ReviewStore
from v2c_data.workspace import Workspace, write_parquet_atomic

OBJECTS = ["apple", "cup", "bottle", "spoon", "box", "banana", "carrot", "plate"]
ANY = ["any", "any", "any", "any", False, "uncertainty"]
TIMED_HANDLERS = ("ping", "next_clip", "accept", "queue_page", "export")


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


def instrument(times: dict[str, list[float]]) -> None:
    """Time ReviewApp's handlers inside the server (ms, appended to ``times[name]``); call before launch."""
    for name in TIMED_HANDLERS:
        raw = ReviewApp.__dict__[name]
        is_static = isinstance(raw, staticmethod)
        original = raw.__func__ if is_static else raw

        def timed(*args, _fn=original, _name=name, **kwargs):
            start = time.perf_counter()
            try:
                return _fn(*args, **kwargs)
            finally:
                times[_name].append(1000 * (time.perf_counter() - start))

        timed = functools.wraps(original)(timed)
        setattr(ReviewApp, name, staticmethod(timed) if is_static else timed)


class Direct:
    """The browser's path for events that skip the queue: POST /gradio_api/run/NAME, connection kept alive."""

    def __init__(self, url: str):
        import httpx

        self.http = httpx.Client(base_url=url, timeout=60)

    def predict(self, *data, api_name: str) -> tuple:
        response = self.http.post(f"/gradio_api/run{api_name}", json={"data": list(data), "session_hash": "bench"})
        body = response.json()
        if response.status_code != 200:
            raise RuntimeError(f"{api_name}: HTTP {response.status_code}: {body}")
        return tuple(body["data"]) if len(body["data"]) > 1 else body["data"][0]


def stats(ms: list[float]) -> tuple[float, float]:
    return statistics.median(ms), float(np.percentile(ms, 99))


def row(name: str, ms: list[float], base: list[float] | None = None, target: str = "") -> str:
    p50, p99 = stats(ms)
    ratio = ""
    if base:
        b50, b99 = stats(base)
        ratio = f"x{p50 / b50:5.2f} / x{p99 / b99:5.2f} of ping, +{p50 - b50:6.1f} ms p50"
    return f"{name:<34} n={len(ms):<4} p50 {p50:8.1f}  p99 {p99:8.1f}  max {max(ms):8.1f} ms  {ratio}  {target}"


def load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} CPUs"


def run_client(url: str, calls: int, exports: int, out: Path) -> None:
    """The measurement plan, run in its own process (so the clients do not share the server's GIL).

    Writes every call in order as ``[how, what, handler, ms, commit_ms]`` to ``out`` (JSON).
    """
    from gradio_client import Client

    clients = {"gradio_client": Client(url, verbose=False, analytics_enabled=False), "http": Direct(url)}
    # Each client walks its own unreviewed queue (train / test clips), so they never decide the same clip.
    queues = {"gradio_client": ["train", "any", "any", "unreviewed", False, "uncertainty"],
              "http": ["test", "any", "any", "unreviewed", False, "uncertainty"]}  # fmt: skip
    log: list[list] = []

    def call(how: str, what: str, handler: str | None, *data, api_name: str):
        start = time.perf_counter()
        result = clients[how].predict(*data, api_name=api_name)
        log.append([how, what, handler, 1000 * (time.perf_counter() - start), None])
        return result

    views = {how: call(how, "first", None, *queues[how], api_name="/first") for how in clients}
    for how in clients:
        for _ in range(5):
            call(how, "warm-up", "ping", api_name="/ping")
    for _ in range(calls):  # interleaved: both clients and the baseline see the same load
        for how, f in queues.items():
            call(how, "ping", "ping", api_name="/ping")
            view = views[how] = call(how, "next", "next_clip", views[how][0], *f, api_name="/next")
            message, _ = call(how, "accept", "accept", view[0], view[1], view[4], view[5], view[6], view[7], "",
                              "bench", api_name="/accept")  # fmt: skip
            log[-1][4] = float(re.search(r"committed in ([\d.]+) ms", message).group(1))
    for page in range(1, 51):
        for how in clients:
            call(how, "queue page", "queue_page", page, *ANY, api_name="/queue")
    for i in range(exports):
        call("gradio_client", "export", "export", f"bench{i}", api_name="/export")
    out.write_text(json.dumps(log))


def report(log: list[list], server: dict[str, list[float]]) -> None:
    """Print the figures: per client with ratios to its /ping, then the server's handler times."""
    ms: dict[str, list[float]] = defaultdict(list)
    seen: dict[str, int] = defaultdict(int)
    for how, what, handler, took, commit in log:
        ms[f"{how} {what}"].append(took)
        if handler is not None:  # calls are sequential: the n-th call of a handler is its n-th timing
            ms[f"server {what} ({how})"].append(server[handler][seen[handler]])
            seen[handler] += 1
        if commit is not None:
            ms[f"commit ({how})"].append(commit)
    for how in ("gradio_client", "http"):
        base = ms[f"{how} ping"]
        print(f"-- through {how} (baseline: /ping through {how}, same run)")
        print(row(f"{how} /ping (no-op)", base))
        print(row(f"{how} /next", ms[f"{how} next"], base, "target < 300 ms"))
        print(row(f"{how} /accept", ms[f"{how} accept"], base, "target p99 < 50 ms"))
        print(row(f"{how} /queue (15 rows)", ms[f"{how} queue page"], base))
        if ms.get(f"{how} export"):
            print(row(f"{how} /export", ms[f"{how} export"], base, "target < 5000 ms"))
    print("-- inside the server (the handler alone)")
    for what in ("ping", "next", "accept", "queue page", "export"):
        for how in ("gradio_client", "http"):
            if ms.get(f"server {what} ({how})"):
                print(row(f"{what} ({how} calls)", ms[f"server {what} ({how})"]))
    for how in ("gradio_client", "http"):
        print(row(f"store commit in /accept ({how})", ms[f"commit ({how})"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=150_000)
    parser.add_argument("--decisions", type=int, default=50_000)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--exports", type=int, default=3)
    parser.add_argument("--client", nargs=2, metavar=("URL", "OUT"), help=argparse.SUPPRESS)  # internal
    args = parser.parse_args()
    if args.client:
        run_client(args.client[0], args.calls, args.exports, Path(args.client[1]))
        return
    server: dict[str, list[float]] = defaultdict(list)
    instrument(server)
    print(load())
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
        out = Path(tmp) / "calls.json"
        try:
            subprocess.run([sys.executable, __file__, "--calls", str(args.calls), "--exports", str(args.exports),
                            "--client", f"http://127.0.0.1:{port}/", str(out)], check=True)  # fmt: skip
        finally:
            demo.close()
            app.close()
        log = json.loads(out.read_text())
    print(load())
    report(log, server)


if __name__ == "__main__":
    main()
