"""The one reader and writer of pipeline runs: ``WS/predictions/RUN.parquet`` (:data:`schema.PREDICTIONS`).

It owns every file of a run: the object predictions ``RUN.parquet`` and their parts, the settings
``RUN.json`` (:func:`start_run` checks a resumed run's settings and writes them, :func:`finish_run` adds the
run's statistics and merges), the writer's lock ``.RUN.lock`` (:func:`run_lock`) and the action top-k file
``RUN.actions.parquet`` (:attr:`RunPaths.actions`, :data:`schema.ACTION_PREDICTIONS`; never a run itself).
Readers that want "the predictions" take :func:`latest_predictions`.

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
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.workspace import (
    Workspace,
    atomic_path,
    held_lock,
    read_parquet,
    write_json_atomic,
    write_parquet_atomic,
)

SETTINGS_KEY = b"v2c.run"
"""Parquet metadata key of the run's settings (also in ``RUN.json``)."""


ACTIONS_SUFFIX = ".actions.parquet"
"""``RUN.actions.parquet``: a run's action top-k (:data:`schema.ACTION_PREDICTIONS`), not object predictions."""


class RunError(V2CError, RuntimeError):
    """A run name, file or its parts cannot be used."""


class RunSettingsError(RunError):
    """A run exists with other settings than those it is resumed with."""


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

    @property
    def actions(self) -> Path:
        """``RUN.actions.parquet``: the run's action top-k (written by ``v2c predict --action CHECKPOINT``)."""
        return self.table.with_name(self.table.stem + ACTIONS_SUFFIX)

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
    names = {p.stem for p in ws.predictions_dir.glob("*.parquet") if not p.name.endswith(ACTIONS_SUFFIX)}
    names |= {p.name[1 : -len(".parts")] for p in ws.predictions_dir.glob(".*.parts") if p.is_dir()}
    infos = [info for name in sorted(names) if (info := run_info(ws, name)) is not None]
    return sorted(infos, key=lambda info: (info.modified, info.name))


def latest_run(workspace: str | os.PathLike | Workspace) -> RunInfo | None:
    """The run changed last (a run in progress included), or None before any prediction."""
    runs = list_runs(workspace)
    return runs[-1] if runs else None


def latest_predictions(workspace: str | os.PathLike | Workspace) -> tuple[RunInfo, pa.Table] | None:
    """The newest object-predictions run and its rows: :func:`latest_run` (finished or in progress, a run
    in progress read with its part files, the latest row of a clip winning) through :func:`load_predictions`,
    checked against :data:`schema.PREDICTIONS`. Never an actions file (``RUN.actions.parquet``) nor any other
    Parquet of ``predictions/``. None before any prediction. This is how other stages (the review queue's
    proposals, agreement, learn) read "the predictions" of a workspace.
    """
    ws = _workspace(workspace)
    info = latest_run(ws)
    return None if info is None else (info, load_predictions(ws, info.name))


def load_predictions(workspace: str | os.PathLike | Workspace, run: str, columns: list[str] | None = None) -> pa.Table:
    """The rows of ``run`` so far, sorted by clip id: ``RUN.parquet`` plus the parts of a run in progress
    (the latest row of a clip wins). Empty when the run does not exist. ``columns`` (``clip_id`` is always
    read) reads only those: the full rows of a 150,000-clip run cost seconds, six columns a fraction."""
    if columns is not None and "clip_id" not in columns:
        columns = ["clip_id", *columns]
    paths = RunPaths.of(_workspace(workspace), run)
    return _latest(_stored(paths, columns))


def _stored(paths: RunPaths, columns: list[str] | None = None) -> list[pa.Table]:
    """The run's merged file (empty when absent) and its parts, oldest first, each checked on read."""
    tables = [read_parquet(paths.table, schema.PREDICTIONS, columns)]
    return tables + [read_parquet(part, schema.PREDICTIONS, columns) for part in paths.part_files()]


def _latest(tables: list[pa.Table]) -> pa.Table:
    """``tables`` (oldest first) as one, the latest row of each clip, sorted by clip id."""
    table = pa.concat_tables(tables)
    if not table.num_rows:
        return table
    last = {clip_id: i for i, clip_id in enumerate(table["clip_id"].to_pylist())}
    return table.take(schema.to_array(sorted(last.values()), pa.int64())).sort_by("clip_id")  # to_array: no pandas


