"""Opening, locking and writing a workspace: one folder that holds a dataset in progress.

Layout (see DESIGN.md)::

    WS/workspace.json            name, schema version, sources, mapping profile
    WS/clips.parquet             one row per clip (schema.CLIPS)
    WS/rejected.parquet          unusable input entries with their reason (schema.REJECTED)
    WS/predictions/RUN.parquet   one file per pipeline run
    WS/review.sqlite             the review journal
    WS/media/                    what the review UI may serve, nothing else
    WS/exports/NAME/             evaluation-ready datasets
    WS/reports/                  build / ingest reports (JSON)

Paths stored in tables (``video_path``) are relative to the workspace root when the file is inside it and
absolute otherwise (:meth:`Workspace.stored_path`), so a workspace can be moved or copied whole; only
:meth:`Workspace.resolve_video` turns them back into files. ``workspace.json`` says so with
``"paths": "workspace"``; a workspace written before that rule (relative paths meant relative to the
folder the build ran in) is read where its paths resolve, and otherwise gets an error naming the fix
(``v2c doctor WS --fix-paths``, or a rebuild).

Every write is atomic (temp file in the same folder, fsync, rename), so a reader never sees a half
file. Writers take an exclusive lock on ``WS/.lock``; a second writer gets :class:`WorkspaceLocked`
at once instead of waiting or interleaving.

>>> import tempfile
>>> ws = Workspace.create(tempfile.mkdtemp())
>>> ws.load_clips().num_rows
0
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from v2c_data import _vocabulary
from v2c_data.errors import V2CError

if TYPE_CHECKING:
    import pyarrow as pa

# pyarrow (~0.1 s with numpy), its Parquet module and the schemas are imported where a table is read or written,
# not with this module: `v2c ingest` creates and locks its workspace and starts its workers before it needs one.


class WorkspaceError(V2CError, RuntimeError):
    """A workspace cannot be opened or written."""


class WorkspaceLocked(WorkspaceError):
    """Another process is writing this workspace."""


PATH_RULE = "workspace"
"""``workspace.json``'s ``paths``: stored paths are relative to the workspace root when inside it."""


def resolve_under(stored: str | os.PathLike, root: Path) -> Path:
    """``stored`` as a file: an absolute path as is, a relative one under ``root``."""
    path = Path(stored)
    return path if path.is_absolute() else Path(root) / path


def relative_or_absolute(path: str | os.PathLike, root: Path) -> str:
    """How a table stores ``path``: POSIX and relative to ``root`` when inside it, else absolute.

    >>> root = Path("/data/ws")
    >>> relative_or_absolute("/data/ws/sources/1.webm", root), relative_or_absolute("/x/1.webm", root)
    ('sources/1.webm', '/x/1.webm')
    """
    absolute, root = Path(path).resolve(), Path(root).resolve()
    return absolute.relative_to(root).as_posix() if absolute.is_relative_to(root) else str(absolute)


def current_umask() -> int:
    """The process's umask (read from /proc where it can be, so that it is never changed, even briefly)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """The mode a new file (0o666) or folder (0o777) gets under the umask: 0o644 / 0o755 under 022.
    Temp files and folders start at 0o600 / 0o700; atomic writes give them this mode before the rename, so
    a team can read a shared workspace."""
    return (0o777 if directory else 0o666) & ~current_umask()


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temp path beside ``path``; on success fsync it and rename it over ``path``. The file gets the
    umask's mode (:func:`default_mode`, 0o644 under 022), not the temp file's 0o600."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.chmod(tmp_path, default_mode())
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    finally:
        tmp_path.unlink(missing_ok=True)


@contextlib.contextmanager
def held_lock(path: Path, message: str) -> Iterator[None]:
    """Hold the lock file ``path`` (an advisory ``flock`` of the whole file, as the ``filelock`` package takes
    it, so either sees the other); raise :class:`WorkspaceLocked` with ``message`` at once if another process
    holds it. The file stays in place. Where ``flock`` is missing or the filesystem refuses it, ``filelock``
    itself takes the lock (its import, ~0.01-0.04 s, is then paid)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        fcntl = None
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644) if fcntl is not None else None
    try:
        if fd is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError as err:
                raise WorkspaceLocked(message) from err
            except OSError:  # no flock on this filesystem (ENOSYS, ENOLCK, ...): filelock's own fallbacks
                os.close(fd)
                fd = None
        if fd is None:
            import filelock

            lock = filelock.FileLock(str(path), timeout=0)
            try:
                lock.acquire()
            except filelock.Timeout as err:
                raise WorkspaceLocked(message) from err
            try:
                yield
            finally:
                lock.release()
            return
        yield
    finally:
        if fd is not None:
            os.close(fd)  # closing the descriptor ends its flock


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: Path, obj: object) -> None:
    """Write ``obj`` as indented, key-sorted JSON atomically."""
    write_bytes_atomic(path, (json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False) + "\n").encode())


