"""The export format, read and written in one place: an export folder's files, its manifest, its splits.

An export folder (``WS/exports/NAME/``, or anywhere it was copied to) holds::

    train.parquet  test.parquet  test_novel.parquet  self.parquet   one row per clip (schema.EXPORT)
    README.md      the dataset card
    counts.png     the counts as a bar chart
    manifest.json  {"name", "created_at", "schema_version", "rows": {split: n},
                    "files": {file: {"sha256", "size"[, "rows"]}}}

:func:`write_manifest` writes the manifest, :func:`read_manifest` parses it, :func:`load_export` reads one
split (checksum verified), :func:`read_export` all of them, :func:`data_files` gives the split files for
``datasets.load_dataset("parquet", data_files=...)``, :func:`previous_export` finds the export made before
another, and :func:`workspace_of_export` the workspace an export belongs to. :mod:`v2c_data.export` (which
writes exports) and :mod:`v2c_data.export_diff` (which compares them) both build on this module; it
imports neither.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
from pathlib import Path

import pyarrow as pa

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.workspace import Workspace, read_parquet, write_json_atomic

CHART_NAME = "counts.png"
CARD_NAME = "README.md"
MANIFEST_NAME = "manifest.json"


class ExportError(V2CError, RuntimeError):
    """An export cannot be written or read (bad name, existing folder, checksum mismatch...)."""


def sha256_of(path: Path) -> str:
    """The hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def is_export(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an export folder (has a ``manifest.json``)."""
    return (Path(path) / MANIFEST_NAME).is_file()


def write_manifest(folder: Path, name: str, rows: dict[str, int], created_at: str | None = None) -> dict:
    """Write ``folder/manifest.json``: sha256 and size of every split file, chart and card there, rows per split."""
    created_at = created_at or dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    files: dict[str, dict] = {}
    for file_name in [*(f"{split}.parquet" for split in rows), CHART_NAME, CARD_NAME]:
        path = Path(folder) / file_name
        if path.is_file():
            split_rows = {"rows": rows[path.stem]} if path.suffix == ".parquet" else {}
            files[file_name] = {**split_rows, "sha256": sha256_of(path), "size": path.stat().st_size}
    manifest = {"name": name, "created_at": created_at, "schema_version": schema.SCHEMA_VERSION, "rows": rows,
                "files": files}  # fmt: skip
    write_json_atomic(Path(folder) / MANIFEST_NAME, manifest)
    return manifest


def read_manifest(path: str | os.PathLike) -> dict:
    """The parsed ``manifest.json`` of export folder ``path``; :class:`ExportError` naming the file when the
    folder has none or it is not a manifest (an object with ``rows`` and ``files``)."""
    path = Path(path)
    file = path / MANIFEST_NAME
    if not file.is_file():
        raise ExportError(f"{path}: not an export folder (no {MANIFEST_NAME}); write one with `v2c export`")
    try:
        manifest = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ExportError(f"{file}: not a readable export manifest ({err})") from err
    if not isinstance(manifest, dict) or not all(isinstance(manifest.get(k), dict) for k in ("rows", "files")):
        raise ExportError(f"{file}: not an export manifest (expected an object with 'rows' and 'files')")
    return manifest


def data_files(path: str | os.PathLike) -> dict[str, str]:
    """``{split: file}`` of an export's splits that have rows, for ``datasets.load_dataset("parquet", ...)``."""
    path = Path(path)
    rows = read_manifest(path)["rows"]
    return {split: str(path / f"{split}.parquet") for split in schema.EXPORT_SPLITS if rows.get(split)}


def load_export(path: str | os.PathLike, split: str, *, verify: bool = True) -> pa.Table:
    """Read one split of an export folder (schema.EXPORT): the one reader of exports.

    The file's sha256 is checked against the manifest (``verify``), so a changed, truncated or missing file
    is an :class:`ExportError` naming it; the schema is checked either way.
    """
    path = Path(path)
    if split not in schema.EXPORT_SPLITS:
        raise ExportError(f"{path}: split {split!r} is not one of {', '.join(schema.EXPORT_SPLITS)}")
    file = path / f"{split}.parquet"
    manifest = read_manifest(path)
    if not file.is_file():
        raise ExportError(f"{file}: missing from the export (the manifest lists {sorted(manifest['files'])})")
    if verify:
        expected = manifest["files"].get(file.name, {}).get("sha256")
        if expected is None:
            raise ExportError(f"{path / MANIFEST_NAME}: no checksum for {file.name}")
        found = sha256_of(file)
        if found != expected:
            raise ExportError(f"{file}: changed since it was exported (sha256 {found[:12]}..., the manifest "
                              f"says {expected[:12]}...); export again with `v2c export --force`")  # fmt: skip
    return read_parquet(file, schema.EXPORT)


def export_splits(path: str | os.PathLike) -> tuple[str, ...]:
    """The splits whose file the export's manifest lists, in :data:`schema.EXPORT_SPLITS` order."""
    files = read_manifest(path)["files"]
    return tuple(split for split in schema.EXPORT_SPLITS if f"{split}.parquet" in files)


def read_export(path: str | os.PathLike) -> pa.Table:
    """Every row of an export folder (all its splits, checksums verified), :data:`schema.EXPORT`."""
    tables = [load_export(path, split) for split in export_splits(path)]
    return pa.concat_tables(tables) if tables else schema.empty(schema.EXPORT)


def previous_export(ws: Workspace, name: str) -> Path | None:
    """The newest export of ``ws`` other than ``name`` (by its manifest's created_at, then folder time);
    folders whose manifest cannot be read are passed over."""
    found = []
    for folder in ws.exports_dir.glob("*") if ws.exports_dir.is_dir() else []:
        if folder.name == name or folder.name.startswith(".") or not is_export(folder):
            continue
        try:
            created = read_manifest(folder).get("created_at", "")
        except ExportError:
            continue
        found.append((str(created), folder.stat().st_mtime_ns, folder))
    return max(found)[2] if found else None


def workspace_of_export(path: str | os.PathLike) -> Workspace | None:
    """The workspace of an export folder (``WS/exports/NAME`` -> ``WS``, :meth:`Workspace.at`), or None when
    it was moved out."""
    ws = Workspace.at(path)
    return ws if ws is not None and not (Path(path) / "workspace.json").is_file() else None
