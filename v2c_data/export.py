"""Export: the workspace's ground truth as evaluation-ready Parquet, a dataset card and a checksum manifest.

``export_workspace(ws, "v1")`` writes ``WS/exports/v1/``::

    train.parquet  test.parquet  test_novel.parquet  self.parquet   one row per clip (schema.EXPORT)
    README.md      dataset card: counts per split and primitive, review coverage, mapping, flagged clips
    counts.png     the counts as a bar chart
    manifest.json  sha256, size (and rows) of every file above

The format itself (file names, the manifest, :func:`load_export`, :func:`data_files`) is
:mod:`v2c_data.export_format`; its names are importable from here too.

Where a clip's ground truth comes from (:func:`ground_truth`, vectorised over the clips table):

- its effective review decision (:mod:`v2c_data.review.store`) when that is ``accepted``, ``corrected`` or
  ``adjudicated`` (``provenance = reviewed``, with reviewer, reviewed_at and revision); a clip's latest
  ``adjudicated`` row that was not undone wins over later rows (:meth:`ReviewStore.latest` owns the rule),
  its adjudicator as the reviewer;
- else, for a labelled clip (split train / test / test_novel / self), the command derived from its SSv2
  label in clips.parquet (``provenance = label``); a ``flagged`` clip keeps its label row, with the
  reviewer's note in ``flag_note``, and is listed in the card;
- ``rejected`` clips are left out; ``excluded`` and ``unlabelled`` clips appear only once reviewed (accepted
  or corrected): a self-recorded one goes to ``self``, an SSv2 one to the split the rules below give.

A reviewed clip's split is decided again from the reviewed object and target: SSv2 train clips go to
train, validation and test-list clips to test, unless the reviewed object or target is a novel category,
which sends them to test_novel. So a correction can never put a novel object into train; the card counts
the clips a review moved.

The folder appears whole or not at all: everything is written into a hidden temp folder beside it, then
renamed into place. An existing export is never overwritten unless ``force=True``; then the new folder and
the old one swap names in one atomic step (Linux ``renameat2``), and the old one is deleted after, so a crash
leaves the old or the new export under its name, whole. Where the system cannot swap, the old folder is
renamed aside (``.NAME.old-PID``) just before the new one takes its name; if a crash lands between those two
renames, the next export of that name first gives the set-aside folder its name back.
"""

from __future__ import annotations

import datetime as dt
import html
import json
import os
import re
import shutil
import tempfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from v2c_data import schema
from v2c_data.export_diff import card_section as changes_since
from v2c_data.export_format import (  # the format (and its readers) live there; these names stay importable here
    CARD_NAME,
    CHART_NAME,
    MANIFEST_NAME,
    ExportError,
    data_files,
    is_export,
    load_export,
    read_manifest,
    workspace_of_export,
    write_manifest,
)
from v2c_data.objects import object_set_of
from v2c_data.review.store import DECISIONS, GROUND_TRUTH_STATUSES, ReviewStore
from v2c_data.workspace import Workspace, default_mode, exchange_paths, write_bytes_atomic, write_parquet_atomic

__all__ = [
    "CARD_NAME", "CHART_NAME", "MANIFEST_NAME", "ExportError", "ExportResult", "GroundTruth", "data_files",
    "export_workspace", "ground_truth", "load_export", "read_manifest", "workspace_of_export", "write_manifest",
]  # fmt: skip

ADJUDICATED = "adjudicated"  # an adjudicator's final decision (v2c_data.review.agreement.ADJUDICATED)

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
_CLIP_COLUMNS = ["clip_id", "source", "source_split", "video_path", "split", "primitive", "object",
                 "preposition", "target", "command", "object_set"]  # fmt: skip


