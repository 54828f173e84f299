"""Storing an outside tool's file: one transaction, all of it or none, each entry once (real SQLite, real files)."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from v2c_data.interop.base import ImportedDecision, InteropError, store_decisions
from v2c_data.review import store as store_module
from v2c_data.review.store import ReviewStore
from v2c_data.testing import make_clips, make_imported_decisions
from v2c_data.workspace import Workspace

NUM_CLIPS = 40


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    ws = Workspace.create(tmp_path / "ws")
    ws.write_clips(make_clips(*({"clip_id": f"ssv2:{i}"} for i in range(1, NUM_CLIPS + 1))))
    return ws


def _file(num: int, prefix: str = "t", **changes: dict) -> list[ImportedDecision]:
    return make_imported_decisions(num, prefix, NUM_CLIPS, **changes)


def _journal(ws: Workspace) -> list[dict]:
    with ReviewStore.open(ws) as store:
        return store.to_table().to_pylist()


def test_a_reimport_stores_nothing(ws: Workspace):
    first = store_decisions(ws, _file(12), source="tasks.json")
    assert (first.stored, first.unchanged, first.by_status) == (12, 0, {"accepted": 4, "corrected": 4, "flagged": 4})
    before = _journal(ws)
    again = store_decisions(ws, _file(12), source="tasks.json")
    assert (again.stored, again.unchanged, again.by_status) == (0, 12, {}) and _journal(ws) == before
    twice = store_decisions(ws, _file(14) + _file(14), source="tasks.json")  # a file given twice: each entry once
    assert (twice.stored, twice.unchanged) == (2, 26) and len(_journal(ws)) == 14


def test_a_file_whose_kth_entry_is_refused_stores_none_of_it(ws: Workspace):
    with ReviewStore.open(ws) as store:  # decisions saved on the page before the import
        store.record("ssv2:1", "ben", "rejected")
        store.record("ssv2:8", "ben", "corrected", action="open", object="box")
    store_decisions(ws, _file(3, prefix="old"), source="old.json")
    before = _journal(ws)
    bad = _file(10, e7={"action": "fly"})
    with pytest.raises(InteropError, match=r"^new.json: 1 of 10 decisions refused, nothing stored:\n  task 7: clip "
                       r"ssv2:8: action 'fly' is not one of the ten primitives") as refused:  # fmt: skip
        store_decisions(ws, bad, source="new.json")
    assert str(refused.value).count("\n") == 1
    assert _journal(ws) == before  # nothing of the file; the earlier decisions untouched
    names = _file(10, e2={"status": "corrected", "action": "pick", "object": "zorblat"}, e9={"reviewer": " "})
    with pytest.raises(InteropError, match="2 of 10 decisions refused") as refused:
        store_decisions(ws, names, source="new.json")
    assert str(refused.value).splitlines()[1:] == [
        "  task 2: clip ssv2:3: object 'zorblat' is not in annotations/objects.yaml: type a known name, or import "
        "with --confirm-new to add it",
        "  task 9: clip ssv2:10: reviewer name ' ' must be 1-100 printable characters",
    ]
    assert _journal(ws) == before
    assert store_decisions(ws, _file(10), source="new.json").stored == 10


def test_another_writer_holding_the_journal_fails_the_import_with_nothing_stored(ws: Workspace, monkeypatch):
    """A second writer (a long save, another import) that takes the journal between the file's check and its write
    makes the import fail as a whole: none of the file is stored, the other writer's decision is kept."""
    monkeypatch.setattr(store_module, "BUSY_TIMEOUT_S", 0.2)
    store_decisions(ws, _file(2, prefix="old"), source="old.json")
    other = sqlite3.connect(ws.review_db_path, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    other.execute("INSERT INTO decisions (clip_id, reviewer, status, created_at) VALUES ('ssv2:5', 'ben', 'rejected', "
                  "'2026-01-01T00:00:00.000Z')")  # fmt: skip
    with pytest.raises(InteropError, match=r"^big.json: .*journal busy.*; nothing of this file was stored, import it "
                       "again$"):  # fmt: skip
        store_decisions(ws, _file(30), source="big.json")
    other.execute("COMMIT")
    other.close()
    rows = _journal(ws)
    assert [(r["reviewer"], r["decision_id"]) for r in rows] == [("ana", "old:0"), ("ana", "old:1"), ("ben", None)]
    assert store_decisions(ws, _file(30), source="big.json").stored == 30


def test_a_file_is_stored_in_one_batch_while_others_write(ws: Workspace):
    """Two imports of the same file at once and a reviewer saving beside them: the file's decisions are all
    present, each once, as consecutive revisions, and the two reports together count each entry once."""
    entries = _file(300)
    reports = []
    started = threading.Barrier(3)

    def import_file() -> None:
        started.wait()
        reports.append(store_decisions(ws, entries, source="tasks.json"))

    def review() -> None:
        with ReviewStore.open(ws) as page:
            started.wait()
            for i in range(40):
                page.record(f"ssv2:{i % NUM_CLIPS + 1}", "ben", "rejected", decision_id=f"page:{i}")

    threads = [threading.Thread(target=work) for work in (import_file, import_file, review)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sorted((r.stored, r.unchanged) for r in reports) == [(0, 300), (300, 0)]
    rows = _journal(ws)
    revisions = {r["decision_id"]: r["revision"] for r in rows}
    assert len(rows) == 340 and len(revisions) == 340  # every id once
    ours = sorted(revisions[d.decision_id] for d in entries)
    assert ours == list(range(ours[0], ours[0] + 300))  # nothing of another writer between the file's rows
