"""Export diff: what changed between two exports, clip by clip, and who changed it.

``diff_exports(a, b)`` compares two export folders (``WS/exports/NAME`` or any folder that
:func:`v2c_data.export_format.load_export` reads; checksums verified) by clip id over all splits:

- ``added``: in B, not in A (counted under B's split); ``removed``: in A, not in B (under A's split);
- ``changed``: in both with a different value in one of :data:`DIFF_FIELDS` (under B's split; a clip that
  moved split is changed, its ``split`` field says from where to where).

Each change carries the reviewer, time and journal revision of the decision behind it: B's row when it
comes from a review, else (a clip rejected, or its review undone) the clip's effective decision in the
workspace journal when a workspace is given. :data:`DIFF` is the long form, one row per changed field
(one row per added or removed clip, with the command), written as Parquet; :meth:`ExportDiff.to_dict`
groups it per clip for JSON.

>>> import pyarrow as pa
>>> def rows(*commands):
...     return schema.from_rows([{"clip_id": f"ssv2:{i}", "split": "train", "action": c.split()[0],
...         "object": c.split()[1], "command": c, "object_set": "standard", "provenance": "label"}
...         for i, c in enumerate(commands)], schema.EXPORT, "rows")
>>> diff = diff_tables(rows("pick cup", "push box"), rows("pick cup", "push cup", "drop egg"))
>>> diff.select(["clip_id", "change", "field", "before", "after"]).to_pylist()  # doctest: +NORMALIZE_WHITESPACE
[{'clip_id': 'ssv2:1', 'change': 'changed', 'field': 'object', 'before': 'box', 'after': 'cup'},
 {'clip_id': 'ssv2:1', 'change': 'changed', 'field': 'command', 'before': 'push box', 'after': 'push cup'},
 {'clip_id': 'ssv2:2', 'change': 'added', 'field': None, 'before': None, 'after': 'drop egg'}]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.compute as pc

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.export_format import MANIFEST_NAME, is_export, previous_export, read_export, workspace_of_export
from v2c_data.workspace import Workspace, write_bytes_atomic, write_parquet_atomic

__all__ = ["DIFF", "DIFF_FIELDS", "ExportDiff", "ExportDiffError", "card_section", "change_counts", "diff_exports",
           "diff_tables", "previous_export", "print_diff", "read_export", "resolve_export", "summarise"]  # fmt: skip

DIFF_FIELDS: tuple[str, ...] = ("split", "action", "object", "preposition", "target", "command", "object_set",
                                "video_path")  # fmt: skip
"""Export columns whose change makes a clip ``changed`` (provenance, reviewer and time are not content)."""

CHANGES: tuple[str, ...] = ("added", "removed", "changed")

DIFF = pa.schema(
    [
        ("clip_id", pa.string()),
        ("change", pa.string()),  # added | removed | changed
        ("split_before", pa.string()),  # null when added
        ("split_after", pa.string()),  # null when removed
        ("field", pa.string()),  # one of DIFF_FIELDS; null for added / removed rows
        ("before", pa.string()),  # the field's value in A (the command for a removed clip)
        ("after", pa.string()),  # the field's value in B (the command for an added clip)
        ("reviewer", pa.string()),  # who made the decision behind the change (null: none known)
        ("decided_at", pa.string()),  # ISO 8601 UTC
        ("revision", pa.int64()),  # journal revision of that decision
        ("status", pa.string()),  # that decision's status (accepted, corrected, rejected, ...)
    ]
)
"""One row of ``export_diff.parquet``, sorted by clip id then field order."""

_INFO = ["reviewer", "decided_at", "revision", "status"]


class ExportDiffError(V2CError, ValueError):
    """An export to compare cannot be found or read."""


@dataclass(frozen=True)
class ExportDiff:
    """The difference from export ``a`` to export ``b``: per-split counts and the :data:`DIFF` rows."""

    a: str
    b: str
    summary: dict[str, dict[str, int]]  # split -> {added, removed, changed} (clips)
    rows: pa.Table

    @property
    def totals(self) -> dict[str, int]:
        return {c: sum(s[c] for s in self.summary.values()) for c in CHANGES}

    def clips(self) -> list[dict]:
        """One entry per clip: clip_id, change, split_before/after, fields {name: {before, after}}, decision."""
        out: list[dict] = []
        for row in self.rows.to_pylist():
            if not out or out[-1]["clip_id"] != row["clip_id"]:
                out.append({"clip_id": row["clip_id"], "change": row["change"], "split_before": row["split_before"],
                            "split_after": row["split_after"], "fields": {},
                            **{k: row[k] for k in _INFO}})  # fmt: skip
            if row["field"] is not None:
                out[-1]["fields"][row["field"]] = {"before": row["before"], "after": row["after"]}
            else:
                out[-1]["command"] = row["after"] if row["change"] == "added" else row["before"]
        return out

    def to_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "summary": self.summary, "totals": self.totals, "clips": self.clips()}

    def write(self, out: str | os.PathLike) -> dict[str, Path]:
        """Write ``export_diff.json`` and ``export_diff.parquet`` into folder ``out``; return their paths."""
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        paths = {"json": folder / "export_diff.json", "parquet": folder / "export_diff.parquet"}
        write_bytes_atomic(paths["json"], orjson.dumps(self.to_dict(), option=orjson.OPT_INDENT_2) + b"\n")
        write_parquet_atomic(paths["parquet"], self.rows, DIFF)
        return paths


# ---- reading ----------------------------------------------------------------------------------------
def resolve_export(ref: str | os.PathLike, workspace: Workspace | str | os.PathLike | None = None) -> Path:
    """The folder of export ``ref``: a name under ``workspace``'s exports/ (when given), else a folder path."""
    candidates = []
    if workspace is not None:
        ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
        candidates.append(ws.exports_dir / str(ref))
    candidates.append(Path(ref))
    for path in candidates:
        if is_export(path):
            return path
    where = f" (looked in {candidates[0].parent} and for a folder {Path(ref)})" if workspace is not None else ""
    raise ExportDiffError(f"export {str(ref)!r}: no export folder with a {MANIFEST_NAME} found{where}")