@dataclass(frozen=True)
class GroundTruth:
    """The export's rows per split plus what the card reports about them. Built by :func:`ground_truth`."""

    splits: dict[str, pa.Table]
    rejected: list[str]
    flagged: list[dict]  # clip_id, reviewer, note, exported (kept from its label)
    moved: dict[str, int]  # "train -> test_novel": n
    decided: dict[str, int]  # effective status -> clips (clips still in the workspace)
    reviewers: dict[str, int]  # reviewer -> exported reviewed rows
    conflicts: int  # effective decisions saved from a stale view
    orphan_decisions: int  # decisions of clips no longer in clips.parquet

    @property
    def num_rows(self) -> int:
        return sum(t.num_rows for t in self.splits.values())


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_workspace` wrote: the folder, rows per split, and its manifest."""

    path: Path
    rows: dict[str, int]
    manifest: dict = field(repr=False)


def _object_sets(objects: pa.ChunkedArray, targets: pa.ChunkedArray) -> pa.Array:
    """:func:`clip_object_set` of every (object, target) row, looked up once per unique name."""
    names = pc.unique(pa.chunked_array([*objects.chunks, *targets.chunks], pa.string()).drop_null())
    sets = np.array([*(object_set_of(n) for n in names.to_pylist()), "other"], dtype=object)
    missing = len(names)
    of_object = sets[pc.fill_null(pc.index_in(objects, value_set=names), missing).to_numpy()]
    of_target = sets[pc.fill_null(pc.index_in(targets, value_set=names), missing).to_numpy()]
    novel = (of_object == "novel") | (of_target == "novel")
    return pa.array(np.select([novel, of_object == "standard"], ["novel", "standard"], "other"), pa.string())


def _strings(column: pa.ChunkedArray | pa.Array) -> np.ndarray:
    return column.to_numpy(zero_copy_only=False) if len(column) else np.array([], dtype=object)


def _is(column: pa.ChunkedArray, values: str | frozenset | tuple) -> pa.ChunkedArray:
    """Boolean mask, null cells False."""
    value_set = pa.array(sorted(values) if not isinstance(values, str) else [values], pa.string())
    return pc.is_in(column, value_set=value_set, skip_nulls=True)


def _is_sorted(column: pa.ChunkedArray) -> bool:
    values = _strings(column)
    return bool(np.all(values[:-1] < values[1:])) if len(values) > 1 else True


def _counts_of(column: pa.ChunkedArray | pa.Array) -> dict[str, int]:
    counts = pc.value_counts(column.drop_null()).to_pylist() if len(column) else []
    return {c["values"]: c["counts"] for c in sorted(counts, key=lambda c: c["values"])}


def ground_truth(clips: pa.Table, decisions: pa.Table) -> GroundTruth:
    """Combine ``clips`` (schema.CLIPS) with effective ``decisions`` into export rows (pure, no disk).

    ``decisions`` has :data:`DECISIONS` columns and at most one row per clip, as
    :meth:`ReviewStore.latest` returns them.

    A reviewer corrects a train clip's object to a novel one (carrot): the row moves to test_novel.

    >>> clip = {"clip_id": "ssv2:1", "source": "ssv2", "source_split": "train", "split": "train",
    ...         "primitive": "pick", "object": "cup", "command": "pick cup", "object_set": "standard"}
    >>> fix = {"revision": 7, "clip_id": "ssv2:1", "reviewer": "ana", "status": "corrected", "action": "pick",
    ...        "object": "carrot", "command": "pick carrot", "conflict": False, "created_at": "2024-01-01T00:00:00Z"}
    >>> gt = ground_truth(schema.from_rows([clip], schema.CLIPS, "clips"), schema.from_rows([fix], DECISIONS, "d"))
    >>> gt.splits["test_novel"].select(["command", "provenance", "revision"]).to_pylist(), gt.moved
    ([{'command': 'pick carrot', 'provenance': 'reviewed', 'revision': 7}], {'train -> test_novel': 1})
    """
    fields_used = ["revision", "reviewer", "status", "action", "object", "preposition", "target", "command",
                   "note", "conflict", "created_at", "author"]  # fmt: skip
    # clips.parquet is sorted by clip id; look each clip's decision up by position, keeping that order.
    position = pc.index_in(clips["clip_id"], value_set=decisions["clip_id"])
    orphans = decisions.num_rows - pc.count(position).as_py()
    df = clips.select(_CLIP_COLUMNS)
    for name in fields_used:
        df = df.append_column(f"r_{name}", decisions[name].take(position))
    if not _is_sorted(df["clip_id"]):
        df = df.sort_by("clip_id")
    status = df["r_status"]
    reviewed = _is(status, GROUND_TRUTH_STATUSES)  # an excluded clip reviewed on purpose is re-included
    labelled = pc.and_(_is(df["split"], schema.EXPORT_SPLITS),
                       pc.and_(pc.is_valid(df["primitive"]), pc.is_valid(df["command"])))  # fmt: skip
    from_label = pc.and_(labelled, pc.invert(pc.or_(reviewed, _is(status, "rejected"))))

    out = df.filter(pc.or_(from_label, reviewed))
    is_rev = pc.fill_null(_is(out["r_status"], GROUND_TRUTH_STATUSES), False)
    picked = {column: pc.if_else(is_rev, out[f"r_{column}"], out[label])
              for column, label in [("action", "primitive"), ("object", "object"), ("preposition", "preposition"),
                                    ("target", "target"), ("command", "command")]}  # fmt: skip
    object_set = pc.if_else(is_rev, _object_sets(picked["object"], picked["target"]), out["object_set"])
    rev_np, sets_np, old_split = is_rev.to_numpy(), _strings(object_set), _strings(out["split"])
    source, source_split = _strings(out["source"]), _strings(out["source_split"])
    reviewed_split = np.select([source == "self", sets_np == "novel", source_split == "train"],
                               ["self", "test_novel", "train"], "test")  # fmt: skip
    split = np.where(rev_np, reviewed_split, old_split)
    # Leakage guard for every row: a novel object or target never stays in train or test.
    split = np.where((sets_np == "novel") & np.isin(split, ["train", "test"]), "test_novel", split)
    changed = (split != old_split) & np.isin(old_split, (*schema.EXPORT_SPLITS, "excluded"))
    moved = Counter(f"{a} -> {b}" for a, b in zip(old_split[changed], split[changed], strict=True))
    null_text = pa.scalar(None, pa.string())
    table = pa.table({
        "clip_id": out["clip_id"], "video_path": out["video_path"], "split": pa.array(split, pa.string()),
        "action": picked["action"],
        "action_id": pc.index_in(picked["action"], value_set=pa.array(schema.PRIMITIVES)),
        **{k: picked[k] for k in ("object", "preposition", "target", "command")}, "object_set": object_set,
        "provenance": pa.array(np.where(rev_np, "reviewed", "label"), pa.string()),
        # an undo row restores another reviewer's decision: the row's author, not the undoer, made it
        "reviewer": pc.if_else(is_rev, pc.coalesce(out["r_author"], out["r_reviewer"]), null_text),
        "reviewed_at": pc.if_else(is_rev, out["r_created_at"], null_text),
        "revision": pc.if_else(is_rev, out["r_revision"], pa.scalar(None, pa.int64())),
        "flag_note": pc.if_else(pc.fill_null(_is(out["r_status"], "flagged"), False), out["r_note"], null_text),
    })  # fmt: skip
    table = schema.validate(table, schema.EXPORT, "export rows")
    splits = {split: table.filter(pc.equal(table["split"], split)) for split in schema.EXPORT_SPLITS}

    is_flagged = _is(status, "flagged")
    flagged = df.filter(is_flagged).select(["clip_id", "r_reviewer", "r_note"]).to_pylist()
    for row, exported in zip(flagged, from_label.filter(is_flagged).to_pylist(), strict=True):
        row["exported"] = exported
    decided = status.filter(pc.invert(_is(status, "undone")))
    return GroundTruth(
        splits=splits,
        rejected=df.filter(_is(status, "rejected"))["clip_id"].to_pylist(),
        flagged=[
            {"clip_id": r["clip_id"], "reviewer": r["r_reviewer"], "note": r["r_note"], "exported": r["exported"]}
            for r in flagged
        ],  # fmt: skip
        moved=dict(sorted(moved.items())),
        decided=_counts_of(decided),
        reviewers=_counts_of(table.filter(pc.equal(table["provenance"], "reviewed"))["reviewer"]),
        conflicts=int(pc.sum(pc.fill_null(df["r_conflict"], False)).as_py() or 0),
        orphan_decisions=orphans,
    )


def _counts(gt: GroundTruth) -> dict[str, list[int]]:
    """``{split: rows per primitive}``, primitives in :data:`schema.PRIMITIVES` order."""
    per_split = {split: _counts_of(table["action"]) for split, table in gt.splits.items()}
    return {split: [values.get(p, 0) for p in schema.PRIMITIVES] for split, values in per_split.items()}


def _write_chart(counts: dict[str, list[int]], path: Path) -> None:
    """Grouped bars, one group per primitive, one bar per split (matplotlib's Agg canvas, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    width = 0.8 / max(len(counts), 1)
    x = np.arange(len(schema.PRIMITIVES))
    for k, (split, values) in enumerate(counts.items()):
        ax.bar(x + k * width, values, width, label=split)
    ax.set_xticks(x + width * (len(counts) - 1) / 2, schema.PRIMITIVES, rotation=30)
    ax.set_ylabel("clips")
    ax.set_title("Clips per primitive and split")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, format="png", metadata={"Software": None})


def _cell(text: object) -> str:
    """Reviewer text made safe for a Markdown table cell (HTML escaped, one line, pipes escaped)."""
    if text is None:
        return ""
    return html.escape(" ".join(str(text).split())).replace("|", "\\|")


def _mapping_profile(ws: Workspace) -> str:
    mapping = ws.load_meta().get("mapping")
    build = ws.reports_dir / "build.json"
    if mapping is None and build.is_file():
        report = json.loads(build.read_text(encoding="utf-8"))
        mapping = report.get("mapping", report.get("profile"))
    if mapping is None:
        return "not recorded (no `mapping` in workspace.json or reports/build.json)"
    return f"`{json.dumps(mapping, sort_keys=True)}`"


def _label_sources(gt: GroundTruth) -> str:
    """Where the label rows come from: SSv2 clips from their SSv2 label, self-recorded ones from the labels
    given at ingest (``v2c ingest --labels``)."""
    ids = pa.concat_arrays([t.filter(pc.equal(t["provenance"], "label"))["clip_id"].combine_chunks()
                            for t in gt.splits.values()]) if gt.splits else pa.array([], pa.string())  # fmt: skip
    ssv2 = int(pc.sum(pc.starts_with(ids, "ssv2:")).as_py() or 0) if len(ids) else 0
    own = len(ids) - ssv2
    return f"{ssv2} from the SSv2 label, {own} from the self-recorded clips' labels (given at ingest)"


def _card(ws: Workspace, name: str, gt: GroundTruth, counts: dict[str, list[int]], created_at: str) -> str:
    total = gt.num_rows
    reviewed_rows = sum(int(pc.sum(pc.equal(t["provenance"], "reviewed")).as_py() or 0)
                        for t in gt.splits.values())  # fmt: skip
    # datasets cannot load a split without rows, so the card's configs and snippet name only the others.
    loadable = [s for s, t in gt.splits.items() if t.num_rows]
    front = ["---", f"pretty_name: {json.dumps(name)}"]
    if loadable:
        front += ["configs:", "- config_name: default", "  data_files:"]
        front += [f"  - split: {s}\n    path: {s}.parquet" for s in loadable]
    table = ["| primitive | " + " | ".join(counts) + " | all |", "|---|" + "---:|" * (len(counts) + 1)]
    for i, primitive in enumerate(schema.PRIMITIVES):
        row = [values[i] for values in counts.values()]
        table.append(f"| {primitive} | " + " | ".join(map(str, row)) + f" | {sum(row)} |")
    table.append("| **all** | " + " | ".join(str(sum(v)) for v in counts.values()) + f" | {total} |")
    share = f"{100 * reviewed_rows / total:.1f}%" if total else "0%"
    decided = ", ".join(f"{s} {n}" for s, n in sorted(gt.decided.items())) or "none"
    reviewers = ", ".join(f"{_cell(r)} ({n})" for r, n in gt.reviewers.items()) or "none"
    moved = ", ".join(f"{k}: {n}" for k, n in gt.moved.items()) or "none"
    lines = [
        *front, "---", "", f"# {name}", "",
        f"Ground truth of workspace `{_cell(ws.load_meta().get('name', ws.root.name))}`, exported {created_at} "
        "by v2c-data. One Parquet file per split, one row per clip, columns: "
        + ", ".join(f"`{n}`" for n in schema.EXPORT.names) + ".", "",
        "## Counts per split and primitive", "", *table, "", f"![clips per primitive and split]({CHART_NAME})", "",
        "## Review coverage", "",
        f"- rows from a review decision (`provenance = reviewed`): {reviewed_rows} of {total} ({share}); "
        f"the rest come from the clip's own label (`provenance = label`): {_label_sources(gt)}",
        f"- clips with a review decision: {decided}",
        f"- rejected clips left out: {len(gt.rejected)}",
        f"- reviewed rows per reviewer: {reviewers}",
        f"- decisions saved from a stale view (conflicts, check them in the review UI): {gt.conflicts}",
        f"- clips moved to another split because the reviewed object set differs from the label's "
        f"(a novel object never lands in train): {moved}",
        f"- decisions of clips no longer in the workspace (ignored): {gt.orphan_decisions}", "",
        "## Mapping profile", "", f"SSv2 template mapping: {_mapping_profile(ws)}", "",
        f"## Flagged clips ({len(gt.flagged)})", "",
    ]  # fmt: skip
    if len(gt.flagged):
        lines += ["| clip | reviewer | exported (label) | note |", "|---|---|---|---|"]
        lines += [f"| {_cell(r['clip_id'])} | {_cell(r['reviewer'])} | {'yes' if r['exported'] else 'no'} | "
                  f"{_cell(r['note'])} |" for r in gt.flagged]  # fmt: skip
    else:
        lines.append("None.")
    files = ", ".join(f'"{s}": "{s}.parquet"' for s in loadable)
    lines += ["", "## Loading", "", "Splits without rows are written (pandas reads them) but `datasets` cannot "
              "load an empty split, so leave them out of `data_files` (`v2c_data.export.data_files(path)` "
              "does):", "", "```python", "from datasets import load_dataset", "",
              f'ds = load_dataset("parquet", data_files={{{files}}})', "```", ""]  # fmt: skip
    return "\n".join(lines)


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ExportError(
            f"export name {name!r}: use 1-100 letters, digits, '.', '_' or '-', starting with a letter or digit"
        )
    return name


