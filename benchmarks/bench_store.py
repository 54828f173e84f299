"""Review journal and export at scale: save p99, latest-per-clip and export time, through the library.

A synthetic workspace of 150,000 clips and 50,000 decisions (issue 3's target size). Each figure is
printed with a baseline measured in the same run on the same disk, so the ratio is what to compare:

- save: ``ReviewStore.record`` (validation, conflict check, insert, fsync'd commit) against a bare SQLite
  ``INSERT`` + commit with the same pragmas (WAL, synchronous=FULL): the fsync floor.
- export: ``export_workspace`` (read clips + journal, ground truth, 4 Parquet files, chart, card, manifest)
  against reading clips.parquet and writing it back once with pyarrow: the I/O floor.
- ``v2c export`` in a new process (imports, matplotlib included) against ``v2c --help``: start-up cost.

Run: ``python benchmarks/bench_store.py [--clips 150000] [--decisions 50000] [--saves 500] [--json PATH]``
(``--smoke``: 2,000 clips, 500 decisions, 20 saves, one repeat). The review UI's own benchmark measures
the same through gradio_client against a running app.
"""

from __future__ import annotations

import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from _common import Report, make_parser

from v2c_data import schema
from v2c_data.commands import render_command
from v2c_data.export import export_workspace
from v2c_data.objects import object_set_of, vocabulary
from v2c_data.review.store import ReviewStore
from v2c_data.workspace import Workspace


def make_clips(num_clips: int, rng: np.random.Generator) -> pa.Table:
    """A clips table of ``num_clips`` SSv2-like rows: labelled splits, excluded and unlabelled clips."""
    names = np.array(vocabulary().names)
    split = rng.choice(["train", "test", "test_novel", "excluded", "unlabelled"], num_clips,
                       p=[0.6, 0.15, 0.1, 0.1, 0.05])  # fmt: skip
    source_split = np.where(split == "test", "validation", np.where(split == "unlabelled", "test", "train"))
    primitive = rng.choice(schema.PRIMITIVES, num_clips)
    obj = rng.choice(names, num_clips)
    target = np.where(np.isin(primitive, list(schema.TRANSFER_PRIMITIVES)), rng.choice(names, num_clips), None)
    labelled = ~np.isin(split, ["excluded", "unlabelled"])
    commands = [render_command(p, o, "into", t) if ok else None
                for p, o, t, ok in zip(primitive, obj, target, labelled, strict=True)]  # fmt: skip
    sets = np.array([object_set_of(o) for o in obj])
    columns = {
        "clip_id": [f"ssv2:{i}" for i in range(num_clips)], "source": ["ssv2"] * num_clips,
        "source_split": source_split, "split": split, "video_path": [f"videos/{i}.webm" for i in range(num_clips)],
        "primitive": np.where(labelled, primitive, None), "object": np.where(labelled, obj, None),
        "preposition": np.where(labelled & (target != None), "into", None),  # noqa: E711 - numpy element test
        "target": np.where(labelled, target, None), "command": commands, "object_set": sets,
    }  # fmt: skip
    table = pa.table({name: pa.array(list(values), pa.string()) for name, values in columns.items()})
    for name in schema.CLIPS.names:
        if name not in table.column_names:
            table = table.append_column(name, pa.nulls(num_clips, schema.CLIPS.field(name).type))
    return schema.validate(table, schema.CLIPS, "benchmark clips")


def seed_decisions(store: ReviewStore, clip_ids: list[str], num: int, rng: np.random.Generator) -> None:
    names = vocabulary().names
    picks = rng.choice(len(clip_ids), num, replace=False)
    statuses = rng.choice(["accepted", "corrected", "rejected", "flagged"], num, p=[0.6, 0.25, 0.1, 0.05])
    batch = []
    for k, (i, status) in enumerate(zip(picks, statuses, strict=True)):
        fields = {"action": schema.PRIMITIVES[k % 10], "object": names[k % len(names)]} if status in (
            "accepted", "corrected") else {"note": "check"}  # fmt: skip
        batch.append({"clip_id": clip_ids[i], "reviewer": f"r{k % 4}", "status": status, **fields})
        if len(batch) == 5000:
            store.record_many(batch)
            batch = []
    if batch:
        store.record_many(batch)


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.array(values), q))


