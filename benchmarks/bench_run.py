"""Executor throughput: predict's per-clip work (decode, keyframes, motion detection, tracking, selection, crops)
on the local pool and on Ray Data, 1 and 2 workers each, in the same run, on the generated sample's videos.

Targets (issue 12): Ray on one machine within 1.2x of local (clips/s ratio >= 0.83) for runs over 1,000 clips;
per-worker efficiency (speed-up / workers) >= 0.8 from 1 to 2 workers. Also measured: Ray's fixed start cost
(``ray.init`` and the first dataset, whose workers import the pipeline) and the write stage of ``v2c predict``.
From these per-stage costs the script prints a scaling table on paper for the 220,847 SSv2 clips; the model
stages (namer, TSM) are not measured here (no GPU, no real weights): their per-GPU costs are the
``--namer-s`` / ``--tsm-s`` assumptions, shown as such.

    .venv/bin/python benchmarks/bench_run.py [--clips 1000] [--smoke] [--json PATH]

Issue 22 made the per-clip work ~5x cheaper (the motion detector), so fixed per-task costs (process and Ray
scheduling, pickling results) weigh more in the efficiency than before.

Every run uses a per-clip timeout (predict's default), so local 1 is one worker process, like local 2.
"""

from __future__ import annotations

import itertools
import json
import tempfile
import time
from pathlib import Path

from _common import Report, make_parser

from v2c_data.pipeline.predict import PredictSettings, _tasks, analyse_clip, predict
from v2c_data.run import Executor, RunStats, connect_ray, map_items
from v2c_data.sample import write_sample
from v2c_data.ssv2 import build_ssv2
from v2c_data.workspace import Workspace

SSV2_CLIPS = 220_847
CORES = (2, 16, 64, 256)


def sample_workspace(root: Path, smoke: bool) -> Workspace:
    """The sample workspace (77 clips; 6 for a smoke run)."""
    paths = write_sample(root, num_train=3, num_validation=2, num_test=1) if smoke else write_sample(root)
    build_ssv2(labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos, workspace=root)  # fmt: skip
    return Workspace.open(root)


def clip_tasks(ws: Workspace, count: int) -> list[tuple]:
    """``count`` analyse_clip tasks cycling over the sample's clips (each with its own crop folder)."""
    settings = PredictSettings()
    base = [task for task, _ in _tasks(ws, ws.load_clips(), set(), "bench")]
    tasks = []
    for number, task in zip(range(count), itertools.cycle(base), strict=False):
        copy = type(task)(task.clip_id, task.video_path, task.media_dir, f"{task.crop_prefix}-{number}")
        tasks.append((copy, settings))
    return tasks


def throughput(tasks: list[tuple], executor: Executor) -> tuple[float, RunStats]:
    """Clips per second of one mapping, and its stats."""
    stats = RunStats()
    started = time.perf_counter()
    done = sum(1 for _ in map_items(analyse_clip, tasks, executor, timeout_s=300, stage="analyse", stats=stats))
    assert done == len(tasks), (done, len(tasks))
    return len(tasks) / (time.perf_counter() - started), stats


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=1000, help="clips per measured run (the targets are for 1,000)")
    parser.add_argument("--namer-s", type=float, default=0.25, help="assumed VLM naming seconds per clip per GPU")
    parser.add_argument("--tsm-s", type=float, default=0.02, help="assumed TSM seconds per clip per GPU")
    args = parser.parse_args()
    if args.smoke:
        args.clips = 2
    report = Report("run", args)
    with tempfile.TemporaryDirectory(prefix="bench-run-", dir="/tmp") as tmp:
        ws = sample_workspace(Path(tmp) / "ws", args.smoke)
        tasks = clip_tasks(ws, args.clips)
        started = time.perf_counter()
        resources = connect_ray()
        init_s = time.perf_counter() - started
        started = time.perf_counter()
        throughput(tasks[:2], Executor("ray", 2))  # the first dataset: Ray workers start and import the pipeline
        first_s = time.perf_counter() - started
        if not args.smoke:
            throughput(tasks[:2], Executor("local", 2))  # the same warm-up for the local pool (page cache)
        rates, stats = {}, {}
        for kind, jobs in (("local", 1), ("local", 2), ("ray", 1), ("ray", 2)):
            rates[kind, jobs], stats[kind, jobs] = throughput(tasks, Executor(kind, jobs))
        ids = sorted(ws.load_clips()["clip_id"].to_pylist())[: min(args.clips, 32)]
        predicted = predict(ws.root, PredictSettings(run="bench", jobs=2, flush_every=8), clip_ids=ids, progress=False)
        stored = json.loads(ws.predictions_dir.joinpath("bench.json").read_text(encoding="utf-8"))
    write_per_clip = stored["stage_seconds"]["write"] / max(predicted["clips"], 1)
    local1, local2, ray1, ray2 = (rates[k] for k in (("local", 1), ("local", 2), ("ray", 1), ("ray", 2)))
    report.add("local 1 worker", local1, "clips/s", note=f"{args.clips} clips")
    report.add("local 2 workers", local2, "clips/s", baseline=local1, baseline_name="local 1")
    target = ">= 0.83x (>1k clips)"
    report.add("ray 1 worker", ray1, "clips/s", baseline=local1, baseline_name="local 1", target=target)
    report.add("ray 2 workers", ray2, "clips/s", baseline=local2, baseline_name="local 2", target=target)
    report.add("local efficiency 1->2", local2 / local1 / 2, "", target=">= 0.8")
    report.add("ray efficiency 1->2", ray2 / ray1 / 2, "", target=">= 0.8")
    report.add("ray.init", init_s, "s", note=f"cluster {resources}")
    report.add("ray first dataset (2 clips)", first_s, "s", note="workers start, import the pipeline")
    analyse_s = stats["local", 1].stages["analyse"]["seconds"] / args.clips  # busy seconds of one clip, 1 worker
    report.add("analyse per clip (1 core)", analyse_s, "s")
    report.add("write per clip (driver)", write_per_clip, "s")
    efficiency = min(ray2 / ray1 / 2, 1.0)
    for cores in CORES:
        hours = SSV2_CLIPS * analyse_s / (cores * efficiency) / 3600
        report.add(f"220,847 clips: CPU stages on {cores} cores", hours, "h",
                   note=f"at the measured 2-worker efficiency {efficiency:.2f}")  # fmt: skip
    for gpus in (1, 8):
        hours = SSV2_CLIPS * (args.namer_s + args.tsm_s) / gpus / 3600
        report.add(f"220,847 clips: model stages on {gpus} GPU(s)", hours, "h",
                   note=f"assumed {args.namer_s} s namer + {args.tsm_s} s TSM per clip per GPU (not measured)")
    report.add("220,847 clips: driver writes", SSV2_CLIPS * write_per_clip / 3600, "h", note="one process")
    report.finish()


if __name__ == "__main__":
    main()