def export_workspace(ws: Workspace | str | os.PathLike, name: str, *, force: bool = False) -> ExportResult:
    """Write ``WS/exports/NAME/`` (see the module docstring); return what was written.

    Raises :class:`ExportError` if ``NAME`` exists and ``force`` is False (nothing is touched then).
    """
    ws = ws if isinstance(ws, Workspace) else Workspace.open(ws)
    final = ws.exports_dir / _check_name(name)
    restore_set_aside(final)
    if final.exists() and not force:
        raise ExportError(f"{final}: export {name!r} exists; choose another --name or pass --force to replace it")
    clips = ws.load_clips()
    decisions = schema.empty(DECISIONS)
    if ws.review_db_path.exists():
        with ReviewStore(ws.review_db_path) as store:
            decisions = store.latest()  # the store's effective decisions: an adjudication wins over later rows
    gt = ground_truth(clips, decisions)
    created_at = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")

    ws.exports_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=ws.exports_dir))
    os.chmod(tmp, default_mode(directory=True))  # the folder it becomes is 0755 under umask 022, not 0700
    try:
        for split, table in gt.splits.items():
            write_parquet_atomic(tmp / f"{split}.parquet", table, schema.EXPORT)
        counts = _counts(gt)
        _write_chart(counts, tmp / CHART_NAME)
        card = _card(ws, name, gt, counts, created_at) + "\n".join(changes_since(ws, name, gt.splits))
        write_bytes_atomic(tmp / CARD_NAME, card.encode("utf-8"))
        manifest = write_manifest(tmp, name, {s: t.num_rows for s, t in gt.splits.items()}, created_at)
        _move_into_place(tmp, final, force)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return ExportResult(path=final, rows=manifest["rows"], manifest=manifest)


