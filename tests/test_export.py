"""Export: ground truth per split from labels and review decisions, card, manifest, atomic folder, loaders."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from v2c_data import export as export_module
from v2c_data import schema
from v2c_data.cli import cli
from v2c_data.export import ExportError, export_workspace, ground_truth, load_export
from v2c_data.objects import clip_object_set
from v2c_data.review.store import DECISIONS, ReviewStore
from v2c_data.schema import SchemaError
from v2c_data.workspace import Workspace, exchange_paths


def _clip(clip_id, split, source_split, primitive=None, obj=None, prep=None, target=None, object_set="standard"):
    from v2c_data.commands import render_command

    source = clip_id.split(":")[0]
    command = render_command(primitive, obj, prep, target) if primitive else None
    return {"clip_id": clip_id, "source": source, "source_split": source_split, "split": split,
            "video_path": f"videos/{clip_id.split(':')[1]}.webm", "primitive": primitive, "object": obj,
            "preposition": prep, "target": target, "command": command, "object_set": object_set}  # fmt: skip


CLIPS = [
    _clip("ssv2:1", "train", "train", "pick", "cup"),
    _clip("ssv2:2", "train", "train", "put", "apple", "into", "bowl"),
    _clip("ssv2:3", "train", "train", "push", "box"),
    _clip("ssv2:4", "test", "validation", "open", "box"),
    _clip("ssv2:5", "test_novel", "validation", "pick", "carrot", object_set="novel"),
    _clip("ssv2:6", "excluded", "train"),
    _clip("ssv2:7", "unlabelled", "test"),
    _clip("ssv2:8", "unlabelled", "test"),
    _clip("self:aa", "self", "self", "drop", "spoon"),
    _clip("self:bb", "unlabelled", "self"),
    _clip("ssv2:9", "train", "train", "touch", "plate"),
]


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    workspace = Workspace.create(tmp_path / "ws", name="demo")
    workspace.write_clips(schema.from_rows(CLIPS, schema.CLIPS, "test clips"))
    workspace.update_meta(mapping={"profile": "strict", "version": 1})
    return workspace


def _review(ws: Workspace) -> None:
    with ReviewStore.open(ws) as store:
        store.record("ssv2:1", "ana", "accepted", action="pick", object="cup")
        store.record("ssv2:2", "ana", "corrected", action="put", object="carrot", preposition="into", target="bowl")
        store.record("ssv2:3", "ben", "rejected", note="not a push")
        store.record("ssv2:4", "ben", "flagged", note="<script>alert(1)</script> | two objects?")
        store.record("ssv2:6", "ana", "corrected", action="pick", object="cup")  # excluded, reviewed: re-included
        store.record("ssv2:7", "ana", "corrected", action="pick", object="spoon")
        store.record("ssv2:8", "ana", "corrected", action="move", object="lemon", target="plate")
        store.record("self:bb", "ben", "accepted", action="open", object="pot")
        store.record("ssv2:9", "ana", "rejected")
        store.undo_last("ana", clip_id="ssv2:9")  # undone: back to its label


def _rows(result_path: Path, split: str) -> dict[str, dict]:
    return {row["clip_id"]: row for row in load_export(result_path, split).to_pylist()}


def test_label_only_export(ws: Workspace):
    result = export_workspace(ws, "v1")
    assert result.rows == {"train": 4, "test": 1, "test_novel": 1, "self": 1}
    train = _rows(result.path, "train")
    assert train["ssv2:2"] == {
        "clip_id": "ssv2:2", "video_path": "videos/2.webm", "split": "train", "action": "put", "action_id": 3,
        "object": "apple", "preposition": "into", "target": "bowl", "command": "put apple into bowl",
        "object_set": "standard", "provenance": "label", "reviewer": None, "reviewed_at": None, "revision": None,
        "flag_note": None,
    }  # fmt: skip
    everything = {cid for split in schema.EXPORT_SPLITS for cid in _rows(result.path, split)}
    assert not everything & {"ssv2:6", "ssv2:7", "ssv2:8", "self:bb"}  # excluded and unlabelled stay out
    assert not ws.review_db_path.exists()  # exporting does not create a journal
    card = (result.path / "README.md").read_text(encoding="utf-8")  # self:aa's label is its own, not SSv2's
    assert "the rest come from the clip's own label (`provenance = label`): 6 from the SSv2 label, 1 from the " \
           "self-recorded clips' labels (given at ingest)" in card


def test_review_decisions_become_ground_truth(ws: Workspace):
    _review(ws)
    result = export_workspace(ws, "v2")
    train, test = _rows(result.path, "train"), _rows(result.path, "test")
    novel, own = _rows(result.path, "test_novel"), _rows(result.path, "self")
    assert sorted(train) == ["ssv2:1", "ssv2:6", "ssv2:9"]
    assert train["ssv2:6"]["command"] == "pick cup" and train["ssv2:6"]["provenance"] == "reviewed"
    assert train["ssv2:1"]["provenance"] == "reviewed" and train["ssv2:1"]["reviewer"] == "ana"
    assert train["ssv2:1"]["revision"] == 1 and train["ssv2:1"]["reviewed_at"].endswith("Z")
    assert train["ssv2:9"]["provenance"] == "label"  # its rejection was undone
    # a train clip corrected to a novel object can never stay in train
    assert novel["ssv2:2"]["command"] == "put carrot into bowl" and novel["ssv2:2"]["object_set"] == "novel"
    assert novel["ssv2:8"]["command"] == "move lemon to plate"  # reviewed test-list clip, novel object
    assert sorted(novel) == ["ssv2:2", "ssv2:5", "ssv2:8"]
    assert sorted(test) == ["ssv2:4", "ssv2:7"]
    assert test["ssv2:4"]["provenance"] == "label"  # flagged: kept from its label, listed in the card
    assert test["ssv2:4"]["flag_note"] == "<script>alert(1)</script> | two objects?"
    assert test["ssv2:7"]["flag_note"] is None
    assert test["ssv2:7"]["command"] == "pick spoon"
    assert own["self:bb"]["command"] == "open pot" and own["self:bb"]["object_set"] == "novel"
    assert sorted(own) == ["self:aa", "self:bb"]
    everything = [cid for split in schema.EXPORT_SPLITS for cid in _rows(result.path, split)]
    assert "ssv2:3" not in everything  # rejected
    assert len(everything) == len(set(everything))

    card = (result.path / "README.md").read_text(encoding="utf-8")
    assert "train -> test_novel: 1" in card and "excluded -> train: 1" in card
    assert "rejected clips left out: 1" in card
    assert "| ssv2:4 | ben | yes | &lt;script&gt;alert(1)&lt;/script&gt; \\| two objects? |" in card
    assert "<script>" not in card
    assert '"profile": "strict"' in card
    assert "| **all** | 3 | 2 | 3 | 2 | 10 |" in card
    assert (result.path / "counts.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_manifest_checksums_every_file(ws: Workspace):
    result = export_workspace(ws, "v1")
    manifest = json.loads((result.path / "manifest.json").read_text())
    assert set(manifest["files"]) == {f"{s}.parquet" for s in schema.EXPORT_SPLITS} | {"README.md", "counts.png"}
    for name, entry in manifest["files"].items():
        data = (result.path / name).read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest() and entry["size"] == len(data)
    assert manifest["files"]["train.parquet"]["rows"] == 4
    assert sorted(p.name for p in result.path.iterdir()) == sorted([*manifest["files"], "manifest.json"])


@pytest.mark.parametrize(("umask", "file_mode", "dir_mode"), [(0o022, 0o644, 0o755), (0o027, 0o640, 0o750)])
def test_files_and_folders_follow_the_umask(tmp_path: Path, umask: int, file_mode: int, dir_mode: int):
    old = os.umask(umask)
    try:
        ws = Workspace.create(tmp_path / "ws")
        ws.write_clips(schema.from_rows(CLIPS, schema.CLIPS, "clips"))
        result = export_workspace(ws, "v1")
    finally:
        os.umask(old)
    mode = lambda path: path.stat().st_mode & 0o777  # noqa: E731
    assert mode(ws.clips_path) == file_mode and mode(ws.meta_path) == file_mode
    assert mode(result.path) == dir_mode
    assert {p.name: mode(p) for p in result.path.iterdir()} == {p.name: file_mode for p in result.path.iterdir()}


def test_export_loads_with_datasets_and_pandas(ws: Workspace):
    datasets = pytest.importorskip("datasets")
    _review(ws)
    result = export_workspace(ws, "hf")
    files = export_module.data_files(result.path)
    assert files == {split: str(result.path / f"{split}.parquet") for split in schema.EXPORT_SPLITS}
    loaded = datasets.load_dataset("parquet", data_files=files, cache_dir=str(ws.root / "hf-cache"))
    assert {split: loaded[split].num_rows for split in loaded} == {"train": 3, "test": 2, "test_novel": 3, "self": 2}
    assert loaded["train"].column_names == schema.EXPORT.names
    assert loaded["test_novel"]["command"] == ["put carrot into bowl", "pick carrot", "move lemon to plate"]
    from_card = datasets.load_dataset(str(result.path), cache_dir=str(ws.root / "hf-cache-card"))  # card's configs
    assert {split: from_card[split]["clip_id"] for split in from_card} == {s: loaded[s]["clip_id"] for s in loaded}
    frame = pd.read_parquet(result.path / "test.parquet")
    assert frame["clip_id"].tolist() == ["ssv2:4", "ssv2:7"] and frame["action_id"].tolist() == [4, 1]


def test_empty_splits_are_written_and_left_out_of_the_loaders(tmp_path: Path):
    datasets = pytest.importorskip("datasets")
    ws = Workspace.create(tmp_path / "ws")
    ws.write_clips(schema.from_rows([_clip("ssv2:1", "train", "train", "pick", "cup")], schema.CLIPS, "clips"))
    result = export_workspace(ws, "v1")
    assert result.rows == {"train": 1, "test": 0, "test_novel": 0, "self": 0}
    empty = pd.read_parquet(result.path / "test.parquet")
    assert empty.empty and list(empty.columns) == schema.EXPORT.names
    files = export_module.data_files(result.path)
    assert list(files) == ["train"]
    loaded = datasets.load_dataset("parquet", data_files=files, cache_dir=str(tmp_path / "hf-cache"))
    assert loaded["train"]["command"] == ["pick cup"]
    card = (result.path / "README.md").read_text()
    assert "not recorded" in card and "- split: test\n" not in card and "- split: train\n" in card


def test_an_existing_export_is_kept_unless_forced(ws: Workspace):
    first = export_workspace(ws, "v1")
    before = (first.path / "manifest.json").read_bytes()
    with pytest.raises(ExportError, match="export 'v1' exists; choose another --name or pass --force"):
        export_workspace(ws, "v1")
    assert (first.path / "manifest.json").read_bytes() == before
    _review(ws)
    second = export_workspace(ws, "v1", force=True)
    assert second.rows["test_novel"] == 3
    assert [p.name for p in ws.exports_dir.iterdir()] == ["v1"]  # no temp or old folders left


def test_a_failed_export_leaves_nothing_behind(ws: Workspace, monkeypatch: pytest.MonkeyPatch):
    export_workspace(ws, "v1")
    before = {p.name: p.read_bytes() for p in (ws.exports_dir / "v1").iterdir()}

    def broken_chart(counts, path):
        raise OSError(f"{path}: disk full")

    monkeypatch.setattr(export_module, "_write_chart", broken_chart)
    with pytest.raises(OSError, match="disk full"):
        export_workspace(ws, "v2")
    with pytest.raises(OSError, match="disk full"):
        export_workspace(ws, "v1", force=True)
    assert [p.name for p in ws.exports_dir.iterdir()] == ["v1"]
    assert {p.name: p.read_bytes() for p in (ws.exports_dir / "v1").iterdir()} == before


@pytest.mark.parametrize("name", ["", ".hidden", "../escape", "a/b", "x" * 101, "v 1"])
def test_bad_export_names_are_refused(ws: Workspace, name: str):
    with pytest.raises(ExportError, match="export name"):
        export_workspace(ws, name)
    assert not ws.exports_dir.exists()


def test_load_export_detects_a_changed_file(ws: Workspace):
    result = export_workspace(ws, "v1")
    path = result.path / "train.parquet"
    path.chmod(0o644)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one changed byte, same size
    path.write_bytes(bytes(data))
    with pytest.raises(ExportError, match=r"train.parquet: changed since it was exported \(sha256 .*manifest"):
        load_export(result.path, "train")
    assert load_export(result.path, "test").num_rows == result.rows["test"]  # the others still read
    with pytest.raises(ExportError, match="split 'dev' is not one of"):
        load_export(result.path, "dev")
    (result.path / "test.parquet").unlink()
    with pytest.raises(ExportError, match=r"test.parquet: missing from the export"):
        load_export(result.path, "test")
    (result.path / "manifest.json").write_bytes(b"\xff\xfe not json")
    with pytest.raises(ExportError, match=r"manifest.json: not a readable export manifest"):
        load_export(result.path, "self")


def test_load_export_without_verify_still_checks_the_schema(ws: Workspace):
    import pyarrow as pa
    import pyarrow.parquet as pq

    result = export_workspace(ws, "v1")
    path = result.path / "train.parquet"
    path.chmod(0o644)
    pq.write_table(pa.table({"clip_id": ["ssv2:1"]}), path)
    with pytest.raises(SchemaError, match=r"train.parquet: missing columns"):
        load_export(result.path, "train", verify=False)


def test_cli_export(ws: Workspace):
    runner = CliRunner()
    ok = runner.invoke(cli, ["export", str(ws.root), "--name", "cli"])
    assert ok.exit_code == 0, ok.output
    assert "exported to" in ok.output and "train 4, test 1, test_novel 1, self 1" in ok.output
    again = runner.invoke(cli, ["export", str(ws.root), "--name", "cli"])
    assert again.exit_code == 1 and "pass --force" in str(again.exception)
    assert runner.invoke(cli, ["export", str(ws.root), "--name", "cli", "--force"]).exit_code == 0
    missing = runner.invoke(cli, ["export", str(ws.root)])
    assert missing.exit_code == 2 and "--name" in missing.output


def test_cli_main_prints_one_line_errors(ws: Workspace, capsys: pytest.CaptureFixture):
    from v2c_data.cli import main

    main(["export", str(ws.root), "--name", "v1"])
    with pytest.raises(SystemExit) as exit_info:
        main(["export", str(ws.root), "--name", "v1"])
    assert exit_info.value.code == 1
    assert "export 'v1' exists" in capsys.readouterr().err


def test_export_of_the_built_sample_workspace(sample_workspace: Workspace):
    clips = sample_workspace.load_clips().to_pandas()
    train_ids = clips.loc[clips["split"].eq("train"), "clip_id"].tolist()
    with ReviewStore.open(sample_workspace) as store:
        store.record(train_ids[0], "ana", "corrected", action="pick", object="a bunch of grapes")
        store.record(train_ids[1], "ana", "rejected")
    result = export_workspace(sample_workspace, "sample")
    labelled = clips["split"].isin(schema.EXPORT_SPLITS)
    assert sum(result.rows.values()) == int(labelled.sum()) - 1  # the rejected clip is left out
    tables = {split: load_export(result.path, split).to_pandas() for split in schema.EXPORT_SPLITS}
    assert not tables["train"]["object_set"].eq("novel").any()
    assert tables["test_novel"].set_index("clip_id").loc[train_ids[0], "command"] == "pick grape"
    card = (result.path / "README.md").read_text()
    assert '"profile": "strict"' in card and "train -> test_novel: 1" in card


def test_decisions_of_clips_no_longer_in_the_workspace_are_counted_not_exported(ws: Workspace):
    with ReviewStore(ws.review_db_path) as store:  # no clip check: a journal from an older build
        store.record("ssv2:gone", "ana", "accepted", action="pick", object="cup")
    result = export_workspace(ws, "v1")
    assert "ssv2:gone" not in {cid for split in schema.EXPORT_SPLITS for cid in _rows(result.path, split)}
    assert "decisions of clips no longer in the workspace (ignored): 1" in (result.path / "README.md").read_text()


NAMES = ["cup", "box", "apple", "carrot", "lemon", "pot", "pen"]
SPLITS = [("train", "train"), ("test", "validation"), ("test_novel", "train"), ("test_novel", "validation"),
          ("excluded", "train"), ("unlabelled", "test"), ("self", "self"), ("unlabelled", "self")]  # fmt: skip


@st.composite
def clips_and_decisions(draw):
    clips, decisions = [], []
    for i in range(draw(st.integers(1, 12))):
        split, source_split = draw(st.sampled_from(SPLITS))
        obj, target = draw(st.sampled_from(NAMES)), draw(st.sampled_from([None, *NAMES]))
        prefix = "self:h" if source_split == "self" else "ssv2:"
        labelled = split not in ("excluded", "unlabelled")
        object_set = clip_object_set(obj, target)
        if labelled and split != "self":  # the build's own rule, so the label rows are consistent
            split = "test_novel" if object_set == "novel" else {"train": "train", "validation": "test"}[source_split]
        clip = _clip(f"{prefix}{i}", split, source_split, *(("put", obj, "into", target) if labelled else ()),
                     object_set=object_set)  # fmt: skip
        clips.append(clip)
        status = draw(st.sampled_from([None, "accepted", "corrected", "rejected", "flagged", "undone"]))
        if status:
            fields = ({"action": draw(st.sampled_from(schema.PRIMITIVES)), "object": draw(st.sampled_from(NAMES)),
                       "target": draw(st.sampled_from([None, *NAMES]))} if status in ("accepted", "corrected")
                      else {})  # fmt: skip
            decisions.append({"revision": i + 1, "clip_id": clip["clip_id"], "reviewer": "ana", "status": status,
                              "conflict": False, "created_at": "2024-01-01T00:00:00Z", **fields})  # fmt: skip
    return clips, decisions


@settings(max_examples=60, deadline=None)
@given(clips_and_decisions())
def test_ground_truth_invariants(case):
    clips, decisions = case
    gt = ground_truth(schema.from_rows(clips, schema.CLIPS, "clips"), schema.from_rows(decisions, DECISIONS, "d"))
    by_id = {c["clip_id"]: c for c in clips}
    status = {d["clip_id"]: d["status"] for d in decisions}
    seen = []
    for split, table in gt.splits.items():
        for row in table.to_pylist():
            seen.append(row["clip_id"])
            clip = by_id[row["clip_id"]]
            reviewed = status.get(row["clip_id"]) in ("accepted", "corrected")
            assert row["split"] == split and (clip["split"] != "excluded" or reviewed)
            assert status.get(row["clip_id"]) != "rejected"
            assert row["object_set"] == clip_object_set(row["object"], row["target"])
            assert not (split in ("train", "test") and row["object_set"] == "novel")  # no novel leakage
            assert (split == "self") == (clip["source"] == "self")
            assert row["provenance"] == ("reviewed" if status.get(row["clip_id"]) in ("accepted", "corrected")
                                         else "label")  # fmt: skip
            assert schema.PRIMITIVES[row["action_id"]] == row["action"]
    assert len(seen) == len(set(seen))
    reviewed = {cid for cid, s in status.items() if s in ("accepted", "corrected")}
    expected = reviewed | {cid for cid, c in by_id.items() if c["split"] != "excluded" and status.get(cid) != "rejected"
                           and c["primitive"]}  # fmt: skip
    assert set(seen) == expected


PAUSED_EXPORT = """
import sys, time
import v2c_data.export as export

