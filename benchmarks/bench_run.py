"""Executor throughput: predict's per-clip work (decode, keyframes, motion detection, tracking, selection, crops)
on the local pool and on Ray Data, 1 and 2 workers each, in the same run, on the generated sample's videos.

Targets (issue 12): Ray on one machine within 1.2x of local (clips/s ratio >= 0.83) for runs over 1,000 clips;
per-worker efficiency (speed-up / workers) >= 0.8 from 1 to 2 workers. Also measured: Ray's fixed start cost
(``ray.init`` and the first dataset, whose workers import the pipeline) and the write stage of ``v2c predict``.
From these per-stage costs the script prints a scaling table on paper for the 220,847 SSv2 clips; the model
stages (namer, TSM) are not measured here (no GPU, no real weights): their per-GPU costs are the
``--namer-s`` / ``--tsm-s`` assumptions, shown as such.

    .venv/bin/python benchmarks/bench_run.py [--clips 1000] [--repeats 3] [--smoke] [--json PATH]

Issue 22 made the per-clip work ~6x cheaper (~21-25 ms a clip), so fixed per-task costs (process and Ray
scheduling, pickling results, the driver's share of the 2 cores) weigh more in the efficiency than before.

Every run uses a per-clip timeout (predict's default), so local 1 is one worker process, like local 2. The items
are the ones ``v2c predict`` maps (:func:`v2c_data.pipeline.predict.work_items`): a worker that keeps a core busy
decodes on one thread (every Ray task, each of 2 local workers); ``--jobs 1`` alone on the machine lets FFmpeg
use its threads, i.e. more than one core. So the per-worker baseline of the efficiencies and of Ray 1 is local 1
on one decoder thread (the same per-clip work as a Ray task); local 1 as ``--jobs 1`` runs it is shown too.
Besides clips/s, each run's CPU seconds per clip of the whole process tree (workers, guarded children, Ray's
raylet, GCS and helper actors, the driver; read from ``/proc``) are given: on a shared machine the honest
comparison of old and new code. With ``--repeats N`` the runs are interleaved N times; the figures are the
medians, the notes give the range (the run-to-run spread of the efficiencies).
"""

from __future__ import annotations

import itertools
import json
import os
import statistics
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

from _common import Report, make_parser

from v2c_data.pipeline.predict import PredictSettings, _tasks, analyse_clip, predict, work_items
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


def clip_tasks(ws: Workspace, count: int) -> list:
    """``count`` ClipTasks cycling over the sample's clips (each with its own crop folder)."""
    base = [task for task, _ in _tasks(ws, ws.load_clips(), set(), "bench")]
    tasks = []
    for number, task in zip(range(count), itertools.cycle(base), strict=False):
        tasks.append(type(task)(task.clip_id, task.video_path, task.media_dir, f"{task.crop_prefix}-{number}"))
    return tasks


class TreeCPU:
    """CPU seconds (user + system) of this process's tree: a thread reads ``/proc`` every ``interval`` s (every
    descendant, so forkserver workers, guarded children and Ray's processes count, each at its last reading);
    :meth:`total` reads once more and adds this process's own CPU, the reading thread's left out."""

    def __init__(self, interval: float = 0.25):
        self.interval, self.seen, self.lock = interval, {}, threading.Lock()
        self.reader_cpu, self.tick = 0.0, os.sysconf("SC_CLK_TCK")
        self.available = Path("/proc/self/stat").exists()
        if self.available:
            threading.Thread(target=self._run, daemon=True, name="tree-cpu").start()

    def _run(self) -> None:
        while True:
            self.read()
            self.reader_cpu = time.thread_time()
            time.sleep(self.interval)

    def read(self) -> None:
        parents, cpu = {}, {}
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                with open(f"/proc/{entry.name}/stat", "rb") as fh:
                    fields = fh.read().rsplit(b")", 1)[1].split()
            except OSError:
                continue
            pid = int(entry.name)
            parents[pid] = int(fields[1])
            cpu[pid] = ((int(fields[11]) + int(fields[12])) / self.tick, fields[19])  # utime + stime, start time
        me, tree = os.getpid(), set()
        for pid in parents:
            chain, node = [], pid
            while node in parents and node not in tree and node != me and node > 1:
                chain.append(node)
                node = parents[node]
            if node == me or node in tree:
                tree.update(chain)
        with self.lock:
            for pid in tree:
                seconds, start = cpu[pid]
                self.seen[pid, start] = seconds

    def total(self) -> float:
        """CPU seconds of the tree so far (a process that ended counts with its last reading)."""
        if not self.available:
            return time.process_time()
        self.read()
        with self.lock:
            children = sum(self.seen.values())
        return children + time.process_time() - self.reader_cpu


def throughput(tasks: list, executor: Executor, tree: TreeCPU) -> tuple[float, float, RunStats]:
    """Clips per second of one mapping, its CPU seconds per clip (the process tree), and its stats. The tree is
    read again at the last result, while the workers are still alive (a local worker's CPU ends with it)."""
    settings = PredictSettings()
    items = work_items(tasks, settings, executor)
    stats = RunStats()
    cpu_before, done = tree.total(), 0
    started = time.perf_counter()
    for _ in map_items(analyse_clip, items, executor, timeout_s=settings.timeout_s, stage="analyse", stats=stats):
        done += 1
        if done == len(items):
            cpu_after = tree.total()
    wall = time.perf_counter() - started
    assert done == len(items), (done, len(items))
    return len(items) / wall, (cpu_after - cpu_before) / len(items), stats


