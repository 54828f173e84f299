"""Self-recorded videos: a folder of demonstrations recorded by the user -> clips of source ``self``.

The source is any folder; every file under it (recursively) whose name ends in .mp4, .mov, .m4v, .webm,
.mkv or .avi (any case) is one recording. Labels are optional and come in a sidecar file that maps a
file name (relative to the folder, or the bare name when that is unique) to a command. A CSV sidecar
contains lines like::

    file,command
    kitchen/pick_spoon_01.mp4,pick the spoon
    put_03.MOV,put a red apple into the bowl

or, with the parts in columns, ``file,action,object,preposition,target`` (``put_03.MOV,put,apple,into,bowl``).
A JSON sidecar is an object ``{"put_03.MOV": "put apple into bowl", ...}`` (values may also be objects with
``action``/``object``/``preposition``/``target``) or a list of objects with a ``file`` key.

Each new file is hashed (the clip id is ``self:`` + the first 16 hex digits of its sha256, so a copy under
another name is a duplicate), decoded once in a worker process under a timeout (probe, keyframes, a
browser-playable copy and a thumbnail under ``WS/media/self/<hash>/``), and becomes one row of
``clips.parquet``: split ``self`` when labelled, ``unlabelled`` when not (label it in the review UI).

The playable copy (:func:`v2c_data.video.playable_policy`) is the file itself, hard-linked, when a browser
plays it as it is (H.264/AV1 in an MP4 with its index at the front, VP8/VP9/AV1 in WebM, one video
stream); the same video packets remuxed into a new MP4 (index at the front) or WebM when only the
container is in the way (phone MP4s with the index at the end, audio tracks, MKV); and otherwise (HEVC
from iPhones, MPEG-4 Part 2, MJPEG, 10-bit) an H.264 MP4 transcoded at ``fps`` and ``height`` px (240 by
default, like SSv2; ``height=None``, ``--height source``, keeps the source's). Kept and remuxed copies keep
every frame at the source's rate and size: nothing is re-encoded.
Every file found lands in exactly one count of ``WS/reports/ingest.json``: ingested, duplicates, skipped
(already ingested from the same path) or rejected (also in ``rejected.parquet`` with its reason).
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from v2c_data.errors import V2CError
from v2c_data.objects import OTHER_SET
from v2c_data.pipeline.keyframes import (  # scan_recording: here before, its worker imports only keyframes
    DEFAULT_TAU,
    DEFAULT_TOP_M,
    VideoScan,
    scan_new_recording,
)
from v2c_data.run import Executor, default_jobs, map_items, progress_bar
from v2c_data.video_files import DEFAULT_MEDIA_HEIGHT, VIDEO_SUFFIXES, playable_policy, sha256_file
from v2c_data.workspace import Workspace

# The main process of `v2c ingest` never imports PyAV or OpenCV (v2c_data.video): it lists and hashes the files
# and starts the workers, which decode; the workers' results (VideoInfo) and the copy policy come from
# v2c_data.video_files. pyarrow is needed only to write the rows or to read an earlier clips.parquet, rich only
# for the progress bar, the label grammar only for a sidecar's labels.

SOURCE = "self"
FLUSH_EVERY = 20  # rows; clips.parquet is rewritten at most this often, so a crash loses little work
LABEL_FILE_COLUMNS = ("file", "filename", "video", "path")


class LabelError(V2CError, ValueError):
    """A label sidecar row that cannot be turned into a command; ``field`` names the bad column."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class LabelRow:
    """One sidecar row: where it was (``line``: 1-based line, ``entry``: 0-based entry), file and fields."""

    line: int | None
    entry: int
    file: str
    fields: dict


@dataclass(frozen=True)
class BadLabel:
    """A sidecar row that was not used, with its position, reason and explanation."""

    line: int | None
    entry: int
    file: str | None
    field: str | None
    reason: str
    detail: str


