import shutil
import subprocess
import sys
import textwrap

import pyarrow as pa
import pytest

from v2c_data import schema
from v2c_data.testing import make_clips
from v2c_data.workspace import (
    Workspace,
    WorkspaceError,
    WorkspaceLocked,
    atomic_path,
    write_json_atomic,
    write_parquet_atomic,
)


def test_open_a_folder_that_is_not_a_workspace(tmp_path):
    with pytest.raises(WorkspaceError, match="not a v2c workspace"):
        Workspace.open(tmp_path)


def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path):
    path = tmp_path / "table.parquet"
    good = pa.table({"clip_id": ["ssv2:1"]})
    one_column = pa.schema([("clip_id", pa.string())])
    write_parquet_atomic(path, good, one_column)
    before = path.read_bytes()
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        tmp.write_bytes(b"half a parq")
        raise RuntimeError("killed mid-write")
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.parquet"]


def test_schema_is_checked_on_write(tmp_path):
    ws = Workspace.create(tmp_path)
    with pytest.raises(schema.SchemaError, match="missing columns"):
        ws.write_clips(pa.table({"clip_id": ["ssv2:1"]}))
    assert not ws.clips_path.exists()


def test_a_second_writer_gets_a_clear_lock_error(tmp_path):
    ws = Workspace.create(tmp_path)
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(f"""
            import sys, time
            from v2c_data.workspace import Workspace
            with Workspace.open({str(tmp_path)!r}).lock():
                print("locked", flush=True)
                sys.stdin.readline()
        """)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(WorkspaceLocked, match="another v2c process is writing this workspace"), ws.lock():
            pass
    finally:
        holder.communicate("\n", timeout=30)
    with ws.lock():
        pass


def test_the_workspace_lock_and_the_filelock_package_see_each_other(tmp_path):
    """Workspace.lock takes a flock of `.lock` itself (no filelock import on the way to a command's workers):
    a filelock.FileLock on the same file (v2c learn's run lock, older v2c) and it exclude each other, and the
    file stays in place after release."""
    import filelock

    ws = Workspace.create(tmp_path)
    with ws.lock(), pytest.raises(filelock.Timeout):
        filelock.FileLock(str(tmp_path / ".lock"), timeout=0).acquire()
    with filelock.FileLock(str(tmp_path / ".lock"), timeout=0):
        with pytest.raises(WorkspaceLocked, match="another v2c process is writing this workspace"), ws.lock():
            pass
    with ws.lock():
        pass
    assert (tmp_path / ".lock").is_file()


def test_clip_media_dir_rejects_traversal(tmp_path):
    ws = Workspace.create(tmp_path)
    assert ws.clip_media_dir("ssv2:123") == ws.media_dir / "ssv2" / "123"
    for bad in ("ssv2:..", "ssv2:a/../../x", "other:1", "ssv2:"):
        with pytest.raises(WorkspaceError):
            ws.clip_media_dir(bad)


def _old_workspace(root, video_paths):
    """A workspace as an older v2c wrote it: no ``paths`` rule in workspace.json, paths as given."""
    ws = Workspace.create(root)
    meta = ws.load_meta()
    meta.pop("paths")
    write_json_atomic(ws.meta_path, meta)
    ws.write_clips(make_clips(*({"video_path": p} for p in video_paths)))
    return ws


def test_stored_paths_are_relative_inside_the_workspace_and_resolve_after_a_move(tmp_path):
    ws = Workspace.create(tmp_path / "ws")
    inside, outside = ws.root / "sources" / "a.webm", tmp_path / "elsewhere" / "b.webm"
    assert ws.stored_path(inside) == "sources/a.webm" and ws.stored_path(outside) == str(outside)
    ws.write_clips(make_clips({"video_path": ws.stored_path(inside)}, {"video_path": str(outside)},
                              {"video_path": None}))  # fmt: skip
    moved = Workspace.open(shutil.move(ws.root, tmp_path / "moved"))
    rows = moved.load_clips().to_pylist()
    assert [moved.resolve_video(r) for r in rows] == [moved.root / "sources" / "a.webm", outside, None]
    assert moved.resolve_video(rows[0], video_root=tmp_path / "videos") == tmp_path / "videos" / "sources" / "a.webm"


