"""The one reader and writer of pipeline runs: ``WS/predictions/RUN.parquet`` (:data:`schema.PREDICTIONS`).

A run in progress (or interrupted) keeps its rows in part files, ``predictions/.RUN.parts/part-*.parquet``,
written every few clips; :func:`merge_run` folds them into ``RUN.parquet`` atomically at the end. Readers
see a run whole either way: :func:`load_predictions` returns the merged file plus any parts (the latest row
of a clip wins) and :func:`run_info` says whether parts are still there. Every file is checked against
the schema on read, so a damaged or foreign file is a one-line error naming it.

>>> import tempfile
>>> from v2c_data.workspace import Workspace
>>> ws = Workspace.create(tempfile.mkdtemp())
>>> paths = RunPaths.of(ws, "r1")
>>> write_part(paths, [{"clip_id": "ssv2:1", "run": "r1", "status": "failed"}], 0)
>>> run_info(ws, "r1").in_progress, load_predictions(ws, "r1").num_rows
(True, 1)
>>> _ = merge_run(paths, {"run": "r1"}); run_info(ws, "r1").in_progress
False
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.workspace import Workspace, atomic_path, read_parquet, write_parquet_atomic

SETTINGS_KEY = b"v2c.run"
"""Parquet metadata key of the run's settings (also in ``RUN.json``)."""


class RunError(V2CError, RuntimeError):
    """A run name, file or its parts cannot be used."""


@dataclass(frozen=True)
class RunPaths:
    """Files of one run under ``WS/predictions/``."""

    table: Path
    settings: Path
    parts: Path
    lock: Path

    @classmethod
    def of(cls, ws: Workspace, run: str) -> RunPaths:
        if not run or "/" in run or "\\" in run or run.startswith("."):
            raise RunError(f"run name {run!r}: use letters, digits, '-' or '_' (no '/', not starting with '.')")
        base = ws.predictions_dir
        return cls(base / f"{run}.parquet", base / f"{run}.json", base / f".{run}.parts", base / f".{run}.lock")

    def part_files(self) -> list[Path]:
        return sorted(self.parts.glob("part-*.parquet")) if self.parts.is_dir() else []


@dataclass(frozen=True)
class RunInfo:
    """Where a run stands: its name, main file, whether part files are still unmerged, newest change."""

    name: str
    path: Path
    merged: bool
    num_parts: int
    modified: float

    @property
    def in_progress(self) -> bool:
        """Parts not merged yet: ``v2c predict`` is running, or was interrupted (a rerun finishes it)."""
        return self.num_parts > 0


def _workspace(workspace: str | os.PathLike | Workspace) -> Workspace:
    return workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)


def run_info(workspace: str | os.PathLike | Workspace, run: str) -> RunInfo | None:
    """The state of ``run``, or None when it has neither a file nor parts."""
    paths = RunPaths.of(_workspace(workspace), run)
    parts = paths.part_files()
    files = ([paths.table] if paths.table.is_file() else []) + parts
    if not files:
        return None
    return RunInfo(run, paths.table, paths.table.is_file(), len(parts), max(f.stat().st_mtime for f in files))


def list_runs(workspace: str | os.PathLike | Workspace) -> list[RunInfo]:
    """Every run of the workspace, finished or in progress, oldest change first."""
    ws = _workspace(workspace)
    if not ws.predictions_dir.is_dir():
        return []
    names = {p.stem for p in ws.predictions_dir.glob("*.parquet") if not p.name.endswith(".actions.parquet")}
    names |= {p.name[1 : -len(".parts")] for p in ws.predictions_dir.glob(".*.parts") if p.is_dir()}
    infos = [info for name in sorted(names) if (info := run_info(ws, name)) is not None]
    return sorted(infos, key=lambda info: (info.modified, info.name))


def latest_run(workspace: str | os.PathLike | Workspace) -> RunInfo | None:
    """The run changed last (a run in progress included), or None before any prediction."""
    runs = list_runs(workspace)
    return runs[-1] if runs else None


def load_predictions(workspace: str | os.PathLike | Workspace, run: str) -> pa.Table:
    """The rows of ``run`` so far, sorted by clip id: ``RUN.parquet`` plus the parts of a run in progress
    (the latest row of a clip wins). Empty when the run does not exist."""
    paths = RunPaths.of(_workspace(workspace), run)
    tables = [read_parquet(paths.table, schema.PREDICTIONS)]
    tables += [read_parquet(part, schema.PREDICTIONS) for part in paths.part_files()]
    table = pa.concat_tables(tables)
    if not table.num_rows:
        return table
    last = {clip_id: i for i, clip_id in enumerate(table["clip_id"].to_pylist())}
    return table.take(sorted(last.values())).sort_by("clip_id")


def run_of_file(path: str | os.PathLike) -> tuple[Workspace, str] | None:
    """``(workspace, run)`` when ``path`` is ``WS/predictions/RUN.parquet`` of a workspace, else None."""
    path = Path(path).resolve()
    if path.suffix != ".parquet" or path.parent.name != "predictions" or path.name.endswith(".actions.parquet"):
        return None
    if not (path.parent.parent / "workspace.json").is_file():
        return None
    return Workspace.open(path.parent.parent), path.stem


def load_run_file(path: str | os.PathLike) -> tuple[pa.Table, RunInfo | None]:
    """A run by its file: ``WS/predictions/RUN.parquet`` with its parts (the run may still be in progress,
    so the file itself may not exist yet), or any other predictions Parquet checked against the schema."""
    found = run_of_file(path)
    if found is None:
        if not Path(path).is_file():
            raise RunError(f"{path}: no such predictions file")
        return read_parquet(Path(path), schema.PREDICTIONS), None
    ws, run = found
    info = run_info(ws, run)
    if info is None:
        raise RunError(f"{path}: no such run (no file and no parts in {ws.predictions_dir})")
    return load_predictions(ws, run), info


def load_run_settings(workspace: str | os.PathLike | Workspace, run: str) -> dict | None:
    """The settings stored with ``run`` (``RUN.json``), or None when the run does not exist."""
    path = RunPaths.of(_workspace(workspace), run).settings
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunError(f"{path}: not a readable run settings file ({err})") from err


def write_part(paths: RunPaths, rows: list[dict], number: int) -> None:
    """Write ``rows`` (PREDICTIONS rows) as part ``number`` of a run in progress."""
    table = schema.from_rows(rows, schema.PREDICTIONS, str(paths.parts))
    write_parquet_atomic(paths.parts / f"part-{number:06d}.parquet", table, schema.PREDICTIONS)


def merge_run(paths: RunPaths, run_settings: dict) -> pa.Table:
    """Fold the parts into ``RUN.parquet`` (atomic; settings in its metadata) and remove them."""
    table = load_predictions(paths.table.parent.parent, paths.table.stem)
    table = table.replace_schema_metadata({SETTINGS_KEY: json.dumps(run_settings, sort_keys=True).encode()})
    with atomic_path(paths.table) as tmp:
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
    for part in paths.part_files():
        part.unlink()
    if paths.parts.exists():
        paths.parts.rmdir()
    return table