SET_ASIDE_PREFIX = "."  # the old export's hidden name while a two-step replace runs: .NAME.old-PID


def _move_into_place(tmp: Path, final: Path, force: bool) -> None:
    """Give the finished ``tmp`` folder the export's name. Replacing (``force``) swaps the two folders in one
    atomic step where the system can (Linux), so a crash leaves the old or the new export under its name, never
    neither; elsewhere the old one is renamed aside first, and :func:`restore_set_aside` brings it back."""
    old = None
    if final.exists():
        if not force:
            raise ExportError(f"{final}: export appeared while writing; pass --force to replace it")
        try:
            swapped = exchange_paths(tmp, final)
        except OSError as err:
            raise ExportError(f"{final}: could not move the finished export into place ({err})") from err
        if swapped:  # tmp now holds the old export; the finally of export_workspace deletes it
            _fsync_dir(final.parent)
            return
        old = final.with_name(f"{SET_ASIDE_PREFIX}{final.name}.old-{os.getpid()}")
        os.rename(final, old)
    try:
        os.rename(tmp, final)
    except OSError as err:
        if old is not None:
            os.rename(old, final)
        raise ExportError(f"{final}: could not move the finished export into place ({err})") from err
    _fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _fsync_dir(folder: Path) -> None:
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def restore_set_aside(final: Path) -> bool:
    """Bring back an export a crash left renamed aside (``.NAME.old-PID``, the two-step replace) when ``NAME``
    itself is missing: the newest such folder with a manifest gets its name again. True if one was restored."""
    if final.exists() or not final.parent.is_dir():
        return False
    aside = sorted((p for p in final.parent.glob(f"{SET_ASIDE_PREFIX}{final.name}.old-*") if is_export(p)),
                   key=lambda p: p.stat().st_mtime)  # fmt: skip
    if not aside:
        return False
    os.rename(aside[-1], final)
    return True
