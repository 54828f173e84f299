"""Storing an outside tool's file of decisions: one transaction for the file against one transaction per entry.

A workspace of ``--entries`` clips and a file of as many decisions
(:func:`v2c_data.testing.make_imported_decisions`: accepted as shown, corrected, flagged; each with its decision id,
as the Label Studio and CVAT readers give them), stored through :func:`v2c_data.interop.base.store_decisions`, then
imported again (every id already in the journal). The baseline, in the same run on a fresh workspace: the same
entries each stored through ``ReviewStore.record`` in its own fsync'd transaction (how an import stored them before
it was one transaction). The import's time is also about how long it holds the journal's write lock, which a
reviewer saving at that moment waits for.

Run: ``python benchmarks/bench_import.py [--entries 1000] [--repeats 5] [--json PATH]`` (``--smoke``: 50 entries,
one repeat).
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402

from v2c_data.interop.base import ImportedDecision, store_decisions  # noqa: E402
from v2c_data.review.store import ReviewStore  # noqa: E402
from v2c_data.testing import make_clips, make_imported_decisions  # noqa: E402
from v2c_data.workspace import Workspace  # noqa: E402


def new_workspace(root: Path, num: int) -> Workspace:
    ws = Workspace.create(Path(tempfile.mkdtemp(dir=root)) / "ws")
    ws.write_clips(make_clips(*({"clip_id": f"ssv2:{k + 1}"} for k in range(num))))
    return ws


def per_entry(ws: Workspace, entries: list[ImportedDecision]) -> int:
    """The baseline: each entry through ``ReviewStore.record``, one transaction each."""
    with ReviewStore.open(ws) as store:
        for d in entries:
            store.record(d.clip_id, d.reviewer, d.status, action=d.action, object=d.object, preposition=d.preposition,
                         target=d.target, note=d.note, decision_id=d.decision_id,
                         proposed=d.proposed if d.status == "accepted" else None)  # fmt: skip
        return store.head_revision()


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--entries", type=int, default=1000, help="decisions in the file (and clips)")
    parser.add_argument("--repeats", type=int, default=5, help="fresh workspaces per figure; the median is shown")
    args = parser.parse_args()
    if args.smoke:
        args.entries, args.repeats = 50, 1
    report = Report("import", args)
    entries = make_imported_decisions(args.entries, prefix="bench")
    first, again, baseline = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        store_decisions(new_workspace(Path(tmp), 3), entries[:3], source="warm-up")  # vocabulary, imports: once
        for _ in range(args.repeats):  # interleaved, so a noisy machine slows both alike
            ws = new_workspace(Path(tmp), args.entries)
            started = time.perf_counter()
            done = store_decisions(ws, entries, source="bench.json")
            first.append(time.perf_counter() - started)
            if done.stored != args.entries:
                raise SystemExit(f"store_decisions stored {done.stored} of {args.entries} entries")
            started = time.perf_counter()
            done = store_decisions(ws, entries, source="bench.json")
            again.append(time.perf_counter() - started)
            if done.stored != 0:
                raise SystemExit(f"a re-import stored {done.stored} entries, expected 0")
            ws = new_workspace(Path(tmp), args.entries)
            started = time.perf_counter()
            if per_entry(ws, entries) != args.entries:
                raise SystemExit("the per-entry baseline did not store every entry")
            baseline.append(time.perf_counter() - started)
    n = args.entries
    report.add(f"import {n} entries (one transaction)", statistics.median(first), baseline=statistics.median(baseline),
               baseline_name="one record() transaction per entry", target="<= baseline")  # fmt: skip
    report.add(f"re-import {n} entries (all in the journal)", statistics.median(again),
               baseline=statistics.median(first), baseline_name="first import")  # fmt: skip
    report.add("import per entry", statistics.median(first) / n * 1000, unit="ms")
    report.finish()


if __name__ == "__main__":
    main()