def test_an_old_workspace_says_how_to_fix_it_and_doctor_fixes_it(tmp_path, monkeypatch, capsys):
    from v2c_data.cli import main

    monkeypatch.chdir(tmp_path)
    ws = _old_workspace(tmp_path / "demo-workspace", ["demo-workspace/sources/1.webm", "gone/2.webm"])
    (ws.root / "sources").mkdir()
    (ws.root / "sources" / "1.webm").write_bytes(b"x")
    with pytest.raises(WorkspaceError, match=r"older v2c.*`v2c doctor .*demo-workspace --fix-paths`"):
        ws.resolve_video(ws.load_clips().to_pylist()[0])
    main(["doctor", "demo-workspace"])
    out = capsys.readouterr().out
    assert ("2 clips; video paths old (relative to the build's folder) (2 relative, 0 absolute): 0 found, "
            "2 missing") in out
    assert "--fix-paths" in out
    monkeypatch.chdir(tmp_path / "demo-workspace" / "sources")  # not where the build ran: found by folder name
    main(["doctor", str(ws.root), "--fix-paths"])
    out = capsys.readouterr().out
    assert "1 video paths rewritten, 0 already right, 1 not found anywhere" in out
    assert not ws.legacy_paths
    assert ws.load_clips()["video_path"].to_pylist() == ["sources/1.webm", "gone/2.webm"]
    assert ws.resolve_video("gone/2.webm") == ws.root / "gone" / "2.webm"  # now simply a missing file


def test_doctor_counts_absolute_paths_of_videos_outside_the_workspace(tmp_path, capsys):
    from v2c_data.cli import main

    ws = Workspace.create(tmp_path / "ws")
    outside = tmp_path / "phone" / "IMG_1.mov"
    outside.parent.mkdir()
    outside.write_bytes(b"x")
    (ws.root / "media").mkdir()
    (ws.root / "media" / "a.webm").write_bytes(b"x")
    rows = [{"clip_id": "self:aa", "source": "self", "video_path": str(outside)},
            {"clip_id": "ssv2:1", "source": "ssv2", "video_path": "media/a.webm"}]  # fmt: skip
    ws.write_clips(schema.from_rows(rows, schema.CLIPS, "clips"))
    main(["doctor", str(ws.root)])
    out = capsys.readouterr().out
    assert "video paths relative inside the workspace, else absolute (1 relative, 1 absolute): 2 found" in out


def test_a_rebuild_marks_an_old_workspace_current(tmp_path):
    ws = _old_workspace(tmp_path / "ws", ["/abs/1.webm"])
    ws.replace_clips(make_clips({"clip_id": "ssv2:9"}))
    assert not ws.legacy_paths


def test_update_clips_keeps_row_order_and_refuses_unknown_ids(tmp_path):
    ws = Workspace.create(tmp_path)
    ws.write_clips(make_clips({"clip_id": "ssv2:3"}, {"clip_id": "ssv2:1"}, {"clip_id": "ssv2:2"}))
    changed = {**ws.load_clips().to_pylist()[1], "keyframes": [4, 9]}
    ws.update_clips([changed])
    clips = ws.load_clips()
    assert clips["clip_id"].to_pylist() == ["ssv2:3", "ssv2:1", "ssv2:2"]
    assert clips["keyframes"].to_pylist() == [None, [4, 9], None]
    with pytest.raises(WorkspaceError, match=r"clips.parquet: keyframes: no clip ssv2:7"):
        ws.update_clips([{**changed, "clip_id": "ssv2:7"}], "keyframes")
