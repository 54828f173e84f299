"""``v2c predict`` as a user runs it: fresh CLI processes, peak memory read from the process tree, each against a
plain PyAV decode of the same videos measured in the same run (issue 22).

Figures (targets from issue 22):

- ``sample``: ``v2c predict WS`` on the 77-clip generated sample (a new process, default ``--jobs``: the
  machine's cores) and with ``--jobs 1``, against a plain decode of the same 77 videos (PyAV, threaded, every
  frame, in this process): <= 3x, the figure the target is judged on. Also the same command against that decode
  in a new process (``python -c``: the interpreter's start and ``import av`` included, as the command pays them
  too), and ``analyse_clip`` of every clip in this process, one after another (the per-clip work on one core
  without any process start), against the in-process decode; the command less that work shared by its workers
  is an estimate of what a fresh command pays besides the clips (its fixed part).
- ``phone``: one 4 s 1080x1920 portrait H.264 clip (stored 1920x1080 with a 90-degree display matrix, 30 fps,
  AAC, as phones write it), ingested with ``v2c ingest``, then ``v2c predict``: wall time against its own
  plain decode (<= 5x) and the peak resident memory of any process of the command's tree (:class:`TreePeak`:
  each process's own peak, read from ``/proc``; <= 600 MB; the tree's sum is shown too). Also the command
  against its decode in a new process, and ``analyse_clip`` of that clip in this process (the per-clip work
  without process starts) against the in-process decode.
- ``motion detector``: ms per frame at 240 px on the sample's frames (<= 5 ms).

Best of ``--repeats`` for each figure, baselines interleaved with the runs they are compared with. The fresh
commands load v2c's bytecode, compiled first as ``pip install`` compiles it (an editable checkout under
``PYTHONDONTWRITEBYTECODE=1``, as on this project's machine, has none, and every new process, the command, its
forkserver, would compile the v2c modules it imports from source: ~0.5 CPU-s a run; ``--no-bytecode`` measures
that).

    .venv/bin/python benchmarks/bench_predict_cli.py [--repeats 3] [--clips 77] [--no-bytecode] [--smoke] [--json PATH]
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import av
import cv2
import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser, prepare_bytecode  # noqa: E402
from bench_ingest import fresh_decode, make_clip  # noqa: E402

from v2c_data import video  # noqa: E402
from v2c_data.pipeline.detect_motion import MotionDetector  # noqa: E402
from v2c_data.pipeline.predict import ClipTask, PredictSettings, _tasks, analyse_clip  # noqa: E402
from v2c_data.sample import write_sample  # noqa: E402
from v2c_data.ssv2 import build_ssv2  # noqa: E402
from v2c_data.workspace import Workspace  # noqa: E402

V2C = str(Path(sys.executable).with_name("v2c"))
PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def plain_decode(paths: list[Path]) -> float:
    """Seconds to decode every frame of ``paths`` with PyAV (threaded), nothing else: the baseline."""
    started = time.perf_counter()
    for path in paths:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for _ in container.decode(stream):
                pass
    return time.perf_counter() - started


class TreePeak:
    """Polls the resident memory of a process and all its descendants; keeps the peak of any one and of the sum.

    Cheap, so that it does not take a core's share from the command it measures: every 50 ms a poll lists
    ``/proc``, reads the parent of the pids it has not seen before (a new process of the tree is a child of one
    in it) and two small files of each tree process (``statm``: its resident size now; ``VmHWM`` in ``status``:
    its peak so far, the one-process figure, so no peak between two polls is missed; the sum is sampled).
    psutil's ``children(recursive=True)`` every 10 ms, as before, read every process of the machine each time:
    ~0.24 CPU-s a second here, a quarter of a core taken from the command. psutil where there is no ``/proc``.
    """

    def __init__(self, pid: int, every_s: float = 0.05):
        self.root, self.every_s = pid, every_s
        self.peak_one = self.peak_sum = 0
        self._tree, self._seen = {pid}, set()
        self._proc = os.path.isdir(f"/proc/{pid}")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _pids(self) -> set[int]:
        if not self._proc:
            try:
                root = psutil.Process(self.root)
                return {root.pid, *(p.pid for p in root.children(recursive=True))}
            except psutil.Error:
                return set()
        pids = {int(name) for name in os.listdir("/proc") if name.isdigit()}
        for pid in sorted(pids - self._seen):
            try:
                with open(f"/proc/{pid}/stat", "rb") as f:
                    parent = int(f.read().rsplit(b")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if parent in self._tree:
                self._tree.add(pid)
        self._seen = pids
        self._tree &= pids
        return set(self._tree)

    def _sizes(self, pid: int) -> tuple[int, int] | None:
        """Resident bytes now and the process's peak so far."""
        if not self._proc:
            try:
                rss = psutil.Process(pid).memory_info().rss
            except psutil.Error:
                return None
            return rss, rss
        try:
            with open(f"/proc/{pid}/statm") as f:
                now = int(f.read().split()[1]) * PAGE
            with open(f"/proc/{pid}/status") as f:
                peak = next((int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM:")), now)
        except (OSError, ValueError, IndexError):
            return None
        return now, peak

    def _poll(self) -> None:
        while not self._stop.is_set():
            sizes = [s for pid in self._pids() if (s := self._sizes(pid)) is not None]
            if not sizes:
                break
            self.peak_one = max(self.peak_one, *(peak for _, peak in sizes))
            self.peak_sum = max(self.peak_sum, sum(now for now, _ in sizes))
            time.sleep(self.every_s)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def timed(fn, *args) -> float:
    started = time.perf_counter()
    fn(*args)
    return time.perf_counter() - started


def run_cli(args: list[str]) -> tuple[float, int, int]:
    """Wall seconds, peak RSS of one process and of the tree of ``v2c ARGS`` (a fresh process)."""
    started = time.perf_counter()
    proc = subprocess.Popen([V2C, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak = TreePeak(proc.pid)
    out, err = proc.communicate(timeout=1800)
    wall = time.perf_counter() - started
    peak.stop()
    if proc.returncode != 0:
        raise RuntimeError(f"v2c {' '.join(args)} failed ({proc.returncode}):\n{out}\n{err}")
    return wall, peak.peak_one, peak.peak_sum


def sample_workspace(root: Path, clips: int) -> tuple[Path, list[Path]]:
    if clips >= 77:
        paths = write_sample(root)
    else:
        paths = write_sample(root, num_train=clips, num_validation=0, num_test=0)
    build_ssv2(labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos, workspace=root)  # fmt: skip
    ws = Workspace.open(root)
    videos = [ws.resolve_video(row) for row in ws.load_clips().to_pylist() if row["video_path"]]
    return root, sorted(p for p in videos if p is not None and p.is_file())


def phone_clip(path: Path, seconds: float) -> Path:
    """A portrait phone clip: 1920x1080 stored, 90-degree display matrix (1080x1920 upright), 30 fps H.264 + AAC."""
    frames = make_clip(int(round(30 * seconds)), 1080, 1920, seed=3)
    return video.encode_video(path, frames, fps=30, rotation=90, audio=True)


def motion_ms_per_frame(videos: list[Path]) -> float:
    clips = [video.read_frames(p) for p in videos]
    detector = MotionDetector()
    started = time.perf_counter()
    for frames in clips:
        detector.detect(frames, np.arange(len(frames)), "bench")
    return (time.perf_counter() - started) * 1000 / sum(len(f) for f in clips)


def main() -> None:
    parser = make_parser(__doc__, fresh_commands=True)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--clips", type=int, default=77, help="sample clips (77: the whole generated sample)")
    parser.add_argument("--seconds", type=float, default=4.0, help="length of the phone clip")
    args = parser.parse_args()
    if args.smoke:
        args.repeats, args.clips, args.seconds = 1, 2, 0.5
    report = Report("predict_cli", args)
    compiled = prepare_bytecode(args)
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(prefix="bench-predict-cli-", dir="/tmp") as tmp:
        root = Path(tmp)
        ws, videos = sample_workspace(root / "sample", args.clips)
        pristine = root / "sample-pristine"
        shutil.copytree(ws, pristine)
        best = {key: float("inf") for key in ("decode", "fresh decode", "jobs default", "jobs 1", "analyse")}
        peaks = {}
        tasks = [task for task, _ in _tasks(Workspace.open(ws), Workspace.open(ws).load_clips(), set(), "bench")]
        for repeat in range(args.repeats):
            best["decode"] = min(best["decode"], plain_decode(videos))
            best["fresh decode"] = min(best["fresh decode"], timed(fresh_decode, videos))
            threads = cv2.getNumThreads()
            cv2.setNumThreads(1)  # as in the workers (v2c_data.run._serve)
            started = time.perf_counter()  # the per-clip work alone: one process, no process starts
            for task in tasks:
                mine = replace(task, media_dir=str(root / "sample-media"), crop_prefix=f"{task.crop_prefix}-{repeat}",
                               decode_threads=False)  # as the workers of a --jobs 2+ run decode  # fmt: skip
                analyse_clip(mine, PredictSettings())
            best["analyse"] = min(best["analyse"], time.perf_counter() - started)
            cv2.setNumThreads(threads)
            for name, extra in (("jobs default", []), ("jobs 1", ["--jobs", "1"])):
                shutil.rmtree(ws)
                shutil.copytree(pristine, ws)
                wall, one, total = run_cli(["predict", str(ws), *extra])
                best[name] = min(best[name], wall)
                peaks[name] = max(peaks.get(name, (0, 0)), (one, total))
        note = f"{len(videos)} clips, fresh `v2c predict`; {compiled}"
        report.add(f"sample: v2c predict (--jobs default = {cores})", best["jobs default"], "s",
                   baseline=best["decode"], baseline_name="plain decode", target="<= 3x", note=note)  # fmt: skip
        report.add("sample: v2c predict --jobs 1", best["jobs 1"], "s", baseline=best["decode"],
                   baseline_name="plain decode", target="<= 3x", note=note)  # fmt: skip
        report.add(f"sample: v2c predict (--jobs default = {cores}) vs a fresh decode", best["jobs default"], "s",
                   baseline=best["fresh decode"], baseline_name="decode in a new process",
                   note="both pay an interpreter start")  # fmt: skip
        report.add("sample: analyse_clip of every clip in this process", best["analyse"], "s", baseline=best["decode"],
                   baseline_name="plain decode",
                   note="per-clip work, one process, OpenCV and the decoder on 1 thread")  # fmt: skip
        report.add(f"sample: the fresh command's fixed part (v2c predict - analyse_clip of every clip / {cores})",
                   best["jobs default"] - best["analyse"] / cores, "s", target="aim <= 0.35 s (not the issue's)",
                   note="an estimate: as if each worker analysed its clips as fast as one process alone")  # fmt: skip
        report.add("sample: peak RSS, any process", peaks["jobs default"][0] / 2**20, "MB")
        report.add("motion detector at 240 px", motion_ms_per_frame(videos[: min(len(videos), 20)]), "ms/frame",
                   target="<= 5")  # fmt: skip

        recordings = root / "phone"
        clip = phone_clip(recordings / "IMG_0412.MOV", args.seconds)
        phone_ws = root / "phone-ws"
        run_cli(["ingest", str(recordings), "--workspace", str(phone_ws)])
        media = root / "phone-media"
        best = {"decode": float("inf"), "fresh decode": float("inf"), "predict": float("inf"), "analyse": float("inf")}
        peak_one = peak_sum = 0
        for repeat in range(args.repeats):
            best["decode"] = min(best["decode"], plain_decode([clip]))
            best["fresh decode"] = min(best["fresh decode"], timed(fresh_decode, [clip]))
            shutil.rmtree(phone_ws / "predictions", ignore_errors=True)
            wall, one, total = run_cli(["predict", str(phone_ws)])
            best["predict"] = min(best["predict"], wall)
            peak_one, peak_sum = max(peak_one, one), max(peak_sum, total)
            started = time.perf_counter()
            analyse_clip(ClipTask("self:bench", str(clip), str(media), f"bench-{repeat}"), PredictSettings())
            best["analyse"] = min(best["analyse"], time.perf_counter() - started)
        what = f"{args.seconds:g} s 1080x1920 H.264"
        report.add(f"phone: v2c predict ({what})", best["predict"], "s", baseline=best["decode"],
                   baseline_name="its plain decode", target="<= 5x",
                   note=f"fresh process, default --jobs; {compiled}")  # fmt: skip
        report.add(f"phone: v2c predict ({what}) vs a fresh decode", best["predict"], "s",
                   baseline=best["fresh decode"], baseline_name="its decode in a new process",
                   note="both pay an interpreter start")  # fmt: skip
        report.add("phone: analyse_clip in process", best["analyse"], "s", baseline=best["decode"],
                   baseline_name="its plain decode")  # fmt: skip
        report.add("phone: peak RSS, any process", peak_one / 2**20, "MB", target="<= 600 MB")
        report.add("phone: peak RSS, process tree sum", peak_sum / 2**20, "MB")
    report.finish()


if __name__ == "__main__":
    main()