def write_parquet_atomic(path: Path, table: pa.Table, table_schema: pa.Schema) -> None:
    """Validate ``table`` against ``table_schema`` and write it atomically (deterministic bytes)."""
    import pyarrow.parquet as pq

    from v2c_data import schema

    table = schema.validate(table, table_schema, str(path))
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", row_group_size=64_000, write_page_checksum=True)


def exchange_paths(a: Path, b: Path) -> bool:
    """Swap two existing paths (folders) in one atomic step: Linux ``renameat2(RENAME_EXCHANGE)``.

    Returns False, touching nothing, where the system or the filesystem cannot (then the caller renames in two
    steps); raises OSError for any other failure.
    """
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # not glibc / not Linux
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def read_parquet(path: Path, table_schema: pa.Schema, columns: list[str] | None = None) -> pa.Table:
    """Read ``path`` and check it against ``table_schema``; a missing file is an empty table.

    ``columns`` reads only those columns of the schema (checked against their part of it): a wide table's
    few columns cost a fraction of its rows. Pages written with checksums (every table written here) are
    verified, so a changed byte is an error.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from v2c_data import schema

    path = Path(path)
    if columns is not None:
        unknown = [c for c in columns if c not in table_schema.names]
        if unknown:
            raise WorkspaceError(f"{path}: no columns {unknown} in this table's schema")
        table_schema = pa.schema([table_schema.field(c) for c in columns])
    if not path.exists():
        return schema.empty(table_schema)
    try:  # ParquetFile, not pq.read_table: the dataset layer behind read_table imports pandas (~0.4 s a process)
        file = pq.ParquetFile(path, page_checksum_verification=True)
        absent = [c for c in columns or () if c not in file.schema_arrow.names]
        if absent:
            raise pa.ArrowInvalid(f"no columns {absent} in the file")
        table = file.read(columns=columns)
    except (pa.ArrowInvalid, OSError, UnicodeDecodeError) as err:  # a damaged footer can hold undecodable names
        raise WorkspaceError(f"{path}: not a readable Parquet file ({err})") from err
    return schema.validate(table, table_schema, str(path))


class Workspace:
    """A dataset in progress on disk. Create with :meth:`create`, open with :meth:`open`.

    This object only knows paths and how to read and write tables safely; each stage (ssv2, ingest,
    pipeline, review, export) owns its own logic.
    """

    def __init__(self, root: Path):
        self.root = Path(root).resolve()

    # ---- paths ---------------------------------------------------------------------------------
    @property
    def meta_path(self) -> Path:
        return self.root / "workspace.json"

    @property
    def clips_path(self) -> Path:
        return self.root / "clips.parquet"

    @property
    def rejected_path(self) -> Path:
        return self.root / "rejected.parquet"

    @property
    def predictions_dir(self) -> Path:
        return self.root / "predictions"

    @property
    def review_db_path(self) -> Path:
        return self.root / "review.sqlite"

    @property
    def media_dir(self) -> Path:
        return self.root / "media"

    @property
    def exports_dir(self) -> Path:
        return self.root / "exports"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    @property
    def sources_dir(self) -> Path:
        return self.root / "sources"

    def clip_media_dir(self, clip_id: str) -> Path:
        """``WS/media/<source>/<id>/``: where a clip's playable video, keyframes and crops go."""
        source, _, key = clip_id.partition(":")
        if not key or "/" in key or "\\" in key or key in {".", ".."} or source not in _vocabulary.SOURCES:
            raise WorkspaceError(f"clip id {clip_id!r} is not of the form ssv2:<id> or self:<hash>")
        return self.media_dir / source / key

    # ---- life cycle ----------------------------------------------------------------------------
    @classmethod
    def create(cls, root: str | os.PathLike, name: str | None = None) -> Workspace:
        """Open ``root`` as a workspace, creating the folder and ``workspace.json`` if needed."""
        ws = cls(Path(root))
        ws.root.mkdir(parents=True, exist_ok=True)
        if not ws.meta_path.exists():
            write_json_atomic(
                ws.meta_path,
                {"name": name or ws.root.name, "schema_version": _vocabulary.SCHEMA_VERSION, "sources": {},
                 "paths": PATH_RULE},
            )  # fmt: skip
        return ws.open(ws.root)

    @classmethod
    def open(cls, root: str | os.PathLike) -> Workspace:
        """Open an existing workspace; raise :class:`WorkspaceError` naming the folder if it is not one."""
        ws = cls(Path(root))
        if not ws.meta_path.is_file():
            raise WorkspaceError(
                f"{ws.root}: not a v2c workspace (no workspace.json); create one with `v2c ssv2 build` "
                f"or `v2c ingest`, or `v2c sample {root}`"
            )
        meta = ws.load_meta()
        version = meta.get("schema_version")
        if version != _vocabulary.SCHEMA_VERSION:
            raise WorkspaceError(
                f"{ws.meta_path}: schema version {version!r}, this v2c reads version {_vocabulary.SCHEMA_VERSION}"
            )
        return ws

    @classmethod
    def at(cls, path: str | os.PathLike, *, holding: bool = True) -> Workspace | None:
        """Which workspace is this folder: the one rule. ``path`` itself when it is a workspace (has
        ``workspace.json``); with ``holding`` also the workspace that holds ``path`` at one of its own places,
        ``WS/exports/NAME`` (an export) or ``WS/predictions/FILE`` (a run's file); None otherwise (an export
        moved out of its workspace, any other folder). A workspace found is opened, so a wrong schema
        version is a :class:`WorkspaceError`.

        >>> import tempfile
        >>> ws = Workspace.create(tempfile.mkdtemp())
        >>> Workspace.at(ws.root).root == ws.root, Workspace.at(ws.exports_dir / "v1").root == ws.root
        (True, True)
        >>> Workspace.at(ws.exports_dir / "v1", holding=False), Workspace.at(ws.root / "media")
        (None, None)
        """
        path = Path(path)
        if (path / "workspace.json").is_file():
            return cls.open(path)
        path = path.resolve()
        if holding and path.parent.name in ("exports", "predictions"):
            root = path.parent.parent
            if (root / "workspace.json").is_file():
                return cls.open(root)
        return None

    def load_meta(self) -> dict:
        try:
            return json.loads(self.meta_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise WorkspaceError(f"{self.meta_path}: unreadable ({err})") from err

    def update_meta(self, **fields: object) -> None:
        """Merge ``fields`` into ``workspace.json`` (atomic)."""
        meta = self.load_meta()
        meta.update(fields)
        write_json_atomic(self.meta_path, meta)

    @contextlib.contextmanager
    def lock(self, what: str = "write") -> Iterator[None]:
        """Hold the workspace's writer lock; raise :class:`WorkspaceLocked` at once if another holds it."""
        message = (f"{self.root}: another v2c process is writing this workspace (lock {self.root / '.lock'}); "
                   f"wait for it to finish and retry the {what}")  # fmt: skip
        with held_lock(self.root / ".lock", message):
            yield

    # ---- stored paths --------------------------------------------------------------------------
    @property
    def legacy_paths(self) -> bool:
        """Whether this workspace was written before the workspace-relative path rule."""
        return self.load_meta().get("paths") != PATH_RULE

    def stored_path(self, path: str | os.PathLike) -> str:
        """How a table stores ``path`` (a file named relative to the current folder, or absolute)."""
        return relative_or_absolute(path, self.root)

    def resolve_video(self, row: dict | str | None, video_root: str | os.PathLike | None = None) -> Path | None:
        """The video file of a clip row (or of a stored ``video_path``); None when it has none.

        A relative path is under ``video_root`` when given (the override for videos kept elsewhere), else
        under the workspace root. The file may be missing (the caller reports that). In a workspace written
        with the old path rule a relative path that is not under the root raises :class:`WorkspaceError`
        saying how to fix it.
        """
        stored = row.get("video_path") if isinstance(row, dict) else row
        if not stored:
            return None
        if video_root is not None:
            return resolve_under(stored, Path(video_root))
        path = resolve_under(stored, self.root)
        if not Path(stored).is_absolute() and not path.exists() and self.legacy_paths:
            raise WorkspaceError(
                f"{self.clips_path}: video_path {stored!r} is not under the workspace; it was written by an "
                f"older v2c, which stored paths relative to the folder the build ran in. Fix it with "
                f"`v2c doctor {self.root} --fix-paths` (run from that folder), or rebuild the workspace"
            )
        return path

    def check_paths(self) -> dict:
        """How the clips' ``video_path`` values resolve: counts, and the first few that find no file."""
        legacy = self.legacy_paths
        rule = "old (relative to the build's folder)" if legacy else "relative inside the workspace, else absolute"
        counts = {"rule": rule, "clips": 0, "no_video": 0, "found": 0, "missing": 0, "relative": 0, "absolute": 0,
                  "examples": []}  # fmt: skip
        for stored in self.load_clips()["video_path"].to_pylist():
            counts["clips"] += 1
            if stored:
                counts["absolute" if Path(stored).is_absolute() else "relative"] += 1
            if not stored:
                counts["no_video"] += 1
            elif resolve_under(stored, self.root).exists():
                counts["found"] += 1
            else:
                counts["missing"] += 1
                if len(counts["examples"]) < 3:
                    counts["examples"].append(stored)
        return counts

    def fix_paths(self, search: list[Path] | None = None) -> dict:
        """Rewrite every ``video_path`` by the current rule and mark the workspace; return counts.

        A relative path that is not under the root is looked for under each of ``search`` (default: the
        current folder), then as the part of it after the workspace folder's own name
        (``demo-workspace/sources/x.webm`` -> ``sources/x.webm``). Paths found nowhere are left as they are
        and counted as ``missing``.
        """
        import pyarrow as pa

        search = [Path.cwd()] if search is None else [Path(p) for p in search]
        with self.lock("path fix"):
            clips = self.load_clips()
            counts = {"clips": clips.num_rows, "unchanged": 0, "rewritten": 0, "missing": 0, "no_video": 0}
            fixed: list[str | None] = []
            for stored in clips["video_path"].to_pylist():
                if not stored:
                    counts["no_video"] += 1
                    fixed.append(stored)
                    continue
                found = self._find(stored, search)
                new = self.stored_path(found) if found is not None else stored
                counts["missing" if found is None else "unchanged" if new == stored else "rewritten"] += 1
                fixed.append(new)
            if counts["rewritten"]:
                index = clips.schema.get_field_index("video_path")
                self.write_clips(clips.set_column(index, "video_path", pa.array(fixed, pa.string())))
            self.update_meta(paths=PATH_RULE)
        return counts

    def _find(self, stored: str, search: list[Path]) -> Path | None:
        path = Path(stored)
        if path.is_absolute():
            return path if path.exists() else None
        candidates = [self.root / path, *(base / path for base in search)]
        parts = path.parts
        if self.root.name in parts:
            candidates.append(self.root.joinpath(*parts[parts.index(self.root.name) + 1 :]))
        return next((c.resolve() for c in candidates if c.exists()), None)

    # ---- tables --------------------------------------------------------------------------------
    def load_clips(self) -> pa.Table:
        from v2c_data import schema

        return read_parquet(self.clips_path, schema.CLIPS)

    def load_rejected(self) -> pa.Table:
        from v2c_data import schema

        return read_parquet(self.rejected_path, schema.REJECTED)

    def write_clips(self, clips: pa.Table) -> None:
        """Replace ``clips.parquet`` with ``clips``, in the given order (equal inputs give equal bytes)."""
        from v2c_data import schema

        write_parquet_atomic(self.clips_path, clips, schema.CLIPS)

    def replace_clips(self, new: pa.Table, *, drop_source: str | None = None) -> pa.Table:
        """Upsert ``new`` rows by clip id; with ``drop_source`` every row of that source is removed first.

        Kept rows stay in their order and ``new`` rows follow in theirs, so the same history of writes
        gives the same file. Returns the table written.
        """
        import pyarrow as pa
        import pyarrow.compute as pc  # here, not at load: ~0.1 s to import, and most commands never filter

        from v2c_data import schema

        current = self.load_clips()
        if drop_source is not None:
            current = current.filter(pc.not_equal(current["source"], schema.scalar(drop_source, pa.string())))
        new = schema.validate(new, schema.CLIPS, "new clips")
        keep = pc.invert(pc.is_in(current["clip_id"], value_set=new["clip_id"]))
        kept = current.filter(keep)
        merged = pa.concat_tables([kept, new])
        self.write_clips(merged)
        if self.legacy_paths and all(Path(p).is_absolute() or (self.root / p).exists()
                                     for p in kept["video_path"].drop_null().to_pylist()):  # fmt: skip
            self.update_meta(paths=PATH_RULE)  # every row left follows the rule now: a rebuild fixes the paths
        return merged

    def update_clips(self, rows: list[dict], where: str = "updated clips") -> None:
        """Replace the clips of ``rows`` (by id) where they stand, keeping the table's row order."""
        import pyarrow as pa
        import pyarrow.compute as pc  # here, not at load: ~0.1 s to import, and most commands never filter

        from v2c_data import schema

        current = self.load_clips()
        new = schema.from_rows(rows, schema.CLIPS, where)
        unknown = pc.invert(pc.is_in(new["clip_id"], value_set=current["clip_id"]))
        if pc.any(unknown).as_py():
            raise WorkspaceError(f"{self.clips_path}: {where}: no clip {new['clip_id'].filter(unknown)[0]}")
        keep = pc.invert(pc.is_in(current["clip_id"], value_set=new["clip_id"]))
        kept = current.filter(keep).append_column("_position", pc.indices_nonzero(keep))
        position = pc.index_in(new["clip_id"], value_set=current["clip_id"]).cast(pa.uint64())
        merged = pa.concat_tables([kept, new.append_column("_position", position)])
        self.write_clips(merged.sort_by("_position").drop_columns(["_position"]))

    def replace_rejected(
        self,
        source: str,
        rows: pa.Table,
        *,
        source_file: str | None = None,
        source_files: list[str] | None = None,
    ) -> None:
        """Replace the rejections of ``source`` (optionally only those of ``source_file``, or of any of
        ``source_files``) with ``rows``."""
        import pyarrow as pa
        import pyarrow.compute as pc  # here, not at load: ~0.1 s to import, and most commands never filter

        from v2c_data import schema

        current = self.load_rejected()  # Python values given to compute as pyarrow's (schema.scalar: no pandas)
        mask = pc.equal(current["source"], schema.scalar(source, pa.string()))
        if source_file is not None:
            mask = pc.and_(mask, pc.equal(current["source_file"], schema.scalar(source_file, pa.string())))
        if source_files is not None:
            listed = pc.is_in(current["source_file"], value_set=schema.to_array(source_files, pa.string()))
            mask = pc.and_(mask, listed)
        kept = current.filter(pc.invert(pc.fill_null(mask, schema.scalar(False, pa.bool_()))))
        rows = schema.validate(rows, schema.REJECTED, "rejected rows")
        merged = pa.concat_tables([kept, rows]).sort_by(
            [("source", "ascending"), ("source_file", "ascending"), ("entry_index", "ascending")]
        )
        write_parquet_atomic(self.rejected_path, merged, schema.REJECTED)

    def write_report(self, name: str, report: dict) -> Path:
        path = self.reports_dir / f"{name}.json"
        write_json_atomic(path, report)
        return path
