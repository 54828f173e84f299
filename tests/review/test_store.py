"""The review journal: append, latest wins, conflicts, undo, validation, crash and concurrent writers."""

from __future__ import annotations

import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from v2c_data import schema
from v2c_data.review import store as store_module
from v2c_data.review.store import DECISIONS, Decision, ReviewError, ReviewStore
from v2c_data.workspace import Workspace

CLIPS = {f"ssv2:{i}" for i in range(1, 21)}


@pytest.fixture
def store(tmp_path: Path):
    with ReviewStore(tmp_path / "review.sqlite", clip_ids=CLIPS) as opened:
        yield opened


def test_record_returns_the_stored_row_with_a_rendered_command(store: ReviewStore):
    decision = store.record(
        "ssv2:1", " ana ", "corrected", action="put", object="A Red Apple", preposition="into", target="bowls"
    )
    assert decision.revision == 1 and decision.reviewer == "ana" and not decision.conflict
    assert (decision.object, decision.target, decision.command) == ("apple", "bowl", "put apple into bowl")
    assert decision.created_at.endswith("Z")
    assert store.history("ssv2:1") == [decision]


@pytest.mark.parametrize(
    ("action", "target", "expected"),
    [
        pytest.param("pick", "bowl", ("pick spoon", None, None), id="single-object-primitive-drops-target"),
        pytest.param("move", "bowl", ("move spoon to bowl", "to", "bowl"), id="transfer-default-preposition"),
        pytest.param("pour", None, ("pour spoon", None, None), id="transfer-without-target"),
    ],
)
def test_fields_follow_the_grammar(store: ReviewStore, action, target, expected):
    decision = store.record("ssv2:2", "ana", "corrected", action=action, object="spoon", target=target)
    assert (decision.command, decision.preposition, decision.target) == expected


@pytest.mark.parametrize(
    ("clip_id", "kwargs", "match"),
    [
        pytest.param("ssv2:999", {"status": "accepted"}, "'ssv2:999' is not in this workspace", id="unknown-clip"),
        pytest.param("../etc", {"status": "rejected"}, "is not in this workspace", id="path-like-clip"),
        pytest.param("ssv2:1", {"status": "done"}, "status 'done' is not one of", id="bad-status"),
        pytest.param("ssv2:1", {"status": "undone"}, "status 'undone' is not one of", id="undone-is-undo-only"),
        pytest.param(
            "ssv2:1",
            {"status": "accepted", "action": "throw", "object": "cup"},
            "action 'throw'",
            id="bad-action",
        ),
        pytest.param("ssv2:1", {"status": "accepted", "object": "cup"}, "needs an action", id="no-action"),
        pytest.param(
            "ssv2:1",
            {"status": "corrected", "action": "pick", "object": "the"},
            "needs an object",
            id="empty-object",
        ),  # fmt: skip
        pytest.param(
            "ssv2:1",
            {
                "status": "corrected",
                "action": "put",
                "object": "cup",
                "preposition": "inside of",
                "target": "box",
            },
            "preposition 'inside of'",
            id="bad-preposition",
        ),  # fmt: skip
        pytest.param(
            "ssv2:1",
            {"status": "accepted", "action": "pick", "object": "cup", "command": "drop cup"},
            "does not match its fields, which give 'pick cup'",
            id="forged-command",
        ),  # fmt: skip
        pytest.param("ssv2:1", {"status": "rejected", "reviewer": " "}, "reviewer name", id="blank-reviewer"),
        pytest.param("ssv2:1", {"status": "rejected", "reviewer": "a\nb"}, "printable", id="control-in-reviewer"),
        pytest.param("ssv2:1", {"status": "flagged", "note": "x" * 2001}, "at most 2000", id="long-note"),
        pytest.param("ssv2:1", {"status": "flagged", "note": "n", "base_revision": "3"}, "base_revision must be",
                     id="str-base"),
    ],
)
def test_bad_decisions_are_refused_and_nothing_is_written(store: ReviewStore, clip_id, kwargs, match):
    kwargs = {"reviewer": "ana", **kwargs}
    with pytest.raises(ReviewError, match=match):
        store.record(clip_id, kwargs.pop("reviewer"), kwargs.pop("status"), **kwargs)
    assert store.to_table().num_rows == 0