def run_of_file(path: str | os.PathLike) -> tuple[Workspace, str] | None:
    """``(workspace, run)`` when ``path`` is ``WS/predictions/RUN.parquet`` of a workspace, else None."""
    path = Path(path).resolve()
    if path.suffix != ".parquet" or path.parent.name != "predictions" or path.name.endswith(ACTIONS_SUFFIX):
        return None
    ws = Workspace.at(path)  # WS/predictions/FILE -> WS
    return None if ws is None else (ws, path.stem)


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


@contextmanager
def run_lock(paths: RunPaths, command: str = "v2c predict") -> Iterator[None]:
    """Hold the writer's lock of one run (``.RUN.lock``); raise :class:`WorkspaceLocked` at once when another
    process holds it. Other runs of the workspace stay writable."""
    paths.parts.parent.mkdir(parents=True, exist_ok=True)
    with held_lock(paths.lock, f"{paths.table}: another `{command} --run {paths.table.stem}` is writing it"):
        yield


def start_run(paths: RunPaths, run_settings: dict, identity: Iterable[str]) -> None:
    """Write ``RUN.json`` for a run that starts or resumes (under :func:`run_lock`). A run that exists keeps
    its identity: :class:`RunSettingsError` names the ``identity`` keys whose value differs."""
    if paths.settings.is_file():
        stored = load_run_settings(paths.table.parent.parent, paths.table.stem) or {}
        as_stored = json.loads(json.dumps(run_settings))  # tuples as lists, as read back
        mismatched = sorted(k for k in identity if stored.get(k) != as_stored.get(k))
        if mismatched:
            raise RunSettingsError(
                f"run {paths.table.stem!r} ({paths.settings}) was made with other settings ({', '.join(mismatched)}); "
                f"resume it with the same options or start another --run"
            )
    write_json_atomic(paths.settings, run_settings)


def finish_run(paths: RunPaths, run_settings: dict, stats: dict | None = None, rows: list[dict] = ()) -> pa.Table:
    """End a run: ``RUN.json`` gets ``stats`` (the run's counts and times) added while :func:`merge_run` merges,
    with the last ``rows`` (PREDICTIONS rows not written as a part). The two files do not depend on each other
    (the settings in both are the run's, checked at its start): written at once, their syncs overlap."""
    import threading

    failed: list[BaseException] = []

    def settings() -> None:
        try:
            write_json_atomic(paths.settings, {**run_settings, **(stats or {})})
        except BaseException as err:  # noqa: BLE001 - raised below, in the caller's thread
            failed.append(err)

    writer = threading.Thread(target=settings, name="v2c-run-settings")
    writer.start()
    try:
        table = merge_run(paths, run_settings, rows)
    finally:
        writer.join()
    if failed:
        raise failed[0]
    return table


def write_part(paths: RunPaths, rows: list[dict], number: int) -> None:
    """Write ``rows`` (PREDICTIONS rows) as part ``number`` of a run in progress."""
    table = schema.from_rows(rows, schema.PREDICTIONS, str(paths.parts))
    write_parquet_atomic(paths.parts / f"part-{number:06d}.parquet", table, schema.PREDICTIONS)


def merge_run(paths: RunPaths, run_settings: dict, rows: list[dict] = ()) -> pa.Table:
    """Fold the parts, and ``rows`` (the run's last PREDICTIONS rows, newer than any part), into ``RUN.parquet``
    (atomic; settings in its metadata) and remove the parts.

    The last rows of a run go straight into the merged file instead of a part that would be written, synced
    and read back at once: until the merged file replaces them, the parts hold every row but those, which a
    run killed meanwhile analyses again when it is resumed, as it would any clip after its last part.
    """
    tables = _stored(paths)
    if rows:
        tables.append(schema.from_rows(list(rows), schema.PREDICTIONS, str(paths.table)))
    table = _latest(tables)
    table = table.replace_schema_metadata({SETTINGS_KEY: json.dumps(run_settings, sort_keys=True).encode()})
    with atomic_path(paths.table) as tmp:
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
    for part in paths.part_files():
        part.unlink()
    if paths.parts.exists():
        paths.parts.rmdir()
    return table
