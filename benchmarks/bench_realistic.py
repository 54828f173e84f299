"""Fresh ``v2c`` commands on realistic work, one or more source trees (or environments) side by side, interleaved.

Each run is a new ``v2c`` process, as a user starts it. Two figures per run, medians of ``--repeats``: its wall
time, and the CPU seconds (user + system) of its whole process tree, the forkserver and workers included (this
script is their subreaper on Linux, so the orphaned forkserver is reaped here and counted): on a shared machine
the wall time follows the load, the CPU seconds far less, so changes are judged on them. The work:

- ``predict-1000``: ``v2c predict WS`` on a workspace of 1,000 clips (the 77 generated sample videos cycled, as
  ``bench_run.py`` maps them), a new run name each time (nothing is skipped), default ``--jobs``;
- ``predict-real``: ``v2c predict WS`` on the 13 real SSv2 clips of ``../shared/real/something_else/videos``
  (or ``$V2C_REAL_DIR``), ingested first as self-recorded videos; default detector (its weights: ``make weights``,
  or ``$V2C_MODELS_DIR``); skipped without the folder;
- ``ingest-50``: ``v2c ingest DIR --workspace NEW`` of 50 phone-like files (3 s, 1920x1080 stored with a
  90-degree display matrix, 30 fps H.264 + AAC: ``bench_ingest.py``'s clips), into a fresh workspace each time;
- ``review``: ``v2c review WS`` from its start to the first clip's answer (``POST /v2c/api/view``), on the
  1,000-clip workspace with its predictions.

A variant is ``LABEL=TREE`` (``TREE``: a checkout whose ``v2c_data`` is imported, ``PYTHONPATH=TREE``), optionally
followed by ``;NAME=VALUE`` environment settings for its processes. Variants run in turn within each repeat
(ABAB...), so a load change on a shared machine hits them alike; each tree's bytecode is compiled first (as
``pip install`` does). Each figure's baseline is the first variant's; with one variant, a bare ``v2c --version``
of the same tree (a fresh command's start alone), measured in the same repeats. The load average is printed
beside the figures. Default: this checkout alone.

    .venv/bin/python benchmarks/bench_realistic.py [--variant before=/tmp/base --variant after=.] [--repeats 5]
        [--work predict-1000,predict-real,ingest-50,review] [--clips 1000] [--files 50] [--predict-args ARGS]
        [--smoke] [--json PATH]
"""

from __future__ import annotations

import compileall
import contextlib
import json
import os
import resource
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402
from bench_ingest import make_clip  # noqa: E402

from v2c_data import video  # noqa: E402
from v2c_data.ingest import ingest_recorded  # noqa: E402
from v2c_data.sample import write_sample  # noqa: E402
from v2c_data.ssv2 import build_ssv2  # noqa: E402
from v2c_data.testing import free_port  # noqa: E402
from v2c_data.workspace import Workspace  # noqa: E402

V2C = str(Path(sys.executable).with_name("v2c"))
CHECKOUT = Path(__file__).resolve().parents[1]
REAL_DIRS = [Path(os.environ["V2C_REAL_DIR"])] if "V2C_REAL_DIR" in os.environ else \
    [CHECKOUT.parent / "shared" / "real", CHECKOUT.parents[1] / "shared" / "real"]  # beside the checkout or a worktree
REAL = next((d for d in REAL_DIRS if d.is_dir()), REAL_DIRS[0]) / "something_else" / "videos"
WORK = ("predict-1000", "predict-real", "ingest-50", "review")
BARE = "v2c --version"


def parse_variant(text: str) -> tuple[str, Path, dict[str, str]]:
    """``LABEL=TREE[;NAME=VALUE...]`` -> (label, tree, environment)."""
    head, *settings = text.split(";")
    label, _, tree = head.partition("=")
    if not label or not tree:
        raise SystemExit(f"--variant {text!r}: expected LABEL=TREE[;NAME=VALUE...]")
    return label, Path(tree).resolve(), dict(s.split("=", 1) for s in settings if s)