def test_a_matching_client_command_is_accepted(store: ReviewStore):
    decision = store.record("ssv2:1", "ana", "accepted", action="pick", object="cup", command=" pick  cup ")
    assert decision.command == "pick cup"


def test_latest_wins_and_history_is_kept(store: ReviewStore):
    first = store.record("ssv2:1", "ana", "accepted", action="pick", object="cup")
    store.record("ssv2:2", "ana", "rejected", note="blurry")
    second = store.record("ssv2:1", "ana", "corrected", action="push", object="cup", base_revision=first.revision)
    skipped = store.record("ssv2:1", "ana", "skipped", base_revision=second.revision)
    latest = store.latest()
    assert latest.schema == DECISIONS
    assert latest["clip_id"].to_pylist() == ["ssv2:1", "ssv2:2"]
    assert latest["status"].to_pylist() == ["corrected", "rejected"]
    assert [d.revision for d in store.history("ssv2:1")] == [
        first.revision,
        second.revision,
        skipped.revision,
    ]
    assert store.latest_decision("ssv2:1") == second
    assert store.latest_decision("ssv2:3") is None
    assert store.latest(["ssv2:2", "ssv2:3"])["clip_id"].to_pylist() == ["ssv2:2"]
    assert store.latest(sorted(CLIPS) * 30)["clip_id"].to_pylist() == ["ssv2:1", "ssv2:2"]  # > 500 ids path
    assert store.latest([]).num_rows == 0
    assert not any(d.conflict for d in store.history("ssv2:1"))


def test_a_stale_second_save_is_kept_and_flagged_as_conflict(store: ReviewStore):
    ana = store.record("ssv2:5", "ana", "accepted", action="pick", object="cup")
    # ben opened the clip before ana saved: he saw no decision (base None)
    ben = store.record("ssv2:5", "ben", "corrected", action="drop", object="cup", base_revision=None)
    assert ben.conflict and not ana.conflict
    assert store.latest_decision("ssv2:5") == ben  # kept, latest, but flagged: never silently lost
    assert store.conflicts() == [ben]
    # ana reloads (sees ben's revision) and saves again: no conflict
    assert not store.record(
        "ssv2:5", "ana", "accepted", action="drop", object="cup", base_revision=ben.revision
    ).conflict


def test_undo_restores_the_previous_state_append_only(store: ReviewStore):
    first = store.record("ssv2:1", "ana", "accepted", action="pick", object="cup")
    second = store.record("ssv2:1", "ana", "corrected", action="push", object="box", base_revision=first.revision)
    undo = store.undo_last("ana")
    assert (undo.status, undo.command, undo.undoes, undo.conflict) == (
        "accepted",
        "pick cup",
        second.revision,
        False,
    )
    assert store.latest_decision("ssv2:1") == undo
    again = store.undo_last("ana")
    assert (again.status, again.command, again.undoes) == ("undone", None, first.revision)
    assert store.progress()["reviewed"] == 0
    with pytest.raises(ReviewError, match="no decision left to undo"):
        store.undo_last("ana")
    assert len(store.history("ssv2:1")) == 4  # nothing deleted


def test_undo_is_refused_when_someone_else_decided_later(store: ReviewStore):
    mine = store.record("ssv2:3", "ana", "accepted", action="pick", object="cup")
    store.record("ssv2:3", "ben", "rejected", base_revision=mine.revision)
    with pytest.raises(ReviewError, match=r"clip ssv2:3: 'ben' decided it at revision 2 after your revision 1"):
        store.undo_last("ana")
    assert store.latest_decision("ssv2:3").reviewer == "ben"


def test_undo_of_one_clip(store: ReviewStore):
    store.record("ssv2:1", "ana", "rejected")
    store.record("ssv2:2", "ana", "rejected")
    assert store.undo_last("ana", clip_id="ssv2:1").clip_id == "ssv2:1"
    assert store.latest_decision("ssv2:2").status == "rejected"