# ---- comparing --------------------------------------------------------------------------------------
def _differs(a: pa.ChunkedArray, b: pa.ChunkedArray) -> pa.ChunkedArray:
    """Null-safe inequality: null vs value differs, null vs null does not."""
    valid_a, valid_b = pc.is_valid(a), pc.is_valid(b)
    return pc.if_else(pc.and_(valid_a, valid_b), pc.not_equal(a, b), pc.xor(valid_a, valid_b))


def diff_tables(a: pa.Table, b: pa.Table, decisions: pa.Table | None = None) -> pa.Table:
    """The :data:`DIFF` rows from export rows ``a`` to ``b`` (both :data:`schema.EXPORT`; pure, no disk).

    ``decisions`` (effective decisions, :data:`v2c_data.review.store.DECISIONS`) names the decision behind a
    change where B's row does not (removed clips, clips back to their label).
    """
    keep = ["clip_id", *DIFF_FIELDS, "provenance", "reviewer", "reviewed_at", "revision"]
    # Every clip id of either export, sorted; each side's rows looked up by position (index_in hashes once,
    # ~20x faster here than pyarrow's hash join).
    ids = pc.unique(pa.chunked_array([*a["clip_id"].chunks, *b["clip_id"].chunks], pa.string()))
    ids = ids.take(pc.sort_indices(ids))
    at_a, at_b = pc.index_in(ids, value_set=a["clip_id"]), pc.index_in(ids, value_set=b["clip_id"])
    joined = pa.table({"clip_id": ids,
                       **{f"{n}_a": a[n].take(at_a) for n in keep[1:]},
                       **{f"{n}_b": b[n].take(at_b) for n in keep[1:]}})  # fmt: skip
    in_a, in_b = pc.is_valid(at_a), pc.is_valid(at_b)
    both = pc.and_(in_a, in_b)
    reviewed_b = pc.fill_null(pc.equal(joined["provenance_b"], "reviewed"), False)
    null_s, null_i = pa.scalar(None, pa.string()), pa.scalar(None, pa.int64())
    info = {
        "reviewer": pc.if_else(reviewed_b, joined["reviewer_b"], null_s),
        "decided_at": pc.if_else(reviewed_b, joined["reviewed_at_b"], null_s),
        "revision": pc.if_else(reviewed_b, joined["revision_b"], null_i),
        "status": pc.if_else(reviewed_b, pa.scalar("reviewed"), null_s),
    }
    if decisions is not None and decisions.num_rows:
        at = pc.index_in(joined["clip_id"], value_set=decisions["clip_id"])
        use = pc.and_(pc.invert(reviewed_b), pc.is_valid(at))
        journal = {"reviewer": "reviewer", "decided_at": "created_at", "revision": "revision", "status": "status"}
        for key, column in journal.items():
            info[key] = pc.if_else(use, decisions[column].take(at), info[key])
        # B's reviewed rows: take the status of the decision with that revision when it is the effective one.
        same = pc.and_(reviewed_b, pc.equal(decisions["revision"].take(at), joined["revision_b"]))
        info["status"] = pc.if_else(pc.fill_null(same, False), decisions["status"].take(at), info["status"])
    info_table = pa.table(info)
    parts = []

    def part(mask, change: str, field: str | None, before: str | None, after: str | None) -> None:
        rows = pc.indices_nonzero(mask)
        n = len(rows)
        parts.append(pa.table({
            "clip_id": joined["clip_id"].take(rows), "change": pa.repeat(pa.scalar(change), n),
            "split_before": joined["split_a"].take(rows), "split_after": joined["split_b"].take(rows),
            "field": pa.repeat(pa.scalar(field, pa.string()), n),
            "before": joined[before].take(rows) if before else pa.nulls(n, pa.string()),
            "after": joined[after].take(rows) if after else pa.nulls(n, pa.string()),
            **{k: v.take(rows) for k, v in zip(info_table.column_names, info_table.columns, strict=True)},
            "_order": pa.repeat(pa.scalar(len(parts), pa.int32()), n),
        }))  # fmt: skip

    part(pc.invert(in_a), "added", None, None, "command_b")
    part(pc.invert(in_b), "removed", None, "command_a", None)
    for name in DIFF_FIELDS:
        part(pc.and_(both, _differs(joined[f"{name}_a"], joined[f"{name}_b"])), "changed", name, f"{name}_a",
             f"{name}_b")  # fmt: skip
    rows = pa.concat_tables(parts).sort_by([("clip_id", "ascending"), ("_order", "ascending")])
    return schema.validate(rows.drop_columns(["_order"]), DIFF, "export diff")