# ---- labels ----------------------------------------------------------------------------------------
def label_to_columns(fields: dict) -> dict:
    """The label columns of ``clips.parquet`` for one sidecar entry (``command``, or action/object/...).

    >>> label_to_columns({"command": "put a red apple into the bowl"})["command"]
    'put apple into bowl'
    >>> label_to_columns({"action": "pick", "object": "Water Bottle"})["object"]
    'bottle'
    >>> label_to_columns({"action": "fly", "object": "kite"})
    Traceback (most recent call last):
    ...
    v2c_data.ingest.LabelError: action 'fly' is not one of the ten primitives (touch, pick, ...)
    """
    from v2c_data.commands import CommandError, from_fields, parse_command  # the label grammar: here, not at import
    from v2c_data.objects import clip_object_set

    fields = {str(k).strip().lower(): ("" if v is None else str(v).strip()) for k, v in fields.items()}
    try:
        if fields.get("command"):
            parsed = parse_command(fields["command"])
            texts = (parsed.object, parsed.target)
            command = from_fields(parsed.action, parsed.object, parsed.preposition, parsed.target)
        elif fields.get("action"):
            texts = (fields.get("object"), fields.get("target"))
            command = from_fields(fields["action"], *texts[:1], fields.get("preposition"), texts[1])
        else:
            raise LabelError("needs a 'command', or an 'action' and an 'object'", "command")
    except CommandError as err:
        raise LabelError(str(err), "command" if fields.get("command") else err.field) from err
    action, object_name, preposition, target = command.action, command.object, command.preposition, command.target
    object_text, target_text = texts[0], texts[1] if target else None
    return {
        "primitive": action,
        "object_text": object_text,
        "object": object_name,
        "target_text": target_text,
        "target": target,
        "preposition": preposition,
        "command": command.text,
        "object_set": clip_object_set(object_name, target),
    }


def _file_of(fields: dict) -> str:
    for key in LABEL_FILE_COLUMNS:
        if str(fields.get(key) or "").strip():
            return str(fields[key]).strip()
    return ""


def load_label_rows(path: str | Path) -> list[LabelRow]:
    """Read a CSV or JSON sidecar into rows; raise :class:`LabelError` naming the file if its shape is wrong."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as err:
        raise LabelError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason}); save the labels as UTF-8") from err
    except OSError as err:
        raise LabelError(f"{path}: cannot read the labels ({err.strerror or err})") from err
    if path.suffix.lower() == ".csv":
        try:
            return _csv_label_rows(path, text)
        except csv.Error as err:
            raise LabelError(f"{path}: not a readable CSV file ({err})") from err
    if path.suffix.lower() != ".json":
        raise LabelError(f"{path}: labels must be a .csv or .json file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise LabelError(f"{path}: line {err.lineno}: not valid JSON ({err.msg})") from err
    if isinstance(data, dict):
        items = [(str(k), v if isinstance(v, dict) else {"command": v}) for k, v in data.items()]
    elif isinstance(data, list):
        items = [(_file_of(v) if isinstance(v, dict) else "", v if isinstance(v, dict) else {}) for v in data]
    else:
        raise LabelError(f"{path}: expected a JSON object or list, found {type(data).__name__}")
    lines = text.splitlines()
    return [LabelRow(line=_json_line(lines, name), entry=i, file=name, fields=f) for i, (name, f) in enumerate(items)]


def _csv_label_rows(path: Path, text: str) -> list[LabelRow]:
    """The rows of a CSV sidecar (a header with a file column and `command` or `action`)."""
    reader = csv.DictReader(text.splitlines(), strict=True)
    header = [h.strip().lower() for h in reader.fieldnames or []]
    if not any(h in LABEL_FILE_COLUMNS for h in header) or not {"command", "action"} & set(header):
        raise LabelError(f"{path}: line 1: the header needs a file column and 'command' or 'action', got {header}")
    return [
        LabelRow(line=reader.line_num, entry=i, file=_file_of({k.strip().lower(): v for k, v in r.items() if k}),
                 fields={k.strip().lower(): v for k, v in r.items() if k})
        for i, r in enumerate(reader)
    ]  # fmt: skip


def _json_line(lines: list[str], name: str) -> int | None:
    """1-based line where the string ``name`` first appears in the JSON text (None if not found)."""
    needle = json.dumps(name, ensure_ascii=False)
    return next((n for n, line in enumerate(lines, 1) if name and needle in line), None)


def match_labels(
    rows: list[LabelRow], relative_names: list[str]
) -> tuple[dict[str, dict], dict[str, LabelRow], list[BadLabel]]:
    """Map each found file (relative name) to its label columns and to its sidecar row; bad or unmatched
    rows are returned too."""
    by_relative = {name.lower(): name for name in relative_names}
    basenames = Counter(Path(name).name.lower() for name in relative_names)
    by_basename = {Path(name).name.lower(): name for name in relative_names}
    labels: dict[str, dict] = {}
    used: dict[str, LabelRow] = {}
    bad: list[BadLabel] = []
    for row in rows:
        key = row.file.replace("\\", "/").strip("/").lower()
        target = by_relative.get(key) or (by_basename.get(key) if basenames.get(key) == 1 else None)
        if not row.file:
            bad.append(BadLabel(row.line, row.entry, None, "file", "missing_field", "row names no file"))
        elif target is None:
            why = "matches several files; give the path" if basenames.get(key, 0) > 1 else "no such video found"
            bad.append(BadLabel(row.line, row.entry, row.file, "file", "unknown_file", f"{row.file!r}: {why}"))
        elif target in labels:
            bad.append(BadLabel(row.line, row.entry, row.file, "file", "duplicate_label",
                                f"{row.file!r} is labelled by an earlier row"))  # fmt: skip
        else:
            try:
                labels[target] = label_to_columns(row.fields)
                used[target] = row
            except LabelError as err:
                bad.append(BadLabel(row.line, row.entry, row.file, err.field, "bad_command", str(err)))
    return labels, used, bad


# ---- files -----------------------------------------------------------------------------------------
def find_videos(directory: str | Path) -> list[Path]:
    """Every non-folder entry under ``directory`` with a video suffix (any case), sorted."""
    root = Path(directory)
    if not root.is_dir():
        raise V2CError(f"{root}: not a folder of videos")
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES and not p.is_dir())


def _hash_or_reason(path: Path) -> tuple[str | None, str | None, str | None]:
    """``(sha256, reason, detail)``: the hash, or why the file cannot be read at all."""
    try:
        if not path.is_file():
            return None, "not_a_regular_file", f"{path}: not a regular file"
        if path.stat().st_size == 0:
            return None, "empty", f"{path}: empty file (0 bytes)"
        return sha256_file(path), None, None
    except OSError as err:
        return None, "unreadable", f"{path}: cannot be read ({err.strerror or err})"


def clip_id_of(sha256: str) -> str:
    """``self:`` + the first 16 hex digits of the file's sha256."""
    return f"{SOURCE}:{sha256[:16]}"