def test_progress_counts_effective_decisions_per_status_and_reviewer(store: ReviewStore):
    store.record("ssv2:1", "ana", "accepted", action="pick", object="cup")
    store.record("ssv2:2", "ana", "flagged", note="which object?")
    store.record("ssv2:3", "ben", "rejected")
    store.record("ssv2:3", "ben", "accepted", action="open", object="box", base_revision=3)
    store.record("ssv2:4", "ben", "skipped")
    progress = store.progress()
    assert progress == {
        "reviewed": 3,
        "decisions": 5,
        "by_status": {"accepted": 2, "flagged": 1},
        "by_reviewer": {"ana": {"accepted": 1, "flagged": 1}, "ben": {"accepted": 1}},
    }


def test_record_many_is_all_or_nothing(store: ReviewStore):
    good = {"clip_id": "ssv2:1", "reviewer": "ana", "status": "accepted", "action": "pick", "object": "cup"}
    with pytest.raises(ReviewError, match="ssv2:404"):
        store.record_many([good, {**good, "clip_id": "ssv2:404"}])
    assert store.to_table().num_rows == 0
    rows = store.record_many([good, {**good, "clip_id": "ssv2:2"}])
    assert [r.revision for r in rows] == [1, 2]


def _entry(clip: str, decision_id: str | None = None, **fields) -> dict:
    return {"clip_id": clip, "reviewer": "ana", "status": "accepted", "action": "pick", "object": "cup",
            "decision_id": decision_id, **fields}  # fmt: skip


def test_record_many_stores_each_decision_id_once(store: ReviewStore):
    """A decision id already in the journal, or repeated in the batch, stores nothing; a batch sent again stores 0."""
    saved = store.record("ssv2:1", "ana", "rejected", decision_id="f:1")
    batch = [_entry("ssv2:1", "f:1"), _entry("ssv2:2", "f:2"), _entry("ssv2:3"), _entry("ssv2:2", "f:2"),
             _entry("ssv2:4", "f:4", status="flagged", note="two cups?")]  # fmt: skip
    rows = store.record_many(batch)
    assert [(r.revision, r.clip_id, r.decision_id) for r in rows] == [(2, "ssv2:2", "f:2"), (3, "ssv2:3", None),
                                                                     (4, "ssv2:4", "f:4")]  # fmt: skip
    assert store.by_decision_id("f:1") == saved  # the stored row wins, as in record
    assert store.record_many(batch[:2] + batch[3:]) == [] and store.head_revision() == 4
    ids = store.to_table()["decision_id"].to_pylist()
    assert sorted(i for i in ids if i) == ["f:1", "f:2", "f:4"]


def test_record_many_lists_every_refused_entry_and_stores_none_of_the_batch(store: ReviewStore):
    earlier = [store.record("ssv2:1", "ben", "rejected"), store.record("ssv2:2", "ben", "flagged", note="dark")]
    batch = [_entry(f"ssv2:{i}", f"f:{i}") for i in range(1, 7)]
    batch[2] = _entry("ssv2:3", "f:3", action="fly")
    batch[4] = _entry("ssv2:5", "f:5", object="zorblat")
    batch[5] = _entry("ssv2:6", "f:6", base_revision=0)
    with pytest.raises(store_module.BatchRefusedError, match=r"^3 of 6 decisions refused, nothing stored: entry 2: "
                       r"clip ssv2:3: action 'fly'") as refused:  # fmt: skip
        store.record_many(batch)
    assert [i for i, _ in refused.value.refused] == [2, 4, 5] and refused.value.total == 6
    assert refused.value.refused[1][1].names == {"object": "zorblat"}  # a NewNameError, as record raises it
    assert "base_revision must be a revision" in str(refused.value.refused[2][1])
    assert store.to_table().to_pylist() == [d.to_dict() for d in earlier]  # earlier decisions intact, nothing new
    assert store.by_decision_id("f:1") is None


