"""pipeline/runs.py: the one reader and writer of predictions, on real Parquet files."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from v2c_data.pipeline.runs import (
    RunError,
    RunPaths,
    latest_run,
    list_runs,
    load_predictions,
    load_run_file,
    merge_run,
    run_info,
    write_part,
)
from v2c_data.schema import SchemaError
from v2c_data.workspace import Workspace, WorkspaceError


def rows(run: str, *clip_ids: str, status: str = "ok") -> list[dict]:
    return [{"clip_id": c, "run": run, "status": status, "command": "pick cup"} for c in clip_ids]


@pytest.fixture()
def ws(tmp_path) -> Workspace:
    return Workspace.create(tmp_path / "ws")


def test_a_run_in_progress_is_read_with_its_parts_then_merged(ws):
    paths = RunPaths.of(ws, "r1")
    write_part(paths, rows("r1", "ssv2:2", "ssv2:1", status="failed"), 0)
    write_part(paths, rows("r1", "ssv2:1"), 1)  # a later row of a clip wins
    info = run_info(ws, "r1")
    assert info.in_progress and not info.merged and info.num_parts == 2
    table, seen = load_run_file(paths.table)  # the file itself does not exist yet
    assert seen.in_progress and table["clip_id"].to_pylist() == ["ssv2:1", "ssv2:2"]
    assert table["status"].to_pylist() == ["ok", "failed"]
    merged = merge_run(paths, {"run": "r1"})
    assert merged.equals(load_predictions(ws, "r1")) and not paths.parts.exists()
    assert not run_info(ws, "r1").in_progress
    assert pq.read_schema(paths.table).metadata[b"v2c.run"] == b'{"run": "r1"}'


def test_runs_are_listed_newest_last(ws):
    write_part(RunPaths.of(ws, "a"), rows("a", "ssv2:1"), 0)
    merge_run(RunPaths.of(ws, "a"), {})
    write_part(RunPaths.of(ws, "b"), rows("b", "ssv2:1"), 0)
    assert [r.name for r in list_runs(ws)] == ["a", "b"] and latest_run(ws).name == "b"
    assert run_info(ws, "nothing") is None and load_predictions(ws, "nothing").num_rows == 0


def test_a_damaged_or_foreign_file_is_one_error_naming_it(ws):
    paths = RunPaths.of(ws, "r1")
    write_part(paths, rows("r1", "ssv2:1", "ssv2:2"), 0)
    merge_run(paths, {})
    good = paths.table.read_bytes()
    changed = bytearray(good)
    changed[len(good) // 4] ^= 0xFF  # one byte inside the first data page (pages carry CRC checksums)
    for damaged in (bytes(changed), good[: len(good) // 2]):
        paths.table.write_bytes(damaged)
        with pytest.raises(WorkspaceError, match=r"predictions/r1.parquet: not a readable Parquet file"):
            load_predictions(ws, "r1")
    pq.write_table(pa.table({"clip_id": ["ssv2:1"], "score": [0.5]}), paths.table)
    with pytest.raises(SchemaError, match=r"predictions/r1.parquet: missing columns \['run', 'status'"):
        load_predictions(ws, "r1")
    with pytest.raises(RunError, match=r"run name '../x'"):
        RunPaths.of(ws, "../x")