def bench_saves(store: ReviewStore, clip_ids: list[str], saves: int, rng: np.random.Generator) -> list[float]:
    times = []
    for i in rng.choice(len(clip_ids), saves):
        clip = clip_ids[i]
        base = store.latest_decision(clip)
        started = time.perf_counter()
        store.record(clip, "bench", "corrected", action="put", object="apple", preposition="into", target="bowl",
                     base_revision=base.revision if base else None)  # fmt: skip
        times.append(time.perf_counter() - started)
    return times


def bench_raw_saves(path: Path, saves: int) -> list[float]:
    conn = sqlite3.connect(path, isolation_level=None)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.execute("PRAGMA synchronous=FULL")
    conn.execute("CREATE TABLE t (id INTEGER PRIMARY KEY, clip_id TEXT, status TEXT, command TEXT)")
    times = []
    for i in range(saves):
        started = time.perf_counter()
        conn.execute("BEGIN IMMEDIATE")
        conn.execute("INSERT INTO t (clip_id, status, command) VALUES (?, 'corrected', 'put apple into bowl')",
                     (f"ssv2:{i}",))  # fmt: skip
        conn.execute("COMMIT")
        times.append(time.perf_counter() - started)
    conn.close()
    return times


def timed(fn, repeat: int = 3) -> float:
    best = float("inf")
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - started)
    return best


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=150_000, help="clips in the synthetic workspace")
    parser.add_argument("--decisions", type=int, default=50_000, help="decisions already in the journal")
    parser.add_argument("--saves", type=int, default=500, help="timed saves (and bare SQLite inserts)")
    args = parser.parse_args()
    repeat = 3
    if args.smoke:
        args.clips, args.decisions, args.saves, repeat = 2_000, 500, 20, 1
    report = Report("store", args)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="v2c-bench-") as tmp:
        ws = Workspace.create(Path(tmp) / "ws")
        clips = make_clips(args.clips, rng)
        ws.write_clips(clips)
        clip_ids = clips["clip_id"].to_pylist()
        started = time.perf_counter()
        with ReviewStore.open(ws) as store:
            seed_decisions(store, clip_ids, args.decisions, rng)
            seeded = time.perf_counter() - started
            saves = bench_saves(store, clip_ids, args.saves, rng)
            latest_s = timed(store.latest, repeat)
            one_s = timed(lambda: store.latest_decision(clip_ids[7]), repeat=50)
        raw = bench_raw_saves(Path(tmp) / "raw.sqlite", args.saves)
        export_s = timed(lambda: export_workspace(ws, "bench", force=True), repeat)
        floor_s = timed(lambda: pq.write_table(pq.read_table(ws.clips_path), Path(tmp) / "copy.parquet"), repeat)
        v2c = [sys.executable, "-m", "v2c_data.cli"]
        cli_s = timed(lambda: subprocess.run([*v2c, "export", str(ws.root), "--name", "cli", "--force"],
                                             check=True, capture_output=True), min(repeat, 2))  # fmt: skip
        startup_s = timed(lambda: subprocess.run([*v2c, "--help"], check=True, capture_output=True), min(repeat, 2))

    print(f"workspace: {args.clips:,} clips, {args.decisions:,} decisions (seeded in {seeded:.1f} s)")
    fsync_floor = "bare SQLite insert + commit, same pragmas"
    report.add("save p50 (record, fsync'd commit)", 1e3 * statistics.median(saves), "ms",
               baseline=1e3 * statistics.median(raw), baseline_name=fsync_floor)  # fmt: skip
    report.add("save p99 (record, fsync'd commit)", 1e3 * percentile(saves, 99), "ms",
               baseline=1e3 * percentile(raw, 99), baseline_name=fsync_floor, target="< 50 ms")  # fmt: skip
    report.add("export (export_workspace)", export_s, "s", baseline=floor_s,
               baseline_name="read + write clips.parquet once", target="< 5 s")  # fmt: skip
    report.add("v2c export, new process", cli_s, "s", baseline=startup_s, baseline_name="v2c --help")
    report.add("latest() over all clips", 1e3 * latest_s, "ms")
    report.add("latest_decision(one clip)", 1e3 * one_s, "ms")
    report.finish()


if __name__ == "__main__":
    main()
