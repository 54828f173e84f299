"""Review UI speed through its public HTTP API (/v2c/api), 150,000 clips and 50,000 decisions.

Targets (issue 3): open the next clip < 300 ms, save a decision < 50 ms at the 99th percentile, export < 5 s.

The app runs in this process (``launch(block=False)``); the client is one kept-alive HTTP connection,
the path the page's own JS takes. Each call is measured from request to parsed answer; every answer must
be a 200, or the script stops with a non-zero exit (so a renamed handler breaks it at once). Baseline, in the
same run through the same connection: ``GET /v2c/api/ping``, a no-op. Calls are interleaved in turn,
so a noisy machine hits all alike.

    python benchmarks/bench_review.py [--clips 150000] [--decisions 50000] [--calls 200] [--smoke] [--json PATH]
"""

from __future__ import annotations

import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402

from v2c_data import schema  # noqa: E402
from v2c_data.review.store import ReviewStore  # noqa: E402
from v2c_data.testing import free_port
from v2c_data.workspace import Workspace, write_parquet_atomic  # noqa: E402

OBJECTS = ["apple", "cup", "bottle", "spoon", "box", "banana", "carrot", "plate"]



def make_video(path: Path, frames: int = 24) -> None:
    """A small browser-playable VP9 WebM (what every benchmark clip shows)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libvpx-vp9", rate=12)
        stream.width, stream.height, stream.pix_fmt = 160, 120, "yuv420p"
        for i in range(frames):
            image = np.full((120, 160, 3), (i * 10) % 255, dtype=np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def make_workspace(root: Path, num_clips: int, num_decisions: int, seed: int = 0) -> Workspace:
    """A workspace of ``num_clips`` labelled clips sharing one video, one prediction run, ``num_decisions``."""
    rng = np.random.default_rng(seed)
    ws = Workspace.create(root)
    video = ws.media_dir / "bench.webm"
    make_video(video)
    ids = np.array([f"ssv2:{i}" for i in range(1, num_clips + 1)])
    primitive = np.array(schema.PRIMITIVES)[rng.integers(0, 10, num_clips)]
    obj = np.array(OBJECTS)[rng.integers(0, len(OBJECTS), num_clips)]
    command = np.char.add(np.char.add(primitive, " "), obj)
    split = np.array(["train", "test", "test_novel"])[rng.integers(0, 3, num_clips)]
    columns = {name: pa.nulls(num_clips, schema.CLIPS.field(name).type) for name in schema.CLIPS.names}
    columns |= {"clip_id": pa.array(ids), "source": pa.array(["ssv2"] * num_clips),
                "source_split": pa.array(["train"] * num_clips), "primitive": pa.array(primitive),
                "object": pa.array(obj), "command": pa.array(command), "split": pa.array(split),
                "object_set": pa.array(["standard"] * num_clips), "label": pa.array(command),
                "video_path": pa.array([str(video)] * num_clips), "fps": pa.array([12.0] * num_clips)}  # fmt: skip
    ws.write_clips(pa.table(columns, schema=schema.CLIPS))
    score = rng.random(num_clips)
    predicted = np.where(rng.random(num_clips) < 0.1, np.char.add("touch ", obj), command)
    topk = [[{"action": a, "score": float(s)}] for a, s in zip(primitive, score, strict=True)]
    pred = {name: pa.nulls(num_clips, schema.PREDICTIONS.field(name).type) for name in schema.PREDICTIONS.names}
    pred |= {"clip_id": pa.array(ids), "run": pa.array(["bench"] * num_clips), "status": pa.array(["ok"] * num_clips),
             "action": pa.array(primitive), "action_score": pa.array(score), "object": pa.array(obj),
             "action_source": pa.array(["model"] * num_clips),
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


class Api:
    """The page's path: JSON over one kept-alive HTTP connection; any answer but a 200 stops the benchmark."""

    def __init__(self, url: str):
        import httpx

        self.http = httpx.Client(base_url=url.rstrip("/") + "/v2c/api", timeout=60)

    def call(self, path: str, body: dict | None = None) -> tuple[float, dict]:
        start = time.perf_counter()
        response = self.http.get(path) if body is None else self.http.post(path, json=body)
        answer = response.json() if response.headers.get("content-type", "").startswith("application/json") else {}
        elapsed = 1000 * (time.perf_counter() - start)
        if response.status_code != 200:
            raise SystemExit(f"{path}: HTTP {response.status_code}: {str(answer.get('error', response.text))[:300]}")
        return elapsed, answer


def percentiles(values: list[float]) -> tuple[float, float]:
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=150_000)
    parser.add_argument("--decisions", type=int, default=50_000)
    parser.add_argument("--calls", type=int, default=200, help="calls per measured endpoint")
    parser.add_argument("--exports", type=int, default=3)
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.decisions, args.calls, args.exports = 300, 50, 5, 1
    report = Report("review", args)
    from v2c_data.review.app import launch  # Gradio: imported after the arguments, so --help is quick
    with tempfile.TemporaryDirectory(prefix="v2c-bench-review-") as tmp:
        ws = make_workspace(Path(tmp) / "ws", args.clips, args.decisions)
        started = time.perf_counter()
        demo, app = launch(ws.root, port=free_port(), block=False)
        start_s = time.perf_counter() - started
        try:
            api = Api(f"http://127.0.0.1:{demo.server_port}")
            times: dict[str, list[float]] = {"ping": [], "next": [], "decide": [], "queue": []}
            _, first = api.call("/view", {"clip_id": None, "step": 0, "reviewer": "bench"})
            shown = first["view"]
            for _ in range(args.calls):
                times["ping"].append(api.call("/ping")[0])
                elapsed, answer = api.call("/view", {"clip_id": shown["clip"], "step": 1, "reviewer": "bench"})
                times["next"].append(elapsed)
                shown = answer["view"]
                fields = {k: shown["fields"][k] for k in ("action", "object", "preposition", "target")}
                elapsed, answer = api.call("/decide", {"kind": "accept", "clip_id": shown["clip"],
                                                       "base_revision": shown["revision"], "reviewer": "bench",
                                                       "decision_id": str(uuid.uuid4()), **fields})  # fmt: skip
                times["decide"].append(elapsed)
                shown = answer["view"]
                times["queue"].append(api.call("/queue", {"page": 1})[0])
            export_s = []
            for i in range(args.exports):
                started = time.perf_counter()
                api.call("/export", {"reviewer": "bench", "name": f"bench-{i}"})
                export_s.append(time.perf_counter() - started)
            started = time.perf_counter()
            pq.read_table(ws.clips_path)
            read_s = time.perf_counter() - started
        finally:
            demo.close()
            app.close()
    ping50, ping99 = percentiles(times["ping"])
    for name, measure, target in (("next", "open next clip (/view step 1)", "< 300 ms"),
                                  ("decide", "save + next clip (/decide)", "p99 < 50 ms"),
                                  ("queue", "queue page (/queue, 25 rows)", None)):  # fmt: skip
        p50, p99 = percentiles(times[name])
        report.add(f"{measure} p50", p50, "ms", baseline=ping50, baseline_name="/ping p50")
        report.add(f"{measure} p99", p99, "ms", baseline=ping99, baseline_name="/ping p99", target=target)
    report.add("no-op /ping p50", ping50, "ms")
    report.add("export (/export), best", min(export_s), "s", baseline=read_s, baseline_name="read clips.parquet",
               target="< 5 s")  # fmt: skip
    report.add("app start (clips, predictions, statuses)", start_s, "s")
    report.finish()


if __name__ == "__main__":
    main()