def many_clips(root: Path, count: int, smoke: bool) -> Path:
    """A workspace of ``count`` clips: the generated sample's videos cycled, each copy its own clip id."""
    paths = write_sample(root, num_train=3, num_validation=2, num_test=1) if smoke else write_sample(root)
    build_ssv2(labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos, workspace=root)  # fmt: skip
    ws = Workspace.open(root)
    clips = ws.load_clips()
    clips = clips.filter(pa.array([v is not None for v in clips["video_path"].to_pylist()]))
    copies = [clips.slice(i % len(clips), 1) for i in range(count)]
    table = pa.concat_tables(copies)
    ids = [f"{cid}-{i}" if i >= len(clips) else cid for i, cid in enumerate(table["clip_id"].to_pylist())]
    ws.write_clips(table.set_column(table.schema.get_field_index("clip_id"), "clip_id", pa.array(ids, pa.string())))
    return root


def real_clips(root: Path) -> Path | None:
    """A workspace of the real clips, ingested as self-recorded videos (None when the folder is absent)."""
    if not REAL.is_dir():
        return None
    ingest_recorded(REAL, workspace=root, jobs=1, timeout_s=None, progress=False)  # in this process
    return root


def phone_files(folder: Path, count: int, smoke: bool) -> Path:
    """``count`` phone-like H.264 files (90-degree display matrix, AAC) in ``folder``."""
    frames, height, width = (12, 180, 320) if smoke else (90, 1080, 1920)
    for i in range(count):
        video.encode_video(folder / f"IMG_{i:04d}.MP4", make_clip(frames, height, width, i), 30, "libx264",
                           rotation=90, audio=True, options={"preset": "veryfast"})  # fmt: skip
    return folder


def become_subreaper() -> None:
    """Adopt the orphaned descendants of the commands (the forkserver outlives its caller for a moment), so that
    their CPU time reaches this process's ``RUSAGE_CHILDREN`` when they are reaped (Linux; elsewhere a no-op)."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER (linux/prctl.h)


def children() -> set[int]:
    """This process's children now (Linux ``/proc``; empty elsewhere)."""
    found = set()
    for task in Path("/proc/self/task").glob("*/children"):
        with contextlib.suppress(OSError):
            found.update(int(pid) for pid in task.read_text().split())
    return found


def reap(keep: set[int], timeout_s: float = 60.0) -> None:
    """Wait for every child but ``keep`` (the adopted forkserver and resource tracker end once their caller has)."""
    deadline = time.monotonic() + timeout_s
    while children() - keep and time.monotonic() < deadline:
        for pid in children() - keep:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, os.WNOHANG)
        time.sleep(0.01)


def children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def environment(tree: Path, settings: dict[str, str]) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(tree), **settings}