def paused(*args, **kwargs):  # the real export up to its manifest, then the process waits to be killed
    manifest = write_manifest(*args, **kwargs)
    print("written", flush=True)
    time.sleep(600)
    return manifest

write_manifest, export.write_manifest = export.write_manifest, paused
export.export_workspace(sys.argv[1], "v1", force=True)
"""


def _export_killed_at(tmp_path: Path, script: str, said: str, rows: int) -> tuple[Workspace, dict]:
    """Export v1 from ``rows`` clips, keep only a fifth, then run ``script`` (a forced re-export of v1 that prints
    ``said`` at the moment to kill it) and SIGKILL it there. Returns the workspace and v1's files before."""
    ws = Workspace.create(tmp_path / "ws")
    clips = [_clip(f"ssv2:{i}", "train", "train", "pick", "cup") for i in range(rows)]
    ws.write_clips(schema.from_rows(clips, schema.CLIPS, "clips"))
    export_workspace(ws, "v1")
    before = {p.name: p.read_bytes() for p in (ws.exports_dir / "v1").iterdir()}
    ws.write_clips(schema.from_rows(clips[: rows // 5], schema.CLIPS, "clips"))  # the new export would differ
    proc = subprocess.Popen([sys.executable, "-c", script, str(ws.root)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == said, f"the export never got to {said!r}"
        assert [p for p in ws.exports_dir.iterdir() if p.name.startswith(".v1.")], "no hidden folder"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return ws, before


def test_kill_9_during_an_export_never_leaves_a_partial_folder(tmp_path: Path):
    # Killed once the new export is written in full in its hidden folder, just before it would replace v1:
    # the kill always lands inside the export (the check below never depends on timing).
    ws, before = _export_killed_at(tmp_path, PAUSED_EXPORT, "written", rows=500)
    assert {p.name: p.read_bytes() for p in (ws.exports_dir / "v1").iterdir()} == before  # the old one, whole
    for split in schema.EXPORT_SPLITS:
        load_export(ws.exports_dir / "v1", split)  # every checksum matches
    assert [p.name for p in ws.exports_dir.iterdir() if not p.name.startswith(".")] == ["v1"]
    assert export_workspace(ws, "v1", force=True).rows["train"] == 100  # the next export replaces it


TWO_STEP_EXPORT = """
import os, sys, time
import v2c_data.export as export

rename = os.rename

def rename_then_wait(src, dst):  # the two-step replace, killed between its two renames
    rename(src, dst)
    if ".old-" in os.fspath(dst):
        print("set aside", flush=True)
        time.sleep(600)

export.exchange_paths = lambda a, b: False  # a system that cannot swap two folders atomically
os.rename = rename_then_wait
export.export_workspace(sys.argv[1], "v1", force=True)
"""


def test_a_crash_between_the_two_renames_gives_the_old_export_back(tmp_path: Path):
    ws, before = _export_killed_at(tmp_path, TWO_STEP_EXPORT, "set aside", rows=50)
    assert not (ws.exports_dir / "v1").exists()  # the crash window: the old export only under its hidden name
    with pytest.raises(ExportError, match="exists"):  # the next export gives it its name back, and asks
        export_workspace(ws, "v1")
    assert {p.name: p.read_bytes() for p in (ws.exports_dir / "v1").iterdir()} == before
    assert not list(ws.exports_dir.glob(".v1.old-*"))
    assert export_workspace(ws, "v1", force=True).rows["train"] == 10


def test_a_forced_export_swaps_the_folders_in_one_step(tmp_path: Path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("a")
    (b / "x").write_text("b")
    if not exchange_paths(a, b):  # Linux renameat2: the old and the new export are never both missing
        pytest.skip("this system or filesystem cannot swap two folders atomically")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"
    with pytest.raises(FileNotFoundError):
        exchange_paths(a, tmp_path / "missing")
