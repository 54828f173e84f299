import subprocess
import sys
import textwrap

import pyarrow as pa
import pytest

from v2c_data import schema
from v2c_data.workspace import Workspace, WorkspaceError, WorkspaceLocked, atomic_path, write_parquet_atomic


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


def test_clip_media_dir_rejects_traversal(tmp_path):
    ws = Workspace.create(tmp_path)
    assert ws.clip_media_dir("ssv2:123") == ws.media_dir / "ssv2" / "123"
    for bad in ("ssv2:..", "ssv2:a/../../x", "other:1", "ssv2:"):
        with pytest.raises(WorkspaceError):
            ws.clip_media_dir(bad)
