"""pipeline/runs.py: the one reader and writer of predictions, on real Parquet files."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from v2c_data.pipeline.runs import (
    RunError,
    RunPaths,
    RunSettingsError,
    finish_run,
    latest_predictions,
    latest_run,
    list_runs,
    load_predictions,
    load_run_file,
    load_run_settings,
    merge_run,
    run_info,
    run_lock,
    start_run,
    write_part,
)
from v2c_data.schema import ACTION_PREDICTIONS, SchemaError, from_rows
from v2c_data.workspace import Workspace, WorkspaceError, WorkspaceLocked, write_parquet_atomic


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


def test_latest_predictions_reads_the_newest_run_in_progress_never_an_actions_file(ws):
    assert latest_predictions(ws) is None
    write_part(RunPaths.of(ws, "a"), rows("a", "ssv2:1"), 0)
    merge_run(RunPaths.of(ws, "a"), {})
    write_part(RunPaths.of(ws, "b"), rows("b", "ssv2:2", "ssv2:3"), 0)  # in progress: parts only
    actions = RunPaths.of(ws, "b").actions
    assert actions.name == "b.actions.parquet"
    row = {"clip_id": "ssv2:9", "split": "test", "action": "pick", "action_id": 1, "action_score": 0.9,
           "action_topk": [{"action": "pick", "score": 0.9}]}
    write_parquet_atomic(actions, from_rows([row], ACTION_PREDICTIONS, "actions"), ACTION_PREDICTIONS)
    info, predictions = latest_predictions(ws)
    assert info.name == "b" and info.in_progress and predictions["clip_id"].to_pylist() == ["ssv2:2", "ssv2:3"]
    assert "b.actions" not in [r.name for r in list_runs(ws)]


def test_a_run_is_locked_and_keeps_its_settings(ws):
    paths = RunPaths.of(ws, "r1")
    with run_lock(paths):
        start_run(paths, {"run": "r1", "top_m": 3, "other": 1}, ["top_m"])
        with pytest.raises(WorkspaceLocked, match=r"another `v2c predict --run r1` is writing it"), run_lock(paths):
            pass
    with run_lock(paths):  # released
        start_run(paths, {"run": "r1", "top_m": 3, "other": 2}, ["top_m"])  # only identity keys must match
        with pytest.raises(RunSettingsError, match=r"other settings \(top_m\)"):
            start_run(paths, {"run": "r1", "top_m": 4}, ["top_m"])
        write_part(paths, rows("r1", "ssv2:1"), 0)
        finish_run(paths, {"run": "r1", "top_m": 3}, {"seconds": 1.5})
    assert load_run_settings(ws, "r1") == {"run": "r1", "top_m": 3, "seconds": 1.5}
    assert not run_info(ws, "r1").in_progress