def scan_to_row(clip_id: str, video_path: str, scan, media_prefix: str, label: dict | None) -> dict:
    """One ``clips.parquet`` row of an ingested file (``video_path`` as stored, ``Workspace.stored_path``;
    ``media_prefix``: the clip's folder under WS/media)."""
    info = scan.info
    return {
        "clip_id": clip_id,
        "source": SOURCE,
        "source_split": SOURCE,
        "video_path": video_path,
        "video_status": "ok",
        **(label or {"object_set": OTHER_SET}),  # clip_object_set(None, None)
        "split": "self" if label else "unlabelled",
        "sha256": scan.sha256,
        "num_frames": info.num_frames,
        "fps": info.fps,
        "width": info.width,
        "height": info.height,
        "duration_s": info.duration_s,
        "codec": info.codec,
        "rotation": info.rotation,
        "media_path": f"{media_prefix}/{scan.media_file}",
        "thumbnail_path": f"{media_prefix}/{scan.thumbnail_file}",
        "keyframes": scan.keyframes,
        "keyframe_paths": [f"{media_prefix}/{name}" for name in scan.keyframe_files],
    }


# ---- the entry function ----------------------------------------------------------------------------
def ingest_recorded(
    directory: str | Path,
    workspace: str | Path,
    labels: str | Path | None = None,
    fps: float = 12.0,
    height: int | None = DEFAULT_MEDIA_HEIGHT,
    tau: float = DEFAULT_TAU,
    top_m: int = DEFAULT_TOP_M,
    jobs: int | None = None,
    timeout_s: float | None = 300.0,
    progress: bool = True,
    executor: str = "local",
    ray_address: str | None = None,
) -> dict:
    """Ingest every video under ``directory`` into ``workspace`` (created if missing); return the report.

    ``height`` is the height of transcoded copies (None: the source's); kept and remuxed copies are the
    source's own frames (see the module docstring).

    Resumable: files already ingested from the same path are skipped by hash. ``jobs`` worker processes (None:
    the machine's cores)
    decode in parallel (on ``executor``, :mod:`v2c_data.run`: ``local`` processes or ``ray``); a file still
    decoding after ``timeout_s`` seconds is killed and rejected.
    """
    if fps <= 0 or (height is not None and height < 2):
        raise V2CError(f"--fps must be > 0 and --height >= 2 (or 'source'), got fps={fps}, height={height}")
    root = Path(directory).resolve()
    files = find_videos(root)
    names = [p.relative_to(root).as_posix() for p in files]
    label_rows = load_label_rows(labels) if labels else []
    label_of, label_rows_of, bad_labels = match_labels(label_rows, names)
    ws = Workspace.create(workspace)
    with ws.lock("ingest"):
        state = _Ingest(ws, root, files, names, (label_of, label_rows_of, bad_labels), labels, len(label_rows))
        state.executor = Executor(executor, jobs, ray_address)
        return state.run(fps, height, tau, top_m, jobs or default_jobs(), timeout_s, progress)