def summarise(rows: pa.Table) -> dict[str, dict[str, int]]:
    """``{split: {added, removed, changed}}`` clip counts of :data:`DIFF` rows, every export split listed."""
    summary = {split: dict.fromkeys(CHANGES, 0) for split in schema.EXPORT_SPLITS}
    for change in CHANGES:
        picked = rows.filter(pc.equal(rows["change"], change))
        split_column = "split_before" if change == "removed" else "split_after"
        per_clip = picked.group_by(["clip_id", split_column]).aggregate([])
        for entry in pc.value_counts(per_clip[split_column]).to_pylist():
            summary.setdefault(entry["values"], dict.fromkeys(CHANGES, 0))[change] = entry["counts"]
    return summary


def diff_exports(a: str | os.PathLike, b: str | os.PathLike,
                 workspace: Workspace | str | os.PathLike | None = None) -> ExportDiff:  # fmt: skip
    """``v2c export diff A B``: compare two exports (names under ``workspace``'s exports/, or folders)."""
    from v2c_data.review.agreement import effective_decisions, read_journal

    ws = Workspace.open(workspace) if workspace is not None and not isinstance(workspace, Workspace) else workspace
    path_a, path_b = resolve_export(a, ws), resolve_export(b, ws)
    if ws is None:  # two folders of one workspace (WS/exports/NAME): its journal names who decided
        ws = workspace_of_export(path_b)
    decisions = effective_decisions(read_journal(ws)) if ws is not None else None
    rows = diff_tables(read_export(path_a), read_export(path_b), decisions)
    return ExportDiff(a=str(a), b=str(b), summary=summarise(rows), rows=rows)


# ---- the dataset card -------------------------------------------------------------------------------
def change_counts(a: pa.Table, b: pa.Table) -> dict[str, dict[str, int]]:
    """:func:`summarise` of :func:`diff_tables`, counted without building the rows (for the card)."""
    at_b, at_a = pc.index_in(a["clip_id"], value_set=b["clip_id"]), pc.index_in(b["clip_id"], value_set=a["clip_id"])
    summary = {split: dict.fromkeys(CHANGES, 0) for split in schema.EXPORT_SPLITS}
    changed = pa.repeat(pa.scalar(False), b.num_rows)
    for name in DIFF_FIELDS:
        changed = pc.or_(changed, pc.fill_null(_differs(a[name].take(at_a), b[name]), False))
    counted = [("removed", a["split"].filter(pc.is_null(at_b))), ("added", b["split"].filter(pc.is_null(at_a))),
               ("changed", b["split"].filter(pc.and_(pc.is_valid(at_a), changed)))]  # fmt: skip
    for change, split_column in counted:
        for entry in pc.value_counts(split_column).to_pylist() if len(split_column) else []:
            summary.setdefault(entry["values"], dict.fromkeys(CHANGES, 0))[change] = entry["counts"]
    return summary


