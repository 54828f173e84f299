"""Export diff: two real exports of one workspace, three known changes between them, and nothing else."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from v2c_data import schema
from v2c_data.cli import cli
from v2c_data.export import ExportError, export_workspace
from v2c_data.export_diff import (
    DIFF,
    ExportDiffError,
    change_counts,
    diff_exports,
    diff_tables,
    previous_export,
    read_export,
    summarise,
)
from v2c_data.review.store import ReviewStore
from v2c_data.workspace import Workspace


def _clip(clip_id, split, source_split, primitive=None, obj=None, object_set="standard"):
    source = clip_id.split(":")[0]
    return {"clip_id": clip_id, "source": source, "source_split": source_split, "split": split,
            "video_path": f"videos/{clip_id.split(':')[1]}.webm", "primitive": primitive, "object": obj,
            "command": f"{primitive} {obj}" if primitive else None, "object_set": object_set}  # fmt: skip


CLIPS = [
    _clip("ssv2:1", "train", "train", "pick", "cup"),
    _clip("ssv2:2", "train", "train", "push", "box"),
    _clip("ssv2:3", "test", "validation", "open", "box"),
    _clip("ssv2:4", "unlabelled", "test"),
    _clip("self:aa", "self", "self", "drop", "spoon"),
    _clip("self:bb", "unlabelled", "self"),
]


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    workspace = Workspace.create(tmp_path / "ws", name="diffs")
    workspace.write_clips(schema.from_rows(CLIPS, schema.CLIPS, "test clips"))
    with ReviewStore.open(workspace) as store:
        store.record("ssv2:3", "ana", "accepted", action="open", object="box")  # reviewed, unchanged content
    export_workspace(workspace, "v1")
    with ReviewStore.open(workspace) as store:
        store.record("ssv2:1", "ana", "corrected", action="pick", object="spoon")  # 1. changed
        store.record("ssv2:2", "ben", "rejected", note="no push")  # 2. removed
        store.record("self:bb", "ben", "accepted", action="open", object="pot")  # 3. added
        store.record("ssv2:4", "ben", "skipped")  # no change
        store.record("ssv2:3", "ben", "flagged", note="check")  # flagged: back to its label, same content
    export_workspace(workspace, "v2")
    return workspace


def test_diff_lists_exactly_the_three_changes(ws: Workspace):
    diff = diff_exports("v1", "v2", ws)
    clips = {c["clip_id"]: c for c in diff.clips()}
    assert sorted(clips) == ["self:bb", "ssv2:1", "ssv2:2"]
    with ReviewStore.open(ws) as store:
        journal = {cid: store.latest_decision(cid) for cid in clips}

    changed = clips["ssv2:1"]
    assert changed["change"] == "changed" and changed["split_before"] == changed["split_after"] == "train"
    assert changed["fields"] == {"object": {"before": "cup", "after": "spoon"},
                                 "command": {"before": "pick cup", "after": "pick spoon"}}  # fmt: skip
    assert (changed["reviewer"], changed["revision"], changed["decided_at"], changed["status"]) == (
        "ana", journal["ssv2:1"].revision, journal["ssv2:1"].created_at, "corrected")

    removed = clips["ssv2:2"]
    assert removed["change"] == "removed" and removed["split_before"] == "train" and removed["split_after"] is None
    assert removed["command"] == "push box" and removed["fields"] == {}
    assert (removed["reviewer"], removed["status"], removed["revision"]) == ("ben", "rejected",
                                                                           journal["ssv2:2"].revision)

    added = clips["self:bb"]
    assert added["change"] == "added" and added["split_after"] == "self" and added["command"] == "open pot"
    assert added["reviewer"] == "ben" and added["status"] == "accepted"

    assert diff.summary["train"] == {"added": 0, "removed": 1, "changed": 1}
    assert diff.summary["self"] == {"added": 1, "removed": 0, "changed": 0}
    assert diff.summary["test"] == diff.summary["test_novel"] == {"added": 0, "removed": 0, "changed": 0}
    assert diff.totals == {"added": 1, "removed": 1, "changed": 1}


def test_a_moved_clip_is_changed_with_its_split(ws: Workspace):
    with ReviewStore.open(ws) as store:
        store.record("ssv2:1", "cara", "corrected", action="pick", object="carrot", base_revision=2)
    export_workspace(ws, "v3")
    diff = diff_exports("v2", "v3", ws)
    [clip] = diff.clips()
    assert clip["split_before"] == "train" and clip["split_after"] == "test_novel"
    assert set(clip["fields"]) == {"split", "object", "command", "object_set"} and clip["reviewer"] == "cara"
    assert diff.summary["test_novel"]["changed"] == 1 and diff.summary["train"]["changed"] == 0
    for a, b in [("v1", "v2"), ("v2", "v3"), ("v1", "v3"), ("v3", "v1")]:  # the card's counting shortcut
        rows_a, rows_b = read_export(ws.exports_dir / a), read_export(ws.exports_dir / b)
        assert change_counts(rows_a, rows_b) == summarise(diff_tables(rows_a, rows_b))


def test_json_parquet_and_cli_from_another_folder(ws: Workspace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(cli, ["export", "diff", "v1", "v2", "--workspace", "ws", "--out", "out"])
    assert result.exit_code == 0, result.output
    assert "export diff v1 -> v2" in result.output and "ssv2:1" in result.output and "spoon" in result.output
    data = json.loads((tmp_path / "out" / "export_diff.json").read_text())
    assert data["totals"] == {"added": 1, "removed": 1, "changed": 1}
    assert [c["clip_id"] for c in data["clips"]] == ["self:bb", "ssv2:1", "ssv2:2"]
    table = pq.read_table(tmp_path / "out" / "export_diff.parquet")
    assert table.schema.equals(DIFF) and table.num_rows == 4  # added, 2 fields changed, removed
    assert table.column("field").to_pylist() == [None, "object", "command", None]
    # two folders, no --workspace: found to be exports of one workspace, so the journal is still read
    folders = CliRunner().invoke(cli, ["export", "diff", "ws/exports/v1", "ws/exports/v2", "--limit", "0"])
    assert folders.exit_code == 0 and "all\t1\t1\t1" in folders.output.splitlines()


def test_piped_output_is_plain_columns_and_ids_never_wrap(ws: Workspace, tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    piped = CliRunner().invoke(cli, ["export", "diff", "v1", "v2", "--workspace", "ws"])  # stdout not a terminal
    lines = piped.output.splitlines()
    assert piped.exit_code == 0 and lines[:2] == ["# export diff v1 -> v2", "split\tadded\tremoved\tchanged"]
    assert "clip\tchange\tfield\tbefore\tafter\tdecided by\tat" in lines and not any("│" in line for line in lines)
    changed = [line.split("\t") for line in lines if line.startswith("ssv2:1\t")]
    assert [row[:5] for row in changed] == [["ssv2:1", "changed", "object", "cup", "spoon"],
                                            ["ssv2:1", "changed", "command", "pick cup", "pick spoon"]]
    # on a narrow terminal the table folds other columns, never an id
    import io

    from rich.console import Console

    from v2c_data.export_diff import print_diff

    out = io.StringIO()
    narrow = Console(file=out, width=40, force_terminal=True, color_system=None)
    print_diff(diff_exports("v1", "v2", ws), console=narrow)
    assert all(clip in out.getvalue() for clip in ("ssv2:1", "ssv2:2", "self:bb"))


def test_folders_outside_a_workspace_use_the_rows_own_reviewer(ws: Workspace, tmp_path: Path):
    for name in ("v1", "v2"):
        shutil.copytree(ws.exports_dir / name, tmp_path / "copies" / name)
    diff = diff_exports(tmp_path / "copies" / "v1", tmp_path / "copies" / "v2")
    clips = {c["clip_id"]: c for c in diff.clips()}
    assert clips["ssv2:1"]["reviewer"] == "ana" and clips["ssv2:1"]["status"] == "reviewed"
    assert clips["ssv2:2"]["reviewer"] is None  # removed, and no journal to say why


def test_same_export_has_no_changes(ws: Workspace):
    diff = diff_exports("v2", "v2", ws)
    assert diff.rows.num_rows == 0 and diff.totals == {"added": 0, "removed": 0, "changed": 0}


def test_bad_exports_are_named(ws: Workspace):
    with pytest.raises(ExportDiffError, match="export 'v9': no export folder with a manifest.json found"):
        diff_exports("v1", "v9", ws)
    with (ws.exports_dir / "v2" / "train.parquet").open("ab") as fh:
        fh.write(b"tampered")
    with pytest.raises(ExportError, match="train.parquet: changed since it was exported"):
        diff_exports("v1", "v2", ws)
    result = CliRunner().invoke(cli, ["export", "diff", "v1", "nope", "--workspace", str(ws.root)])
    assert result.exit_code == 1 and "export 'nope'" in str(result.exception)


def test_card_names_the_previous_export_and_summarises(ws: Workspace):
    assert previous_export(ws, "v3") == ws.exports_dir / "v2"
    card = (ws.exports_dir / "v2" / "README.md").read_text(encoding="utf-8")
    assert "## Changes since the previous export" in card
    assert "Compared with `v1`: 1 clips added, 1 removed, 1 changed (`v2c export diff v1 v2` lists them)." in card
    assert "| train | 0 | 1 | 1 |" in card and "| self | 1 | 0 | 0 |" in card
    first = (ws.exports_dir / "v1" / "README.md").read_text(encoding="utf-8")
    assert "None: this is the workspace's first export." in first


def test_export_command_still_writes_and_a_workspace_may_be_named_diff(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Workspace.create(tmp_path / "diff").write_clips(schema.from_rows(CLIPS, schema.CLIPS, "clips"))
    result = CliRunner().invoke(cli, ["export", "diff", "--name", "v1"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "diff" / "exports" / "v1" / "manifest.json").is_file()
    usage = CliRunner().invoke(cli, ["export", "diff", "only-one"])
    assert usage.exit_code == 2 and "Missing argument 'B'" in usage.output
    assert "v2c export diff A B" in CliRunner().invoke(cli, ["export", "--help"]).output