class _Ingest:
    """The state of one ingest run: what was found, decided, written and rejected."""

    def __init__(self, ws, root, files, names, matched_labels, labels_path, num_label_rows):
        self.ws, self.root, self.files, self.names = ws, root, files, names
        self.label_of, self.label_rows_of, self.bad_labels = matched_labels
        self.labels_path = str(Path(labels_path).resolve()) if labels_path else None
        self.num_label_rows = num_label_rows
        self.pending_rows: list[dict] = []
        self.rejected: list[dict] = []
        self.duplicates: list[dict] = []
        self.outcomes: dict[str, dict] = {}  # file name -> what happened to it (the report's ``files``)
        self.counts = Counter()
        self.executor = Executor()

    def reject(self, path: Path, name: str, reason: str, detail: str) -> None:
        self.rejected.append({"file": name, "reason": reason, "detail": detail, "source_file": str(path)})
        self.counts["rejected"] += 1
        self.outcome(name, "rejected", None, f"{reason}: {detail}", reason=reason)
        if name in self.label_rows_of:  # its label row is not used: say so, with the row
            row = self.label_rows_of[name]
            self.bad_labels.append(BadLabel(row.line, row.entry, name, "file", "rejected_file",
                                            f"{name!r} was rejected ({reason}), so its label is not used"))  # fmt: skip

    def outcome(self, name: str, outcome: str, clip_id: str | None, detail: str | None = None, **extra) -> None:
        """Record what happened to one file: kept, remuxed, transcoded, skipped, duplicate or rejected."""
        label = self.label_of.get(name) if outcome not in ("rejected", "duplicate") else None
        self.outcomes[name] = {"file": name, "outcome": outcome, "clip_id": clip_id, "detail": detail,
                               "command": label["command"] if label else None, **extra}  # fmt: skip

    def flush(self) -> None:
        if self.pending_rows:
            from v2c_data import schema

            rows = sorted(self.pending_rows, key=lambda row: row["clip_id"])  # same files, same order
            self.ws.replace_clips(schema.from_rows(rows, schema.CLIPS, "ingested clips"))
            self.pending_rows = []

    def run(self, fps, height, tau, top_m, jobs, timeout_s, progress) -> dict:
        with ThreadPoolExecutor(max(1, jobs)) as pool:
            hashes = list(pool.map(_hash_or_reason, self.files))
        existing = {}
        if self.ws.clips_path.exists():  # a new workspace reads no table
            import pyarrow as pa
            import pyarrow.compute as pc

            from v2c_data import schema

            clips = self.ws.load_clips()
            mine = clips.filter(pc.equal(clips["source"], schema.scalar(SOURCE, pa.string())))
            existing = {row["sha256"]: row for row in mine.to_pylist()}
        tasks, task_files, seen = [], [], {}
        name_of = dict(zip(self.files, self.names, strict=True))
        # of two copies of one video keep the labelled one, then the shorter (original) name: `IMG_0412.MOV`,
        # not `IMG_0412 copy.MOV`
        names = self.names
        order = sorted(range(len(self.files)), key=lambda i: (names[i] not in self.label_of, len(names[i]), names[i]))
        for path, name, (sha, reason, detail) in ((self.files[i], self.names[i], hashes[i]) for i in order):
            if sha is None:
                self.reject(path, name, reason, detail)
            elif sha in existing and self.ws.resolve_video(existing[sha]) == path:
                self.counts["skipped"] += 1
                self.outcome(name, "skipped", clip_id_of(sha), "already ingested from this path")
                if name in self.label_of:  # a rerun with a (new) sidecar relabels without decoding
                    self.counts["labels_applied"] += 1
                    relabelled = {**existing[sha], **self.label_of[name], "split": "self"}
                    if relabelled != existing[sha]:
                        self.pending_rows.append(relabelled)
            elif sha in existing or sha in seen:
                first = existing[sha]["video_path"] if sha in existing else str(seen[sha])
                kept = name_of.get(self.ws.resolve_video(existing[sha])) if sha in existing else name_of[seen[sha]]
                self.duplicates.append({"file": name, "duplicate_of": first, "clip_id": clip_id_of(sha)})
                self.counts["duplicates"] += 1
                self.outcome(name, "duplicate", clip_id_of(sha), f"same bytes as {kept or first}",
                             duplicate_of=first)  # fmt: skip
                if name in self.label_of:
                    row, kept_row = self.label_rows_of[name], self.label_rows_of.get(kept)
                    if kept_row is not None:
                        where = f"line {kept_row.line}" if kept_row.line else f"entry {kept_row.entry}"
                        detail = f"{name!r} has the same bytes as {kept!r}, which {where} labels; this row is not used"
                    else:
                        detail = f"{name!r} duplicates {first}; label that file instead"
                    self.bad_labels.append(BadLabel(row.line, row.entry, name, "file", "duplicate_file", detail))
            else:
                seen[sha] = path
                out_dir = self.ws.clip_media_dir(clip_id_of(sha))
                tasks.append((str(path), str(out_dir), sha, fps, height, tau, top_m))
                task_files.append((path, name, sha))
        self._decode(tasks, task_files, jobs, timeout_s, progress)
        self.flush()
        return self._finish()

    def _decode(self, tasks, task_files, jobs, timeout_s, progress) -> None:
        last_flush = time.monotonic()
        with progress_bar(progress) as bar:  # rich imported by a thread, while the workers take their first files
            task_id = bar.add_task("ingest", total=len(tasks), counts=self._counts_text())
            threads = self.executor.alone(len(tasks))  # FFmpeg's decoder threads only for a worker alone
            items = [(*task, threads) for task in tasks]
            for index, result in map_items(scan_new_recording, items, self.executor, timeout_s=timeout_s):
                path, name, sha = task_files[index]
                clip_id = clip_id_of(sha)
                if isinstance(result, BaseException):
                    shutil.rmtree(self.ws.clip_media_dir(clip_id), ignore_errors=True)
                    self.reject(path, name, getattr(result, "reason", "decode_error"), str(result))
                else:
                    prefix = self.ws.clip_media_dir(clip_id).relative_to(self.ws.media_dir).as_posix()
                    self.pending_rows.append(scan_to_row(clip_id, self.ws.stored_path(path), result, prefix,
                                                         self.label_of.get(name)))  # fmt: skip
                    self.counts["ingested"] += 1
                    policy = playable_policy(result.info)
                    self.counts[f"copy_{policy}"] += 1
                    self.outcome(name, _OUTCOMES[policy], clip_id, _copy_detail(result, policy), policy=policy)
                    self.counts["labels_applied"] += name in self.label_of
                if len(self.pending_rows) >= FLUSH_EVERY or time.monotonic() - last_flush > 30:
                    self.flush()
                    last_flush = time.monotonic()
                bar.update(task_id, advance=1, counts=self._counts_text())

    def _counts_text(self) -> str:
        shown = ("ingested", "skipped", "duplicates", "rejected")
        return ", ".join(f"{key} {self.counts[key]}" for key in shown)

    def _finish(self) -> dict:
        rows = [
            {"source": SOURCE, "source_file": r["source_file"], "entry_id": r["file"], "reason": r["reason"],
             "detail": r["detail"]}
            for r in self.rejected
        ] + [
            {"source": SOURCE, "source_file": str(self.root / d["file"]), "entry_id": d["file"], "reason": "duplicate",
             "detail": f"same bytes as {d['duplicate_of']} (clip {d['clip_id']})"}
            for d in self.duplicates
        ]  # fmt: skip
        if self.labels_path:
            rows += [
                {"source": SOURCE, "source_file": self.labels_path, "entry_index": b.entry if b.entry >= 0 else None,
                 "entry_id": b.file, "field": b.field, "reason": b.reason,
                 "detail": (f"line {b.line}: " if b.line else "") + b.detail}
                for b in self.bad_labels
            ]  # fmt: skip
        import pyarrow as pa
        import pyarrow.compute as pc

        from v2c_data import schema

        touched = [str(p) for p in self.files] + ([self.labels_path] if self.labels_path else [])
        self.ws.replace_rejected(SOURCE, schema.from_rows(rows, schema.REJECTED, "ingest rejections"),
                                 source_files=touched)  # fmt: skip
        clips = self.ws.load_clips()
        stored = [self.ws.stored_path(p) for p in self.files] + [str(p) for p in self.files]
        mine = clips.filter(pc.is_in(clips["video_path"], value_set=schema.to_array(stored, pa.string())))
        report = {
            "directory": str(self.root),
            "files_found": len(self.files),
            "ingested": self.counts["ingested"],
            "duplicates": self.counts["duplicates"],
            "skipped": self.counts["skipped"],
            "rejected": self.counts["rejected"],
            "rejected_by_reason": dict(Counter(r["reason"] for r in self.rejected)),
            "rejected_files": [{k: r[k] for k in ("file", "reason", "detail")} for r in self.rejected],
            "duplicate_files": self.duplicates,
            "files": [self.outcomes[name] for name in self.names if name in self.outcomes],
            "splits": dict(Counter(mine["split"].to_pylist())),
            "playable_copies": {policy: self.counts[f"copy_{policy}"] for policy in ("keep", "remux", "transcode")},
            "labels": {
                "file": self.labels_path,
                "rows": self.num_label_rows,
                "applied": self.counts["labels_applied"],
                "bad_rows": [
                    {"line": b.line, "entry": b.entry, "file": b.file, "field": b.field, "reason": b.reason,
                     "detail": b.detail}
                    for b in self.bad_labels
                ],
            },
        }  # fmt: skip
        self.ws.write_report("ingest", report)
        return report