def card_section(ws: Workspace, name: str, splits: dict[str, pa.Table]) -> list[str]:
    """The card's "Changes since the previous export" lines for new export ``name`` with rows ``splits``."""
    previous = previous_export(ws, name)
    lines = ["## Changes since the previous export", ""]
    if previous is None:
        return [*lines, "None: this is the workspace's first export.", ""]
    try:
        summary = change_counts(read_export(previous), pa.concat_tables(list(splits.values())))
    except V2CError as err:
        return [*lines, f"Previous export `{previous.name}` could not be read ({err}).", ""]
    totals = {c: sum(counts[c] for counts in summary.values()) for c in CHANGES}
    lines += [f"Compared with `{previous.name}`: {totals['added']} clips added, {totals['removed']} removed, "
              f"{totals['changed']} changed (`v2c export diff {previous.name} {name}` lists them).", "",
              "| split | added | removed | changed |", "|---|---:|---:|---:|"]  # fmt: skip
    lines += [f"| {split} | {c['added']} | {c['removed']} | {c['changed']} |" for split, c in summary.items()]
    return [*lines, ""]


# ---- the terminal -----------------------------------------------------------------------------------
def _plain(value: object) -> str:
    return " ".join(str(value).split()) if value not in (None, "") else "-"


def print_diff(diff: ExportDiff, *, limit: int = 30, console=None) -> None:
    """Print the per-split counts and the first ``limit`` changed clips: as tables (rich) on a terminal,
    as plain tab-separated columns otherwise (piped into grep, less, a file), where nothing wraps. Clip ids
    never wrap either way."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    clips = diff.clips()
    shown = {c["clip_id"] for c in clips[:limit]} if limit else set()
    changes = [] if not shown else diff.rows.filter(pc.is_in(diff.rows["clip_id"], pa.array(sorted(shown)))).to_pylist()
    detail_rows = []
    for row in changes:
        revision = f" (r{row['revision']})" if row["revision"] is not None else ""
        detail_rows.append([row["clip_id"], row["change"], row["field"] or "command", row["before"] or "-",
                            row["after"] or "-", (row["reviewer"] or "-") + revision,
                            (row["decided_at"] or "")[:19].replace("T", " ")])  # fmt: skip
    count_rows = [[split, *(str(c[k]) for k in CHANGES)] for split, c in diff.summary.items()]
    count_rows.append(["all", *(str(v) for v in diff.totals.values())])
    detail_title = f"changes (first {len(shown)} of {len(clips)} clips; --out writes them all)"
    detail_header = ["clip", "change", "field", "before", "after", "decided by", "at"]
    if not console.is_terminal:
        lines = [f"# export diff {diff.a} -> {diff.b}", "\t".join(["split", *CHANGES])]
        lines += ["\t".join(row) for row in count_rows]
        if detail_rows:
            lines += ["", f"# {detail_title}", "\t".join(detail_header)]
            lines += ["\t".join(_plain(v) for v in row) for row in detail_rows]
        console.file.write("\n".join(lines) + "\n")
        console.file.flush()
        return
    counts = Table(title=f"export diff {diff.a} -> {diff.b}")
    for column in ("split", *CHANGES):
        counts.add_column(column, justify="left" if column == "split" else "right")
    for row in count_rows:
        counts.add_row(*row, style="bold" if row[0] == "all" else None)
    console.print(counts)
    if not detail_rows:
        return
    detail = Table(title=detail_title)
    id_width = max(len(row[0]) for row in detail_rows)
    for column in detail_header:  # the clip column is as wide as its longest id: an id is never cut across lines
        detail.add_column(column, overflow="fold", no_wrap=column == "clip",
                          min_width=id_width if column == "clip" else None)  # fmt: skip
    for row in detail_rows:
        detail.add_row(*row)
    console.print(detail)