def test_record_many_checks_the_journal_it_writes_to(store: ReviewStore):
    """The rules that read the journal (a new name confirmed on the clip before, the conflict check) see the rows
    another writer committed while the batch waited for the write lock: check and write are one step."""
    other = sqlite3.connect(store.path, isolation_level=None, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")
    other.execute("INSERT INTO decisions (clip_id, reviewer, status, action, object, command, created_at, new_names) "
                  "VALUES ('ssv2:1', 'ben', 'corrected', 'pick', 'zorblat', 'pick zorblat', 'now', 'zorblat')")
    release = threading.Timer(0.3, lambda: other.execute("COMMIT"))
    release.start()
    rows = store.record_many([_entry("ssv2:1", "f:1", object="zorblat"), _entry("ssv2:2", "f:2")])
    release.join()
    other.close()
    assert [r.revision for r in rows] == [2, 3] and rows[0].new_names == "zorblat"  # confirmed by ben: not asked
    assert rows[0].conflict and rows[0].overrides == 1  # it saw ben's row as the clip's effective decision


def test_record_many_stores_nothing_when_another_writer_holds_the_journal(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(store_module, "BUSY_TIMEOUT_S", 0.2)
    path = tmp_path / "review.sqlite"
    with ReviewStore(path, clip_ids=CLIPS) as store:
        store.record("ssv2:1", "ana", "rejected")
        other = sqlite3.connect(path, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")
        other.execute("INSERT INTO decisions (clip_id, reviewer, status, created_at) VALUES ('ssv2:2', 'ben', "
                      "'rejected', 'now')")  # fmt: skip
        with pytest.raises(ReviewError, match="journal busy"):
            store.record_many([_entry(f"ssv2:{i}", f"f:{i}") for i in range(1, 11)])
        other.execute("COMMIT")
        other.close()
        assert store.to_table()["reviewer"].to_pylist() == ["ana", "ben"]
        assert len(store.record_many([_entry(f"ssv2:{i}", f"f:{i}") for i in range(1, 11)])) == 10


def test_a_batch_is_consecutive_revisions_while_another_store_saves(tmp_path: Path):
    path = tmp_path / "review.sqlite"
    ReviewStore(path).close()
    started = threading.Event()

    def reviewer() -> None:
        with ReviewStore(path, clip_ids=CLIPS) as page:
            for i in range(60):
                page.record(f"ssv2:{i % 20 + 1}", "ben", "rejected", decision_id=f"page:{i}")
                started.set()

    thread = threading.Thread(target=reviewer)
    thread.start()
    started.wait(10)
    with ReviewStore(path, clip_ids=CLIPS) as store:
        batches = [store.record_many(_entry(f"ssv2:{i % 20 + 1}", f"f:{k}:{i}") for i in range(100))
                   for k in range(3)]  # fmt: skip
        thread.join()
        for rows in batches:
            assert [r.revision for r in rows] == list(range(rows[0].revision, rows[0].revision + 100))
        ids = set(store.to_table()["decision_id"].to_pylist())
    assert ids == {f"page:{i}" for i in range(60)} | {f"f:{k}:{i}" for k in range(3) for i in range(100)}


def test_open_on_a_workspace_checks_its_clips(tmp_path: Path):
    ws = Workspace.create(tmp_path / "ws")
    rows = [{"clip_id": "ssv2:7", "source": "ssv2", "source_split": "train", "split": "train"}]
    ws.write_clips(schema.from_rows(rows, schema.CLIPS, "test clips"))
    with ReviewStore.open(ws) as store:
        assert store.record("ssv2:7", "ana", "rejected").revision == 1
        with pytest.raises(ReviewError, match="'ssv2:8' is not in this workspace"):
            store.record("ssv2:8", "ana", "rejected")
    assert ws.review_db_path.exists()
    with ReviewStore.open(ws) as reopened:  # durable across opens
        assert reopened.latest()["clip_id"].to_pylist() == ["ssv2:7"]


def test_the_journal_is_wal_with_full_sync_and_indexed(store: ReviewStore):
    conn = sqlite3.connect(store.path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    indexes = {row[1] for row in conn.execute("PRAGMA index_list(decisions)")}
    assert {"decisions_by_clip", "decisions_reviewer"} <= indexes
    plan = " ".join(str(r) for r in conn.execute("EXPLAIN QUERY PLAN SELECT MAX(revision) FROM decisions "
                                                  "WHERE clip_id = 'x'"))  # fmt: skip
    assert "decisions_by_clip" in plan
    assert store._conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_a_file_that_is_not_a_journal_is_a_clear_error(tmp_path: Path):
    bad = tmp_path / "review.sqlite"
    bad.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(ReviewError, match="not a readable review journal"):
        ReviewStore(bad)
    assert bad.read_bytes().startswith(b"this is not")  # left as it was


def test_decision_mirrors_the_table_schema():
    assert list(Decision.__dataclass_fields__) == DECISIONS.names


def test_threads_share_one_store(store: ReviewStore):
    def work(name: str) -> None:
        for i in range(1, 21):
            store.record(f"ssv2:{i}", name, "rejected", base_revision=None)

    threads = [threading.Thread(target=work, args=(f"t{k}",)) for k in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    table = store.to_table()
    assert table.num_rows == 80 and table["revision"].to_pylist() == list(range(1, 81))
    # per clip: the first writer saw the truth (base None), the three later ones were stale
    assert sum(table["conflict"].to_pylist()) == 60


WRITER = textwrap.dedent(
    """
    import sys
    from v2c_data.review.store import ReviewStore
    path, name, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
    store = ReviewStore(path)
    print("ready", flush=True)
    for i in range(count):
        clip = f"ssv2:{i % 50}"
        base = store.latest_decision(clip)
        d = store.record(clip, name, "corrected", action="put", object="apple", target="bowl",
                         note=f"{name} {i}", base_revision=base.revision if base else None)
        print(d.revision, flush=True)
    """
)


def _start_writer(path: Path, name: str, count: int) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), name, str(count)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_kill_9_during_writes_loses_at_most_the_decision_in_flight(tmp_path: Path):
    path = tmp_path / "review.sqlite"
    for round_number in range(3):
        proc = _start_writer(path, f"w{round_number}", 100_000)
        acknowledged = [int(proc.stdout.readline()) for _ in range(15 + 10 * round_number)]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        with ReviewStore(path) as store:
            assert store.integrity_check() == "ok"
            stored = set(store.to_table()["revision"].to_pylist())
        assert set(acknowledged) <= stored  # every "saved" the writer saw is on disk
        conn = sqlite3.connect(path)
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        conn.close()


def test_two_processes_write_concurrently(tmp_path: Path):
    path = tmp_path / "review.sqlite"
    ReviewStore(path).close()
    procs = [_start_writer(path, name, 60) for name in ("ana", "ben")]
    outputs = [proc.communicate(timeout=120) for proc in procs]
    assert [proc.returncode for proc in procs] == [0, 0], [err for _, err in outputs]
    revisions = [int(line) for out, _ in outputs for line in out.split()]
    with ReviewStore(path) as store:
        table = store.to_table()
        assert sorted(revisions) == table["revision"].to_pylist() == list(range(1, 121))
        assert sorted(table["reviewer"].to_pylist()) == ["ana"] * 60 + ["ben"] * 60
        # each save read the latest revision first; any interleaving between read and write is a conflict
        for decision in store.conflicts():
            assert decision.base_revision != max(
                d.revision for d in store.history(decision.clip_id) if d.revision < decision.revision
            )
        assert store.integrity_check() == "ok"


def test_a_busy_journal_waits_for_the_other_writer(tmp_path: Path):
    path = tmp_path / "review.sqlite"
    with ReviewStore(path) as store:
        other = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
        other.execute("BEGIN IMMEDIATE")
        other.execute("INSERT INTO decisions (clip_id, reviewer, status, created_at) VALUES ('ssv2:1', 'x', "
                      "'rejected', 'now')")  # fmt: skip
        release = threading.Timer(0.3, lambda: other.execute("COMMIT"))
        release.start()
        decision = store.record("ssv2:1", "ana", "rejected")  # blocks until the other commits
        release.join()
        other.close()
        assert decision.revision == 2 and decision.conflict  # it saw the other writer's row


def test_changes_since_gives_exactly_the_rows_appended_after_a_revision(store: ReviewStore):
    assert store.head_revision() == 0 and store.changes_since(0) == []
    store.record("ssv2:1", "ana", "accepted", action="pick", object="cup")
    store.record("ssv2:2", "ben", "skipped")
    store.undo_last("ana")
    assert store.changes_since(0) == [("ssv2:1", "accepted", "ana", 1, 0), ("ssv2:2", "skipped", "ben", 2, 0),
                                      ("ssv2:1", "undone", "ana", 3, 0)]  # fmt: skip
    assert store.changes_since(2) == [("ssv2:1", "undone", "ana", 3, 0)]
    assert store.changes_since(3) == [] and store.head_revision() == 3


def test_reads_do_not_wait_for_another_writers_lock(tmp_path: Path):
    path = tmp_path / "review.sqlite"
    with ReviewStore(path) as store:
        store.record("ssv2:1", "ana", "rejected")
        other = sqlite3.connect(path, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")
        other.execute("INSERT INTO decisions (clip_id, reviewer, status, created_at) VALUES ('ssv2:2', 'x', "
                      "'rejected', 'now')")  # fmt: skip
        # The other process holds the write lock with an uncommitted row: queries answer at once, with
        # the last committed state only.
        assert store.head_revision() == 1 and store.changes_since(0) == [("ssv2:1", "rejected", "ana", 1, 0)]
        assert [d.revision for d in store.history("ssv2:1")] == [1]
        other.execute("COMMIT")
        other.close()
        assert store.changes_since(1) == [("ssv2:2", "rejected", "x", 2, 0)]


def test_the_wal_is_checkpointed_in_the_background(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(store_module, "CHECKPOINT_EVERY", 3)
    path = tmp_path / "review.sqlite"
    with ReviewStore(path) as store:
        assert store._conn.execute("PRAGMA wal_autocheckpoint").fetchone() == (store_module.WAL_SAFETY_PAGES,)
        for i in range(1, 4):
            store.record(f"ssv2:{i}", "ana", "rejected")
        store._checkpointer.join()  # started by the third commit
        main_file_only = tmp_path / "copy.sqlite"
        shutil.copyfile(path, main_file_only)  # without the -wal file: only what was checkpointed
        conn = sqlite3.connect(main_file_only)
        assert conn.execute("SELECT COUNT(*) FROM decisions").fetchone() == (3,)
        conn.close()


def test_a_decision_id_makes_a_save_idempotent(store: ReviewStore):
    first = store.record("ssv2:1", "ana", "accepted", action="pick", object="cup", decision_id="k1")
    again = store.record("ssv2:1", "ana", "rejected", decision_id="k1")  # a retry: the first answer, nothing stored
    assert again == first and len(store.history("ssv2:1")) == 1
    with pytest.raises(ReviewError, match="decision_id must be 1-100 printable characters"):
        store.record("ssv2:1", "ana", "rejected", decision_id="x" * 101)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        pytest.param("<img src=x onerror=alert(1)>", "has '<', '=', '(', '1', ')'", id="html"),
        pytest.param("<b>cup</b>", "has '<', '>', '/'", id="tags"),
        pytest.param("apple\nbanana", "has '\\n'", id="newline"),
        pytest.param("cup; drop table", "has ';'", id="semicolon"),
        pytest.param("a b c d e f", "has 6 words; at most 5", id="six-words"),
        pytest.param("x" * 61, "61 characters long; at most 60", id="long"),
    ],
)
def test_names_outside_the_grammar_are_refused_not_reduced(store: ReviewStore, text, match):
    with pytest.raises(ReviewError, match=re.escape(match)):
        store.record("ssv2:1", "ana", "corrected", action="pick", object=text)
    with pytest.raises(ReviewError, match="target"):
        store.record("ssv2:1", "ana", "corrected", action="put", object="cup", target=text)
    assert store.history("ssv2:1") == []


def test_a_name_outside_the_vocabulary_needs_confirm_new_and_is_recorded(store: ReviewStore):
    with pytest.raises(store_module.NewNameError, match="object 'zorblat' not in annotations/objects.yaml") as err:
        store.record("ssv2:1", "ana", "corrected", action="put", object="zorblat", target="bowl")
    assert err.value.names == {"object": "zorblat"}
    saved = store.record("ssv2:1", "ana", "corrected", action="put", object="zorblat", target="bowl",
                         confirm_new=True)  # fmt: skip
    assert saved.new_names == "zorblat" and store.history("ssv2:1")[-1].new_names == "zorblat"
    kept = store.record("ssv2:2", "ana", "accepted", action="pick", object="zorblat", shown_names={"zorblat"})
    assert kept.new_names == "zorblat"  # the clip's own name: kept without asking, still listed as new
    assert store.record("ssv2:3", "ana", "accepted", action="pick", object="cup").new_names is None


def test_undo_names_the_undoer_and_keeps_the_restored_author(store: ReviewStore):
    dan = store.record("ssv2:1", "dan", "accepted", action="pick", object="cup")
    store.record("ssv2:1", "carl", "rejected", base_revision=dan.revision)
    undo = store.undo_last("carl", decision_id="u1")
    assert (undo.reviewer, undo.author, undo.status, undo.command) == ("carl", "dan", "accepted", "pick cup")
    assert store.undo_last("carl", decision_id="u1") == undo  # idempotent too
    assert dan.author == "dan"


def test_a_conflict_records_what_it_overrode_and_tells_that_reviewer(store: ReviewStore):
    ben = store.record("ssv2:1", "ben", "rejected")
    ana = store.record("ssv2:1", "ana", "accepted", action="pick", object="cup", base_revision=None)
    assert ana.conflict and ana.overrides == ben.revision
    assert store.overridden("ben") == [(ana, ben)]
    assert store.overridden("ben", after=ana.revision) == [] and store.overridden("ana") == []


@pytest.mark.parametrize("base", [10**30, -1, 0, 2**63])
def test_out_of_range_base_revisions_are_refused_with_a_message(store: ReviewStore, base):
    with pytest.raises(ReviewError, match=r"base_revision must be a revision \(1-9223372036854775807\) or None"):
        store.record("ssv2:1", "ana", "rejected", base_revision=base)


def test_a_flag_needs_a_note(store: ReviewStore):
    with pytest.raises(ReviewError, match="a flag needs a note"):
        store.record("ssv2:1", "ana", "flagged", note="  ")


def test_a_journal_of_the_first_release_gets_the_new_columns(tmp_path: Path):
    path = tmp_path / "review.sqlite"
    conn = sqlite3.connect(path)
    conn.executescript(store_module._DDL)
    conn.execute("INSERT INTO decisions (clip_id, reviewer, status, created_at) VALUES ('ssv2:1', 'ana', "
                 "'rejected', '2024-01-01T00:00:00Z')")  # fmt: skip
    conn.commit()
    conn.close()
    with ReviewStore(path) as store:
        old = store.latest_decision("ssv2:1")
        assert old.status == "rejected" and old.decision_id is None and old.author is None
        assert store.record("ssv2:1", "ben", "rejected", base_revision=1, decision_id="d").decision_id == "d"


def test_the_export_credits_the_restored_decisions_author_after_an_undo(tmp_path: Path):
    from v2c_data.export import ground_truth

    ws = Workspace.create(tmp_path / "ws")
    ws.write_clips(schema.from_rows([{"clip_id": "ssv2:1", "source": "ssv2", "source_split": "train", "split": "train",
                                      "primitive": "pick", "object": "cup", "command": "pick cup",
                                      "object_set": "standard"}], schema.CLIPS, "clips"))  # fmt: skip
    with ReviewStore.open(ws) as store:
        dan = store.record("ssv2:1", "dan", "corrected", action="pick", object="spoon")
        store.record("ssv2:1", "carl", "rejected", base_revision=dan.revision)
        store.undo_last("carl")
        rows = ground_truth(ws.load_clips(), store.latest()).splits["train"].to_pylist()
    assert [(r["command"], r["reviewer"]) for r in rows] == [("pick spoon", "dan")]


def test_the_store_owns_the_effective_decision_an_adjudication_outlives_later_rows(store: ReviewStore):
    from v2c_data.review.team import effective_decisions

    store.record("ssv2:1", "ana", "accepted", action="pick", object="cup")
    final = store.record("ssv2:1", "cleo", "adjudicated", action="push", object="cup", base_revision=1)
    later = store.record("ssv2:1", "ben", "rejected", base_revision=final.revision)
    assert not later.conflict  # saved on the effective (adjudicated) revision
    assert store.latest_decision("ssv2:1") == final and store.latest()["revision"].to_pylist() == [final.revision]
    assert store.progress()["by_status"] == {"adjudicated": 1}
    assert store.latest().to_pylist() == effective_decisions(store.to_table()).to_pylist()  # one rule, two readers
    store.record("ssv2:2", "ana", "accepted", action="pick", object="cup")
    store.record("ssv2:2", "cleo", "adjudicated", action="push", object="cup", base_revision=4)
    undo = store.undo_last("cleo")  # an undone adjudication is gone: the latest row counts again
    assert store.latest_decision("ssv2:2") == undo and undo.status == "accepted"
    assert store.latest().to_pylist() == effective_decisions(store.to_table()).to_pylist()


def test_record_holds_the_decision_rules(store: ReviewStore):
    proposed = "pick cup"
    same = store.record("ssv2:1", "ana", "accepted", action="pick", object="a cup", proposed=proposed)
    edited = store.record("ssv2:2", "ana", "accepted", action="pick", object="bowl", proposed=proposed)
    assert (same.status, edited.status) == ("accepted", "corrected")
    skipped = store.record("ssv2:3", "ana", "skipped", action="pick", object="zorblat")
    assert skipped.object is None and skipped.command is None  # a skip keeps no fields
    flag = store.record("ssv2:4", "ana", "flagged", action="pick", object="zorblat", note="two objects?")
    assert flag.object == "zorblat" and flag.new_names is None  # a flag is never asked about, nor lists, names
    with pytest.raises(store_module.NewNameError) as asked:
        store.record("ssv2:5", "ana", "corrected", action="pick", object="apple banana", check_dropped=True)
    assert asked.value.reduced == {"object": {"typed": "apple banana", "stored": "banana", "dropped": ["apple"]}}
    assert store.record("ssv2:5", "ana", "corrected", action="pick", object="apple banana", check_dropped=True,
                        confirm_new=True).object == "banana"  # fmt: skip
    new = store.record("ssv2:6", "ana", "corrected", action="pick", object="zorblat", confirm_new=True)
    again = store.record("ssv2:6", "ben", "accepted", action="pick", object="zorblat", base_revision=new.revision)
    assert again.new_names == "zorblat"  # confirmed on this clip before: not asked again, still listed
    arabic = store.record("ssv2:7", "ana", "corrected", action="pick", object="كوب", confirm_new=True)
    assert arabic.command == "pick كوب"


def test_seen_notices_are_remembered_per_reviewer(store: ReviewStore):
    assert store.seen_notice("ana") == 0
    store.mark_seen("ana", 7)
    store.mark_seen("ana", 3)  # never goes back
    assert store.seen_notice("ana") == 7 and store.seen_notice("ben") == 0


def test_a_write_sqlite_refuses_is_one_review_error_and_keeps_what_was_saved(tmp_path):
    """A full disk (here SQLite refusing the insert from a trigger, as it refuses a write to a full disk) is one
    ReviewError naming the journal, for one decision and for a batch; what was saved before stays, nothing of the
    refused write is stored, and the journal takes writes again once SQLite does."""
    path = tmp_path / "review.sqlite"
    store = ReviewStore(path, clip_ids={"ssv2:1", "ssv2:2"})
    first = store.record("ssv2:1", "ana", "rejected")
    other = sqlite3.connect(path)
    other.execute("CREATE TRIGGER full BEFORE INSERT ON decisions BEGIN SELECT RAISE(ABORT, 'database or disk is "
                  "full'); END")  # fmt: skip
    other.commit()
    with pytest.raises(ReviewError, match=r"review.sqlite: the journal could not be written \(database or disk"):
        store.record("ssv2:2", "ana", "accepted", action="pick", object="cup")
    with pytest.raises(ReviewError, match="could not be written"):
        store.record_many([{"clip_id": "ssv2:2", "reviewer": "ana", "status": "rejected", "decision_id": "f:1"}])
    assert store.head_revision() == 1 and store.by_decision_id("f:1") is None
    other.execute("DROP TRIGGER full")
    other.commit()
    other.close()
    assert store.record("ssv2:2", "ana", "rejected").revision == 2
    assert store.history("ssv2:1")[0].decision_id == first.decision_id
    store.close()