RUNS = (("local 1 worker, one decoder thread", "local", 1, False), ("local 1 worker (--jobs 1)", "local", 1, True),
        ("local 2 workers", "local", 2, False), ("ray 1 worker", "ray", 1, False), ("ray 2 workers", "ray", 2, False))
# (measure, executor, jobs, FFmpeg's threads where predict lets a lone worker have them)


def _range(values: list[float]) -> str:
    return f"{min(values):.3g}-{max(values):.3g} over {len(values)} runs" if len(values) > 1 else "one run"


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=1000, help="clips per measured run (the targets are for 1,000)")
    parser.add_argument("--namer-s", type=float, default=0.25, help="assumed VLM naming seconds per clip per GPU")
    parser.add_argument("--tsm-s", type=float, default=0.02, help="assumed TSM seconds per clip per GPU")
    parser.add_argument("--repeats", type=int, default=1, help="interleaved repeats of the runs (medians, ranges)")
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.repeats = 2, 1
    report = Report("run", args)
    tree = TreeCPU()
    with tempfile.TemporaryDirectory(prefix="bench-run-", dir="/tmp") as tmp:
        ws = sample_workspace(Path(tmp) / "ws", args.smoke)
        tasks = clip_tasks(ws, args.clips)
        started = time.perf_counter()
        resources = connect_ray()
        init_s = time.perf_counter() - started
        started = time.perf_counter()
        throughput(tasks[:2], Executor("ray", 2), tree)  # the first dataset: Ray workers start, import the pipeline
        first_s = time.perf_counter() - started
        if not args.smoke:
            throughput(tasks[:2], Executor("local", 2), tree)  # the same warm-up for the local pool (page cache)
        rates, cpus, stats = {}, {}, {}
        for _ in range(args.repeats):
            for measure, kind, jobs, threads in RUNS:
                run_tasks = tasks if threads else [replace(t, decode_threads=False) for t in tasks]
                rate, cpu, stats[measure] = throughput(run_tasks, Executor(kind, jobs), tree)
                rates.setdefault(measure, []).append(rate)
                cpus.setdefault(measure, []).append(cpu)
        ids = sorted(ws.load_clips()["clip_id"].to_pylist())[: min(args.clips, 32)]
        predicted = predict(ws.root, PredictSettings(run="bench", jobs=2, flush_every=8), clip_ids=ids, progress=False)
        stored = json.loads(ws.predictions_dir.joinpath("bench.json").read_text(encoding="utf-8"))
    write_per_clip = stored["stage_seconds"]["write"] / max(predicted["clips"], 1)
    names = [measure for measure, *_ in RUNS]
    median = {m: statistics.median(rates[m]) for m in names}
    per_run = {m: rates[m] for m in names}  # the i-th value of each is the i-th interleaved repeat

    def ratios(top: str, bottom: str, halve: bool = False) -> list[float]:
        return [a / b / (2 if halve else 1) for a, b in zip(per_run[top], per_run[bottom], strict=True)]

    one, jobs1, local2, ray1, ray2 = names
    target = ">= 0.83x (>1k clips)"
    report.add(one, median[one], "clips/s", note=f"{args.clips} clips; the per-worker baseline")
    report.add(jobs1, median[jobs1], "clips/s", baseline=median[one], baseline_name="one decoder thread",
               note="FFmpeg's threads: more than one core")  # fmt: skip
    report.add(local2, median[local2], "clips/s", baseline=median[one], baseline_name="local 1")
    for measure, base in ((ray1, one), (ray2, local2)):
        values = ratios(measure, base)
        report.add(measure, median[measure], "clips/s", baseline=median[base], baseline_name=base.split(",")[0],
                   target=target, note=f"ratio {_range(values)}")  # fmt: skip
    report.add(f"{ray1} / {jobs1}", statistics.median(ratios(ray1, jobs1)), "", note=_range(ratios(ray1, jobs1)))
    for label, top, bottom in (("local", local2, one), ("ray", ray2, ray1)):
        values = ratios(top, bottom, halve=True)
        report.add(f"{label} efficiency 1->2", statistics.median(values), "", target=">= 0.8", note=_range(values))
    for measure in names:
        report.add(f"CPU per clip, process tree: {measure}", statistics.median(cpus[measure]) * 1000, "ms",
                   baseline=statistics.median(cpus[one]) * 1000, baseline_name="local 1",
                   note=_range([c * 1000 for c in cpus[measure]]))  # fmt: skip
    report.add("ray.init", init_s, "s", note=f"cluster {resources}")
    report.add("ray first dataset (2 clips)", first_s, "s", note="workers start, import the pipeline")
    analyse_s = stats[one].stages["analyse"]["seconds"] / args.clips  # busy seconds of one clip, 1 worker
    report.add("analyse per clip (1 core)", analyse_s, "s")
    report.add("write per clip (driver)", write_per_clip, "s")
    ray_efficiency = statistics.median(ratios(ray2, ray1, halve=True))
    efficiency = min(ray_efficiency, 1.0)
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