def run_command(args: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Wall seconds of ``v2c ARGS`` and CPU seconds of its process tree."""
    keep, cpu, started = children(), children_cpu(), time.perf_counter()
    done = subprocess.run([V2C, *args], check=True, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - started
    reap(keep)
    if "detector_error" in done.stdout:  # timing a detector that did not run would mean nothing
        raise SystemExit(f"v2c {' '.join(args)}: {done.stdout.strip()}\n(the weights: make weights, or "
                         f"V2C_MODELS_DIR=/path/to/.cache/models)")
    return wall, children_cpu() - cpu


def first_clip(workspace: Path, env: dict[str, str], timeout_s: float = 300.0) -> tuple[float, float]:
    """Seconds from starting ``v2c review`` to the first clip's answer from its API, and the CPU seconds of the
    process until it has stopped."""
    port = free_port()
    keep, cpu, started = children(), children_cpu(), time.perf_counter()
    process = subprocess.Popen([V2C, "review", str(workspace), "--port", str(port)], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    body = json.dumps({"clip_id": None, "step": 0, "reviewer": "bench"}).encode()
    try:
        while time.perf_counter() - started < timeout_s:
            if process.poll() is not None:
                raise SystemExit(f"v2c review {workspace} exited with {process.returncode}")
            request = urllib.request.Request(f"http://127.0.0.1:{port}/v2c/api/view", data=body,
                                             headers={"Content-Type": "application/json"})  # fmt: skip
            try:
                with urllib.request.urlopen(request, timeout=5) as answer:
                    if json.loads(answer.read())["view"]["clip"]:
                        wall = time.perf_counter() - started
                        break
            except OSError:
                time.sleep(0.05)
        else:
            raise SystemExit(f"v2c review {workspace}: no clip after {timeout_s:g} s")
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    reap(keep)
    return wall, children_cpu() - cpu


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--variant", action="append", default=[], help="LABEL=TREE[;NAME=VALUE...] (repeatable)")
    parser.add_argument("--work", default=",".join(WORK), help=f"comma-separated, of {', '.join(WORK)}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--clips", type=int, default=1000)
    parser.add_argument("--files", type=int, default=50)
    parser.add_argument("--predict-args", default="", help="more options of the predict runs ('--executor ray')")
    args = parser.parse_args()
    if args.smoke:
        args.repeats, args.clips, args.files = 1, 8, 2
    extra = args.predict_args.split()
    variants = [parse_variant(v) for v in args.variant] or [("this checkout", CHECKOUT, {})]
    work = [w for w in args.work.split(",") if w]
    unknown = set(work) - set(WORK)
    if unknown:
        raise SystemExit(f"--work {', '.join(sorted(unknown))}: expected some of {', '.join(WORK)}")
    if not args.smoke:
        for _, tree, _ in variants:
            compileall.compile_dir(str(tree / "v2c_data"), quiet=1)
    report = Report("realistic", args)
    become_subreaper()
    with tempfile.TemporaryDirectory(prefix="bench-realistic-") as tmp:
        root = Path(tmp)
        many = many_clips(root / "many", args.clips, args.smoke) if {"predict-1000", "review"} & set(work) else None
        real = real_clips(root / "real") if "predict-real" in work else None
        phones = phone_files(root / "phones", args.files, args.smoke) if "ingest-50" in work else None
        if "review" in work and "predict-1000" not in work:  # the review needs a run to show
            run_command(["predict", str(many), "--run", "review"], environment(*variants[0][1:]))
        times: dict[tuple[str, str], list[tuple[float, float]]] = {}  # (wall, CPU) per run
        loads = []
        for repeat in range(args.repeats):
            for name in [*work, BARE]:
                for label, tree, settings in variants:
                    env, run = environment(tree, settings), f"r{repeat}-{label}".replace(" ", "-")
                    if name == "predict-1000":
                        measured = run_command(["predict", str(many), "--run", run, *extra], env)
                    elif name == "predict-real":
                        if real is None:
                            continue
                        measured = run_command(["predict", str(real), "--run", run, *extra], env)
                    elif name == "ingest-50":
                        measured = run_command(["ingest", str(phones), "--workspace", str(root / f"ws-{run}")], env)
                    elif name == BARE:
                        measured = run_command(["--version"], env)
                    else:
                        measured = first_clip(many, env)
                    times.setdefault((name, label), []).append(measured)
                    loads.append(os.getloadavg()[0])
        load = f"load average {min(loads):.1f}-{max(loads):.1f} (1 min) on {os.cpu_count()} cores" if loads else ""
        for name in [*work, BARE]:
            for label, _, settings in variants:
                if (name, label) not in times:
                    continue
                base_name = variants[0][0] if len(variants) > 1 else BARE
                base = times.get((name, base_name) if len(variants) > 1 else (BARE, label))
                same = (len(variants) > 1 and label == base_name) or name == BARE
                for kind, column in (("wall", 0), ("CPU", 1)):
                    values = [v[column] for v in times[name, label]]
                    runs = ", ".join(f"{v:.2f}" for v in values)
                    note = f"{'; '.join(f'{k}={v}' for k, v in settings.items())} runs {runs}; {load}".strip()
                    baseline = None if same or not base else statistics.median(v[column] for v in base)
                    report.add(f"{name}: {label} ({kind})", statistics.median(values), "s", baseline=baseline,
                               baseline_name=None if same else base_name, note=note)  # fmt: skip
    report.finish()


if __name__ == "__main__":
    main()