_OUTCOMES = {"keep": "kept", "remux": "remuxed", "transcode": "transcoded"}


def _copy_detail(scan: VideoScan, policy: str) -> str:
    info = scan.info
    if policy == "keep":
        return f"{info.codec} {info.width}x{info.height}, plays as it is (linked)"
    if policy == "remux":
        return f"{info.codec} {info.width}x{info.height}, packets copied into a new {scan.media_file} (no re-encode)"
    return f"{info.codec} {info.width}x{info.height} -> H.264 at {scan.media_fps:g} fps ({scan.media_file})"


def _plural(count: int, word: str) -> str:
    return f"{count} {word}{'' if count == 1 else 's'}"


def print_report(report: dict) -> None:
    """Print the counts of an ingest report, then what happened to each file and each label row not used."""
    print(
        f"{_plural(report['files_found'], 'file')}: {report['ingested']} ingested, "
        f"{_plural(report['duplicates'], 'duplicate')}, {report['skipped']} skipped (already ingested), "
        f"{report['rejected']} rejected"
    )
    for row in report["files"]:
        label = f"; labelled {row['command']!r}" if row["command"] else ""
        if row["outcome"] == "rejected":
            print(f"  rejected {row['file']}: {row['detail']}")
        elif row["outcome"] == "duplicate":
            print(f"  duplicate {row['file']}: {row['detail']} (kept that one)")
        else:
            print(f"  {row['outcome']} {row['file']} as {row['clip_id']}: {row['detail']}{label}")
    labels = report["labels"]
    if labels["file"]:
        unused = len(labels["bad_rows"])
        rows = _plural(labels["rows"], "label row")
        print(f"{labels['file']}: {rows}, {labels['applied']} applied, {unused} not used")
    for row in labels["bad_rows"]:
        where = f"line {row['line']}" if row["line"] else f"entry {row['entry']}"
        print(f"  bad label {where} ({row['file']}): {row['reason']}: {row['detail']}")
