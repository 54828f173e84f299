"""The review journal: every decision a reviewer makes, one append-only SQLite row, durable on return.

``WS/review.sqlite`` (WAL mode, ``synchronous=FULL``) holds one table, ``decisions``; a row is never
updated or deleted. The **effective decision** of a clip (what the queue, the progress counts and the export
take) is its latest ``adjudicated`` row that was not undone, else its latest row whose status is not
``skipped``: an adjudication is final until an adjudicator records another or undoes it. History is kept
and shown. What a row holds:

========== =====================================================================================
revision   monotonic integer id of the row (SQLite rowid, AUTOINCREMENT: never reused)
clip_id    a clip of the workspace (checked on write)
reviewer   who decided (from the UI login); stripped, 1-100 printable characters
status     accepted | corrected | rejected | flagged | skipped | undone | adjudicated (:data:`STATUSES`)
action     one of the ten primitives; required for accepted / corrected, optional otherwise
object     canonical object name (free text goes through :func:`v2c_data.objects.normalize`)
preposition, target   kept only for transfer primitives with a target (grammar of :mod:`v2c_data.commands`)
command    composed here by :func:`v2c_data.commands.from_fields`; a client string is never trusted
note       free text (flag reasons); at most 2,000 characters
base_revision   the clip's effective revision the client saw (None: it saw no decision)
conflict   1 when ``base_revision`` was not the clip's effective revision at commit time (a second
           reviewer saving from a stale view). The row is still stored, and wins as the latest.
undoes     for an ``undo_last`` row, the revision it undid
created_at ISO 8601 UTC with milliseconds
decision_id     the client's id of the decision (unique): a repeated request is answered with the
           row stored first, never stored twice
author     whose decision the row's fields are: the reviewer, except for an undo row, which keeps the
           restored decision's author (None when the clip became unreviewed again)
new_names  the object/target names outside ``annotations/objects.yaml`` the reviewer confirmed as new
           (comma separated), None when every name is known
overrides  for a conflict row, the effective revision it overrode (its reviewer is told)
========== =====================================================================================

Statuses: ``accepted`` (the shown command is right), ``corrected`` (the fields were edited),
``rejected`` (the clip is unusable: left out of exports), ``flagged`` (needs a second look, listed in the
export's card), ``skipped`` (recorded for the audit trail, but never changes the effective decision),
``undone`` (written only by :meth:`ReviewStore.undo_last` when the undone decision had no predecessor:
the clip is unreviewed again), ``adjudicated`` (an adjudicator's final decision after a conflict or a
double-review disagreement: fields like ``corrected``; it wins over later rows, see above). Undo is
append-only too:
:meth:`ReviewStore.undo_last` appends a copy of the state before the reviewer's last decision.

Names: object and target text must be letters, spaces, hyphens and apostrophes only, at most
:data:`MAX_NAME_WORDS` words and :data:`MAX_NAME_CHARS` characters (checked before normalising, so
``<b>cup</b>`` or ``apple\nbanana`` are refused, not reduced to a word). A canonical name outside the
vocabulary is refused with :class:`NewNameError` unless the caller passes ``confirm_new=True``; the row then
lists it in ``new_names``.

Durability: :meth:`ReviewStore.record` returns only after the transaction is committed and fsynced, so a caller
(the UI) may say "saved" exactly then; a kill at any moment loses at most the decision in flight (or the
:meth:`ReviewStore.record_many` batch in flight, whole: a batch is one transaction). Writers from several
threads share one connection behind a lock; writers from several processes serialise on SQLite's write lock
(``BEGIN IMMEDIATE``, 10 s busy timeout), so the conflict check and the insert are one atomic step. Queries use
a second connection with its own lock: in WAL mode they read the last committed state and never wait for a write
in progress (an fsync, or another process's lock). WAL checkpoints (copying committed pages into the main file)
run in a background thread every :data:`CHECKPOINT_EVERY` commits instead of inside the commit that crosses
SQLite's threshold, so no save pays for one (SQLite's own remains as a safety net at :data:`WAL_SAFETY_PAGES`);
they change nothing about durability, which the WAL's fsync at commit gives.

>>> import tempfile, os
>>> path = os.path.join(tempfile.mkdtemp(), "review.sqlite")
>>> with ReviewStore(path, clip_ids={"ssv2:1", "ssv2:2"}) as store:
...     first = store.record("ssv2:1", "ana", "accepted", action="put", object="a red apple",
...                          preposition="into", target="the bowl", decision_id="d1")
...     second = store.record("ssv2:1", "ben", "corrected", action="pick", object="apple", base_revision=None)
...     print(first.command, first.revision, first.conflict)
...     print(second.command, second.conflict, second.overrides, store.latest()["status"].to_pylist())
...     print(store.record("ssv2:1", "ana", "accepted", action="put", object="apple", decision_id="d1").revision)
put apple into bowl 1 False
pick apple True 1 ['corrected']
1
>>> ReviewStore(path).record("ssv2:1", "ana", "accepted", action="fly", object="kite")
Traceback (most recent call last):
...
v2c_data.review.store.ReviewError: clip ssv2:1: action 'fly' is not one of the ten primitives (touch, ...)
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import sqlite3
import threading
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from v2c_data.commands import PREPOSITIONS, CommandError, from_fields
from v2c_data.errors import V2CError
from v2c_data.objects import normalize, vocabulary
from v2c_data.schema import PRIMITIVES, TRANSFER_PRIMITIVES

if TYPE_CHECKING:
    from v2c_data.workspace import Workspace

STATUSES: tuple[str, ...] = ("accepted", "corrected", "rejected", "flagged", "skipped", "undone", "adjudicated")
"""Every status a journal row may have."""

RECORD_STATUSES: tuple[str, ...] = ("accepted", "corrected", "rejected", "flagged", "skipped", "adjudicated")
"""Statuses :meth:`ReviewStore.record` accepts (``undone`` is written only by ``undo_last``; the review UI lets
only the adjudicator role record ``adjudicated``)."""

GROUND_TRUTH_STATUSES: frozenset[str] = frozenset({"accepted", "corrected", "adjudicated"})
"""Statuses whose fields are the clip's ground truth (they need an action and an object)."""

MAX_REVIEWER_CHARS = 100
MAX_NOTE_CHARS = 2000
MAX_NAME_CHARS = 60
MAX_NAME_WORDS = 5
MAX_DECISION_ID_CHARS = 100
MAX_REVISION = 2**63 - 1  # SQLite's INTEGER
BUSY_TIMEOUT_S = 10.0  # how long a writer waits for another process's write lock before failing
CHECKPOINT_EVERY = 200  # commits between background WAL checkpoints (SQLite's own: every ~1000 WAL pages)
WAL_SAFETY_PAGES = 10_000  # WAL pages after which a commit checkpoints itself (background ones fell behind)

DECISIONS = pa.schema(
    [
        ("revision", pa.int64()),
        ("clip_id", pa.string()),
        ("reviewer", pa.string()),
        ("status", pa.string()),
        ("action", pa.string()),
        ("object", pa.string()),
        ("preposition", pa.string()),
        ("target", pa.string()),
        ("command", pa.string()),
        ("note", pa.string()),
        ("base_revision", pa.int64()),
        ("conflict", pa.bool_()),
        ("undoes", pa.int64()),
        ("created_at", pa.string()),
        ("decision_id", pa.string()),
        ("author", pa.string()),
        ("new_names", pa.string()),
        ("overrides", pa.int64()),
    ]
)
"""Columns of :meth:`ReviewStore.latest`, :meth:`ReviewStore.to_table` (one row per journal row)."""

_COLUMNS = ", ".join(DECISIONS.names)
_DDL = """
CREATE TABLE IF NOT EXISTS decisions (
    revision INTEGER PRIMARY KEY AUTOINCREMENT,
    clip_id TEXT NOT NULL,
    reviewer TEXT NOT NULL,
    status TEXT NOT NULL,
    action TEXT,
    object TEXT,
    preposition TEXT,
    target TEXT,
    command TEXT,
    note TEXT,
    base_revision INTEGER,
    conflict INTEGER NOT NULL DEFAULT 0,
    undoes INTEGER,
    created_at TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS decisions_by_clip ON decisions (clip_id, revision, status);
CREATE INDEX IF NOT EXISTS decisions_reviewer ON decisions (reviewer, revision);
"""
# Columns added after the first release: journals written before get them (NULL in old rows) on open.
_ADDED_COLUMNS = {"decision_id": "TEXT", "author": "TEXT", "new_names": "TEXT", "overrides": "INTEGER"}
_ADDED_DDL = """
CREATE UNIQUE INDEX IF NOT EXISTS decisions_by_id ON decisions (decision_id) WHERE decision_id IS NOT NULL;
CREATE INDEX IF NOT EXISTS decisions_conflicts ON decisions (overrides) WHERE overrides IS NOT NULL;
CREATE INDEX IF NOT EXISTS decisions_adjudicated ON decisions (clip_id, revision) WHERE status = 'adjudicated';
CREATE INDEX IF NOT EXISTS decisions_undoes ON decisions (undoes) WHERE undoes IS NOT NULL;
CREATE TABLE IF NOT EXISTS seen_notices (reviewer TEXT PRIMARY KEY, revision INTEGER NOT NULL);
"""
# The effective decision per clip (see the module docstring): its latest ``adjudicated`` row that no undo row
# undid, else its latest row that is not ``skipped``. The (clip_id, revision, status) index and the partial
# indexes on adjudicated rows and undo rows cover it.
_WINNERS = (
    "SELECT COALESCE(f.r, l.r) FROM "
    "(SELECT clip_id, MAX(revision) AS r FROM decisions WHERE status != 'skipped' {where} GROUP BY clip_id) l "
    "LEFT JOIN (SELECT clip_id, MAX(revision) AS r FROM decisions WHERE status = 'adjudicated' {where} "
    "AND revision NOT IN (SELECT undoes FROM decisions WHERE undoes IS NOT NULL) GROUP BY clip_id) f "
    "ON f.clip_id = l.clip_id"
)
_EFFECTIVE = "SELECT {cols} FROM decisions WHERE revision IN (" + _WINNERS + ")"
_EFFECTIVE_ONE = (  # one clip's effective revision
    "SELECT COALESCE((SELECT MAX(revision) FROM decisions WHERE clip_id = ?1 AND status = 'adjudicated' AND "
    "revision NOT IN (SELECT undoes FROM decisions WHERE clip_id = ?1 AND undoes IS NOT NULL)), "
    "(SELECT MAX(revision) FROM decisions WHERE clip_id = ?1 AND status != 'skipped'))"
)


class ReviewError(V2CError, ValueError):
    """A decision that cannot be recorded (unknown clip, action outside the ten, bad field...)."""


class NewNameError(ReviewError):
    """Names the reviewer must confirm: outside the vocabulary (``names``: role -> canonical name), typed
    text that normalising shortens (``reduced``: role -> ``{"typed", "stored", "dropped"}``), or a typed target
    the action cannot take (``unused``: role -> ``{"typed", "action"}``; a single-object primitive drops it)."""

    def __init__(self, message: str, names: dict[str, str], reduced: dict[str, dict] | None = None,
                 unused: dict[str, dict] | None = None):  # fmt: skip
        super().__init__(message)
        self.names = names
        self.reduced = reduced or {}
        self.unused = unused or {}  # role -> {"typed", "action"}: typed text the action's grammar leaves out


class BatchRefusedError(ReviewError):
    """Entries of a :meth:`ReviewStore.record_many` batch that the journal refused; nothing of the batch is stored.

    ``refused`` holds ``(index, error)`` for each refused entry, in batch order: its position in the batch and
    the :class:`ReviewError` :meth:`ReviewStore.record` would have raised for it (a :class:`NewNameError` keeps
    its ``names``). ``total`` is the number of entries in the batch.
    """

    def __init__(self, refused: list[tuple[int, ReviewError]], total: int):
        said = "; ".join(f"entry {i}: {err}" for i, err in refused[:5]) + ("; ..." if len(refused) > 5 else "")
        super().__init__(f"{len(refused)} of {total} decisions refused, nothing stored: {said}")
        self.refused = refused
        self.total = total


NOT_GIVEN = object()
"""Default of :meth:`ReviewStore.record`'s ``proposed``: no proposal to compare an ``accepted`` decision with."""


def dropped_words(text: str | None, name: str | None) -> list[str]:
    """Words of the typed ``text`` that its canonical ``name`` leaves out, beyond articles, numbers, plurals,
    case and the vocabulary's own aliases: what the reviewer must see before it is stored.

    >>> dropped_words("The cups", "cup"), dropped_words("apple banana", "banana"), dropped_words("mug", "mug")
    ([], ['apple'], [])
    """
    from v2c_data.objects import DETERMINERS, _clean, _lemma

    if not text or not name:
        return []
    tokens = [t for t in _clean(text).split() if t not in DETERMINERS and not t.isdigit()]
    phrase = " ".join(tokens)
    aliases = vocabulary().aliases
    if not tokens or name in (aliases.get(phrase), aliases.get(phrase.replace("-", " "))):
        return []
    kept = set(name.replace("-", " ").split()) | set(name.split())
    return [t for t in tokens if t not in kept and _lemma(t) not in kept and t.replace("-", " ") not in kept]


@dataclass(frozen=True)
class Decision:
    """One stored journal row (see the module docstring for the fields). Never changed in place."""

    revision: int
    clip_id: str
    reviewer: str
    status: str
    action: str | None
    object: str | None
    preposition: str | None
    target: str | None
    command: str | None
    note: str | None
    base_revision: int | None
    conflict: bool
    undoes: int | None
    created_at: str
    decision_id: str | None = None
    author: str | None = None
    new_names: str | None = None
    overrides: int | None = None

    @classmethod
    def from_row(cls, row: tuple) -> Decision:
        values = dict(zip(DECISIONS.names, row, strict=True))
        values["conflict"] = bool(values["conflict"])
        return cls(**values)

    def to_dict(self) -> dict:
        return asdict(self)


def _now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _clean_text(value: str | None, field: str, where: str, max_chars: int) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str):
        raise ReviewError(f"{where}: {field} must be text, got {type(value).__name__}")
    value = value.strip()
    if len(value) > max_chars:
        raise ReviewError(f"{where}: {field} is {len(value)} characters long, at most {max_chars} allowed")
    return value or None


def check_name(text: str | None, field: str, where: str) -> str | None:
    """``text`` stripped, when it is a name a reviewer may type; :class:`ReviewError` saying what to fix.

    >>> check_name("  water bottle ", "object", "clip ssv2:1")
    'water bottle'
    >>> check_name("<b>cup</b>", "object", "clip ssv2:1")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    v2c_data.review.store.ReviewError: clip ssv2:1: object '<b>cup</b>' has '<', '>', '/': use letters, ...
    """
    value = _clean_text(text, field, where, 10 * MAX_NAME_CHARS)
    if value is None:
        return None
    bad = sorted({c for c in value if not (c.isalpha() or c in " -'")}, key=value.index)
    if bad:
        shown = ", ".join(repr(c) for c in bad[:5])
        raise ReviewError(f"{where}: {field} {value[:80]!r} has {shown}: use letters, spaces, hyphens and "
                          "apostrophes only")  # fmt: skip
    if len(value) > MAX_NAME_CHARS:
        raise ReviewError(f"{where}: {field} is {len(value)} characters long; at most {MAX_NAME_CHARS} allowed")
    if len(value.split()) > MAX_NAME_WORDS:
        raise ReviewError(f"{where}: {field} {value!r} has {len(value.split())} words; at most {MAX_NAME_WORDS}")
    return value


def _check_base_revision(clip_id: str, base_revision: object) -> None:
    if base_revision is not None and (isinstance(base_revision, bool) or not isinstance(base_revision, int)
                                      or not 0 < base_revision <= MAX_REVISION):  # fmt: skip
        raise ReviewError(f"clip {clip_id}: base_revision must be a revision (1-{MAX_REVISION}) or None, "
                          f"got {str(base_revision)[:40]!r}")  # fmt: skip


def normalize_fields(
    clip_id: str,
    status: str,
    action: str | None,
    object_text: str | None,
    preposition: str | None,
    target_text: str | None,
) -> dict:
    """Validate and canonicalise a decision's fields; return action, object, preposition, target, command
    and ``new_names`` (role -> canonical name, for names outside the vocabulary).

    Pure (no database): the UI may call it to show the composed command live.

    >>> fields = normalize_fields("ssv2:1", "corrected", "pour", "Water Bottle", None, "a glass")
    >>> fields["command"], fields["new_names"]
    ('pour bottle into glass', {})
    >>> normalize_fields("ssv2:1", "corrected", "pick", "zorblat", None, None)["new_names"]
    {'object': 'zorblat'}
    """
    where = f"clip {clip_id}"
    if status not in RECORD_STATUSES:
        raise ReviewError(f"{where}: status {status!r} is not one of {', '.join(RECORD_STATUSES)}")
    action = _clean_text(action, "action", where, 20)
    if action is not None and action not in PRIMITIVES:
        raise ReviewError(f"{where}: action {action!r} is not one of the ten primitives ({PRIMITIVES[0]}, ...)")
    object_name = normalize(check_name(object_text, "object", where) or "").name
    target = normalize(check_name(target_text, "target", where) or "").name
    preposition = _clean_text(preposition, "preposition", where, 30)
    if preposition is not None:
        preposition = " ".join(preposition.lower().split())
        if preposition not in PREPOSITIONS:
            raise ReviewError(f"{where}: preposition {preposition!r} is not one of {', '.join(PREPOSITIONS)}")
    if status in GROUND_TRUTH_STATUSES:
        article = "an" if status[0] in "aeiou" else "a"
        if action is None:
            raise ReviewError(f"{where}: {article} {status} decision needs an action (one of {', '.join(PRIMITIVES)})")
        if object_name is None:
            raise ReviewError(f"{where}: {article} {status} decision needs an object name, got {object_text!r}")
    command = None
    if action and object_name:
        try:
            composed = from_fields(action, object_name, preposition, target)
        except CommandError as err:
            raise ReviewError(f"{where}: {err}") from err
        preposition, target, command = composed.preposition, composed.target, composed.text
    else:
        preposition, target = None, None
    known = vocabulary().sets
    new_names = {role: name for role, name in (("object", object_name), ("target", target))
                 if name is not None and name not in known}  # fmt: skip
    return {"action": action, "object": object_name, "preposition": preposition, "target": target,
            "command": command, "new_names": new_names}  # fmt: skip


class ReviewStore:
    """The review journal of one workspace (``WS/review.sqlite``); a context manager.

    It is not the UI and knows nothing of predictions: it validates, stores and answers queries about
    decisions. ``clip_ids`` limits which clips may be decided: a collection of ids, a predicate, or None
    (no check; :meth:`open` always passes the workspace's clips). Safe to share between threads.

    >>> import tempfile
    >>> from v2c_data.workspace import Workspace
    >>> with ReviewStore.open(Workspace.create(tempfile.mkdtemp())) as store:
    ...     store.record("ssv2:404", "ana", "rejected")
    Traceback (most recent call last):
    ...
    v2c_data.review.store.ReviewError: clip 'ssv2:404' is not in this workspace
    """

    def __init__(self, path: str | os.PathLike, *, clip_ids: Collection[str] | Callable[[str], bool] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if clip_ids is None or callable(clip_ids):
            self._is_clip = clip_ids
        else:
            known = frozenset(clip_ids)
            self._is_clip = known.__contains__
        self._lock = threading.RLock()  # the writer connection
        self._read_lock = threading.Lock()  # the reader connection
        self._conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                     check_same_thread=False)  # fmt: skip
        try:
            self._conn.execute("PRAGMA journal_mode=WAL")
            self._conn.execute("PRAGMA synchronous=FULL")
            # Checkpoints run in the background (see checkpoint()); SQLite's own, inside a commit, only
            # when those cannot keep up (a tight write loop) and the WAL passes ~40 MB.
            self._conn.execute(f"PRAGMA wal_autocheckpoint={WAL_SAFETY_PAGES}")
            self._conn.executescript(_DDL)
            have = {row[1] for row in self._conn.execute("PRAGMA table_info(decisions)")}
            for name, kind in _ADDED_COLUMNS.items():
                if name not in have:
                    self._conn.execute(f"ALTER TABLE decisions ADD COLUMN {name} {kind}")
            self._conn.executescript(_ADDED_DDL)
        except sqlite3.DatabaseError as err:
            self._conn.close()
            raise ReviewError(f"{self.path}: not a readable review journal ({err})") from err
        self._reader = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                       check_same_thread=False)  # fmt: skip
        self._commits = 0  # since the last background checkpoint
        self._checkpointer: threading.Thread | None = None

    @classmethod
    def open(cls, ws: Workspace) -> ReviewStore:
        """The journal of workspace ``ws``, accepting decisions only for the clips in its clips.parquet."""
        clip_ids: frozenset[str] = frozenset()
        if ws.clips_path.exists():
            clip_ids = frozenset(pq.read_table(ws.clips_path, columns=["clip_id"])["clip_id"].to_pylist())
        return cls(ws.review_db_path, clip_ids=clip_ids)

    def close(self) -> None:
        if self._checkpointer is not None:
            self._checkpointer.join()
        with self._lock:
            self._conn.close()
        with self._read_lock:
            self._reader.close()

    def __enter__(self) -> ReviewStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- writing -------------------------------------------------------------------------------
    def record(
        self,
        clip_id: str,
        reviewer: str,
        status: str,
        *,
        action: str | None = None,
        object: str | None = None,  # the column's name, though it shadows the builtin
        preposition: str | None = None,
        target: str | None = None,
        command: str | None = None,
        note: str | None = None,
        base_revision: int | None = None,
        decision_id: str | None = None,
        confirm_new: bool = False,
        shown_names: Collection[str] = (),
        proposed: str | None | object = NOT_GIVEN,
        check_dropped: bool = False,
    ) -> Decision:
        """Validate and append one decision in its own durable transaction; return the stored row.

        The decision rules live here, whoever calls: with ``proposed`` (the command the clip proposed, None
        when it proposed none) an ``accepted`` decision whose fields give another command is stored as
        ``corrected``; a ``skipped`` one, and a ``rejected`` one without an action, keep no fields; only
        ground-truth statuses (accepted, corrected, adjudicated) name new objects (a flag or a rejection is
        never asked about its names, nor lists them). With ``check_dropped``, typed text that normalising
        shortens beyond articles, plurals and case (``apple banana`` -> ``banana``) needs ``confirm_new``
        too, so the reviewer sees the name that will be stored; so does a target given with an action that takes
        none (a single-object primitive: the grammar leaves it out of the row).

        ``command`` is optional: the command is always rendered here from the fields; a given one must
        equal the rendering (a mismatch means the client's view is stale or forged). ``base_revision``
        is the clip's effective revision the client showed (None when it showed no decision); the row's
        ``conflict`` is True when that is no longer the effective one. ``decision_id`` (the client's)
        makes the call idempotent: when a row with that id exists, that row is returned and nothing is
        stored. Names outside the vocabulary need ``confirm_new`` (:class:`NewNameError` otherwise), except
        ``shown_names``: the clip's own names (its label's or prediction's), which the reviewer only keeps;
        both are listed in ``new_names``. Raises :class:`ReviewError`.
        """
        decision_id = self._check_decision_id(decision_id, clip_id)
        if decision_id is not None and (stored := self.by_decision_id(decision_id)) is not None:
            return stored
        row = self._validate(clip_id, reviewer, status, action, object, preposition, target, command, note,
                             confirm_new, shown_names, proposed, check_dropped)  # fmt: skip
        row["decision_id"] = decision_id
        with self._lock, self._transaction():
            # a twin request may have committed while this one validated
            if decision_id is not None and (stored := self._stored(decision_id)) is not None:
                return stored
            return self._insert(row, base_revision)

    def by_decision_id(self, decision_id: str) -> Decision | None:
        """The row stored under the client's ``decision_id``, or None."""
        with self._read_lock:
            row = self._reader.execute(f"SELECT {_COLUMNS} FROM decisions WHERE decision_id = ?",
                                       (decision_id,)).fetchone()  # fmt: skip
        return Decision.from_row(row) if row else None

    @staticmethod
    def _check_decision_id(decision_id: str | None, clip_id: object) -> str | None:
        if decision_id is None:
            return None
        if not isinstance(decision_id, str) or not decision_id.strip() or len(decision_id) > MAX_DECISION_ID_CHARS \
                or not decision_id.isprintable():
            raise ReviewError(f"clip {clip_id}: decision_id must be 1-{MAX_DECISION_ID_CHARS} printable characters, "
                              f"got {str(decision_id)[:40]!r}")  # fmt: skip
        return decision_id

    def record_many(self, decisions: Iterable[dict]) -> list[Decision]:
        """Record several decisions (dicts of :meth:`record`'s arguments) in one durable transaction, all or none;
        return the rows stored, in the batch's order.

        Each entry is checked by :meth:`record`'s rules inside the transaction, under the journal's write lock:
        the batch is checked against the very journal it is appended to, so no other writer (a reviewer saving,
        a second import) changes the journal between the check and the write, and the batch's rows are
        consecutive revisions. When any entry is refused, :class:`BatchRefusedError` lists every refused entry
        and nothing is stored. An entry's ``decision_id`` makes it idempotent as in :meth:`record`: an entry
        whose id is already in the journal, or repeats an earlier entry's, stores nothing and has no row in the
        result (:meth:`by_decision_id` gives the stored one), so a batch sent twice stores nothing the second
        time. Raises :class:`ReviewError` (nothing stored) when another writer holds the journal past
        :data:`BUSY_TIMEOUT_S`.

        >>> import tempfile, os
        >>> store = ReviewStore(os.path.join(tempfile.mkdtemp(), "review.sqlite"), clip_ids={"ssv2:1", "ssv2:2"})
        >>> batch = [{"clip_id": "ssv2:1", "reviewer": "ana", "status": "rejected", "decision_id": "f:1"},
        ...          {"clip_id": "ssv2:2", "reviewer": "ana", "status": "accepted", "action": "pick",
        ...           "object": "cup", "decision_id": "f:2"}]
        >>> [row.revision for row in store.record_many(batch)], store.record_many(batch)
        ([1, 2], [])
        >>> store.record_many([{**batch[0], "decision_id": "f:3"}, {**batch[1], "action": "fly", "decision_id": "f:4"}])
        Traceback (most recent call last):
        ...
        v2c_data.review.store.BatchRefusedError: 1 of 2 decisions refused, nothing stored: entry 1: clip ssv2:2: ...
        >>> store.head_revision()
        2
        >>> store.close()
        """
        batch = list(decisions)
        with self._lock, self._transaction():
            rows: list[tuple[dict, int | None]] = []
            refused: list[tuple[int, ReviewError]] = []
            seen: set[str] = set()
            for i, d in enumerate(batch):
                try:
                    decision_id = self._check_decision_id(d.get("decision_id"), d["clip_id"])
                    if decision_id is not None and (decision_id in seen or self._stored(decision_id) is not None):
                        continue
                    row = self._validate(d["clip_id"], d["reviewer"], d["status"], d.get("action"), d.get("object"),
                                         d.get("preposition"), d.get("target"), d.get("command"), d.get("note"),
                                         d.get("confirm_new", False), d.get("shown_names", ()),
                                         d.get("proposed", NOT_GIVEN), d.get("check_dropped", False))  # fmt: skip
                    _check_base_revision(d["clip_id"], d.get("base_revision"))
                except ReviewError as err:
                    refused.append((i, err))
                    continue
                if decision_id is not None:
                    seen.add(decision_id)
                rows.append(({**row, "decision_id": decision_id}, d.get("base_revision")))
            if refused:
                raise BatchRefusedError(refused, len(batch))
            return [self._insert(row, base) for row, base in rows]

    def undo_last(self, reviewer: str, clip_id: str | None = None, decision_id: str | None = None) -> Decision:
        """Undo ``reviewer``'s latest decision not yet undone (optionally on ``clip_id``); return the new row.

        Appends a copy of the clip's state before that decision (status ``undone`` when there was none),
        stored under ``reviewer`` (who undid) with ``author`` the restored decision's author.
        Refused when someone else decided the clip afterwards: undo would silently drop their work.
        ``decision_id`` makes it idempotent as in :meth:`record`.
        """
        reviewer = self._check_reviewer(reviewer, f"undo on {clip_id or 'last clip'}")
        decision_id = self._check_decision_id(decision_id, clip_id)
        if decision_id is not None and (stored := self.by_decision_id(decision_id)) is not None:
            return stored
        with self._lock, self._transaction():
            query = (f"SELECT {_COLUMNS} FROM decisions WHERE reviewer = ? AND undoes IS NULL "
                     f"AND status NOT IN ('skipped', 'undone') {'AND clip_id = ?' if clip_id else ''} "
                     "AND revision NOT IN (SELECT undoes FROM decisions WHERE undoes IS NOT NULL) "
                     "ORDER BY revision DESC LIMIT 1")  # fmt: skip
            found = self._conn.execute(query, (reviewer, clip_id) if clip_id else (reviewer,)).fetchone()
            if found is None:
                raise ReviewError(f"reviewer {reviewer!r}: no decision left to undo")
            target = Decision.from_row(found)
            current = self._effective_revision(target.clip_id)
            later = self._conn.execute(
                "SELECT reviewer, revision FROM decisions WHERE clip_id = ? AND revision > ? "
                "AND reviewer != ? AND status != 'skipped' ORDER BY revision LIMIT 1",
                (target.clip_id, target.revision, reviewer),
            ).fetchone()
            if later is not None:
                raise ReviewError(
                    f"clip {target.clip_id}: {later[0]!r} decided it at revision {later[1]} after your "
                    f"revision {target.revision}; undo refused (record a new decision instead)"
                )
            before = self._conn.execute(
                f"SELECT {_COLUMNS} FROM decisions WHERE clip_id = ? AND revision < ? "
                "AND status != 'skipped' ORDER BY revision DESC LIMIT 1",
                (target.clip_id, target.revision),
            ).fetchone()
            if before is None:
                state = {"status": "undone", "action": None, "object": None, "preposition": None,
                         "target": None, "command": None, "note": None, "author": None, "new_names": None}
            else:
                prev = Decision.from_row(before)
                state = {k: getattr(prev, k) for k in ("status", "action", "object", "preposition", "target",
                                                       "command", "note", "new_names")}  # fmt: skip
                state["author"] = prev.author or prev.reviewer
            row = {"clip_id": target.clip_id, "reviewer": reviewer, **state, "undoes": target.revision,
                   "decision_id": decision_id}  # fmt: skip
            return self._insert(row, current)

    def _check_reviewer(self, reviewer: str, where: str) -> str:
        name = _clean_text(reviewer, "reviewer", where, MAX_REVIEWER_CHARS)
        if not name or not name.isprintable():
            raise ReviewError(
                f"{where}: reviewer name {reviewer!r} must be 1-{MAX_REVIEWER_CHARS} printable characters"
            )
        return name

    def _validate(self, clip_id, reviewer, status, action, object_text, preposition, target, command, note,
                  confirm_new=False, shown_names: Collection[str] = (), proposed: object = NOT_GIVEN,
                  check_dropped: bool = False) -> dict:  # fmt: skip
        if not isinstance(clip_id, str) or (self._is_clip is not None and not self._is_clip(clip_id)):
            raise ReviewError(f"clip {clip_id!r} is not in this workspace")
        where = f"clip {clip_id}"
        reviewer = self._check_reviewer(reviewer, where)
        if status == "skipped" or (status == "rejected" and not action):  # no fields to keep
            action = object_text = preposition = target = command = None
        if status == "adjudicated" and not (action and object_text):
            raise ReviewError(f"{where}: an adjudicated decision needs an action and an object: pick the judgement "
                              "to keep (or type the right one)")  # fmt: skip
        parts = normalize_fields(clip_id, status, action, object_text, preposition, target)
        if status == "accepted" and proposed is not NOT_GIVEN and parts["command"] != proposed:
            status = "corrected"  # the fields shown were edited
        new_names = parts.pop("new_names") if status in GROUND_TRUTH_STATUSES else {}
        unconfirmed = {role: name for role, name in new_names.items() if name not in shown_names}
        if unconfirmed:
            unconfirmed = {r: n for r, n in unconfirmed.items() if n not in self._names_of(clip_id)}
        reduced = {}
        if check_dropped and status in GROUND_TRUTH_STATUSES:
            for role, typed in (("object", object_text), ("target", target)):
                dropped = dropped_words(typed, parts[role])
                if dropped and typed.strip() not in shown_names:
                    reduced[role] = {"typed": " ".join(typed.split()), "stored": parts[role], "dropped": dropped}
        unused = {}
        if check_dropped and status in GROUND_TRUTH_STATUSES and target and target.strip() and parts["target"] is None \
                and parts["action"] not in TRANSFER_PRIMITIVES:  # fmt: skip
            unused["target"] = {"typed": " ".join(target.split()), "action": parts["action"]}
        if (unconfirmed or reduced or unused) and not confirm_new:
            said = [f"{role} {name!r} not in annotations/objects.yaml" for role, name in unconfirmed.items()]
            said += [f"{role} {r['typed']!r} would be stored as {r['stored']!r} (leaves out "
                     f"{' '.join(r['dropped'])!r})" for role, r in reduced.items()]  # fmt: skip
            said += [f"{r['action']} takes no {role}: {r['typed']!r} would not be stored (the command is "
                     f"{parts['command']!r})" for role, r in unused.items()]  # fmt: skip
            what = "confirm it as a new name, or type a known one" if unconfirmed else "confirm it, or edit the name"
            if unused and not (unconfirmed or reduced):
                what = "confirm to save it without the target, or edit the target (or pick a move, put or pour)"
            raise NewNameError(f"{where}: {'; '.join(said)}: {what}", unconfirmed, reduced, unused)
        sent = _clean_text(command, "command", where, 400)
        if sent is not None and " ".join(sent.split()) != parts["command"]:
            raise ReviewError(f"{where}: command {sent!r} does not match its fields, which give {parts['command']!r}")
        note = _clean_text(note, "note", where, MAX_NOTE_CHARS)
        if status == "flagged" and note is None:
            raise ReviewError(f"{where}: a flag needs a note saying what to check (type it, then flag)")
        return {
            "clip_id": clip_id,
            "reviewer": reviewer,
            "status": status,
            **parts,
            "note": note,
            "undoes": None,
            "author": reviewer,
            "new_names": ", ".join(new_names.values()) or None,
        }

    def _names_of(self, clip_id: str) -> set[str]:
        """Object and target names of ``clip_id``'s ground-truth rows: names a reviewer confirmed on it before."""
        rows = self._read("SELECT object, target FROM decisions WHERE clip_id = ? AND status IN "
                          "('accepted', 'corrected', 'adjudicated')", (clip_id,))  # fmt: skip
        return {name for row in rows for name in row if name}

    def _effective_revision(self, clip_id: str) -> int | None:
        (revision,) = self._conn.execute(_EFFECTIVE_ONE, (clip_id,)).fetchone()
        return revision

    def _stored(self, decision_id: str) -> Decision | None:
        """The row stored under ``decision_id``, read on the writer's connection (inside its transaction)."""
        row = self._conn.execute(f"SELECT {_COLUMNS} FROM decisions WHERE decision_id = ?", (decision_id,)).fetchone()
        return Decision.from_row(row) if row else None

    def _insert(self, row: dict, base_revision: int | None) -> Decision:
        _check_base_revision(row["clip_id"], base_revision)
        current = self._effective_revision(row["clip_id"])
        conflict = row["status"] != "skipped" and current != base_revision
        values = {"decision_id": None, "author": None, "new_names": None, **row, "base_revision": base_revision,
                  "conflict": int(conflict), "created_at": _now(),
                  "overrides": current if conflict and current is not None else None}  # fmt: skip
        names = [n for n in DECISIONS.names if n != "revision"]
        cursor = self._conn.execute(
            f"INSERT INTO decisions ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})",
            [values[n] for n in names],
        )
        return Decision(revision=cursor.lastrowid, **{**values, "conflict": conflict})

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[None]:
        """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rolled back on error): takes the write lock before reading. SQLite's
        own failures while writing (a full disk, a read-only file) become one :class:`ReviewError` naming the
        journal; nothing of the transaction is stored."""
        try:
            self._conn.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as err:
            raise ReviewError(
                f"{self.path}: journal busy (another writer held it over {BUSY_TIMEOUT_S:.0f} s): {err}"
            ) from err
        try:
            yield
            self._conn.execute("COMMIT")
        except BaseException as err:
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")
            if isinstance(err, sqlite3.Error):
                raise ReviewError(f"{self.path}: the journal could not be written ({err}); nothing of this was "
                                  "stored") from err  # fmt: skip
            raise
        self._commits += 1
        if self._commits >= CHECKPOINT_EVERY and not (self._checkpointer and self._checkpointer.is_alive()):
            self._commits = 0
            self._checkpointer = threading.Thread(target=self.checkpoint, name="review-checkpoint", daemon=True)
            self._checkpointer.start()

    def checkpoint(self) -> tuple[int, int, int]:
        """Copy committed WAL pages into the journal's main file; return SQLite's (busy, log, copied) frames.

        PASSIVE: it waits for no one and blocks no writer; what it cannot copy now, the next one will.
        Runs on its own connection, so it may run in any thread while saves go on.
        """
        conn = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
        try:
            return tuple(conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone())
        finally:
            conn.close()

    # ---- reading -------------------------------------------------------------------------------
    def _read(self, sql: str, params: Iterable = ()) -> list[tuple]:
        with self._read_lock:
            return self._reader.execute(sql, list(params)).fetchall()

    def _table(self, sql: str, params: Iterable = ()) -> pa.Table:
        rows = self._read(sql, params)
        columns = list(zip(*rows, strict=True)) if rows else [[] for _ in DECISIONS.names]
        arrays = {name: list(col) for name, col in zip(DECISIONS.names, columns, strict=True)}
        arrays["conflict"] = [bool(v) for v in arrays["conflict"]]
        return pa.table(arrays, schema=DECISIONS)

    def latest(self, clip_ids: Collection[str] | None = None) -> pa.Table:
        """The effective decision of every decided clip (or of ``clip_ids``), as a :data:`DECISIONS` table.

        Clips whose effective status is ``undone`` are included (they are unreviewed again). Sorted by
        clip id.
        """
        if clip_ids is not None and len(clip_ids) <= 500:
            ids = list(clip_ids)
            where = f"AND clip_id IN ({', '.join('?' * len(ids))})" if ids else "AND 0"
            table = self._table(_EFFECTIVE.format(cols=_COLUMNS, where=where), ids + ids)
        else:
            table = self._table(_EFFECTIVE.format(cols=_COLUMNS, where=""))
            if clip_ids is not None:
                table = table.filter(pc.is_in(table["clip_id"], value_set=pa.array(list(clip_ids), pa.string())))
        return table.sort_by("clip_id")

    def latest_decision(self, clip_id: str) -> Decision | None:
        """The effective decision of one clip, or None when it has none."""
        with self._read_lock:
            row = self._reader.execute(f"SELECT {_COLUMNS} FROM decisions WHERE revision = ({_EFFECTIVE_ONE})",
                                       (clip_id,)).fetchone()  # fmt: skip
        return Decision.from_row(row) if row else None

    def head_revision(self) -> int:
        """The newest revision in the journal (0 when it is empty), by any writer."""
        with self._read_lock:
            (revision,) = self._reader.execute("SELECT MAX(revision) FROM decisions").fetchone()
        return int(revision or 0)

    def changes_since(self, revision: int) -> list[tuple[str, str, str, int, int]]:
        """``(clip_id, status, reviewer, revision, conflict)`` of every row appended after ``revision``, oldest first.

        Rows are never changed, so this is exactly what is new since a reader last looked (rows written
        by other processes included). Lean on purpose: a UI calls it on every query, mostly to get [].
        """
        with self._read_lock:
            return self._reader.execute(
                "SELECT clip_id, status, reviewer, revision, conflict FROM decisions WHERE revision > ? "
                "ORDER BY revision",
                (int(revision),),
            ).fetchall()

    def history(self, clip_id: str) -> list[Decision]:
        """Every row of ``clip_id``, oldest first."""
        with self._read_lock:
            rows = self._reader.execute(
                f"SELECT {_COLUMNS} FROM decisions WHERE clip_id = ? ORDER BY revision", (clip_id,)
            ).fetchall()
        return [Decision.from_row(r) for r in rows]

    def overridden(self, reviewer: str, after: int = 0) -> list[tuple[Decision, Decision]]:
        """``(theirs, yours)``: conflict rows after revision ``after`` that overrode a decision of ``reviewer``.

        How the overridden reviewer learns of a conflict on their next action. Oldest first.
        """
        cols = ", ".join(f"{alias}.{c}" for alias in ("t", "y") for c in DECISIONS.names)
        with self._read_lock:
            rows = self._reader.execute(
                f"SELECT {cols} FROM decisions t JOIN decisions y ON y.revision = t.overrides "
                "WHERE t.overrides IS NOT NULL AND t.revision > ? AND y.reviewer = ? AND t.reviewer != ? "
                "ORDER BY t.revision",
                (int(after), reviewer, reviewer),
            ).fetchall()
        n = len(DECISIONS.names)
        return [(Decision.from_row(r[:n]), Decision.from_row(r[n:])) for r in rows]

    def conflicts(self) -> list[Decision]:
        """Every row saved from a stale view (``conflict`` True), newest first."""
        with self._read_lock:
            rows = self._reader.execute(
                f"SELECT {_COLUMNS} FROM decisions WHERE conflict = 1 ORDER BY revision DESC"
            ).fetchall()
        return [Decision.from_row(r) for r in rows]

    def progress(self) -> dict:
        """Counts over effective decisions: ``reviewed`` clips, ``by_status`` and ``by_reviewer`` {status: n}.

        ``undone`` clips are not counted as reviewed; ``decisions`` is the number of journal rows.
        """
        with self._read_lock:
            rows = self._reader.execute(
                _EFFECTIVE.format(cols="reviewer, status, COUNT(*)", where="") + " GROUP BY reviewer, status"
            ).fetchall()
            (total_rows,) = self._reader.execute("SELECT COUNT(*) FROM decisions").fetchone()
        by_status: dict[str, int] = {}
        by_reviewer: dict[str, dict[str, int]] = {}
        for reviewer, status, n in rows:
            if status == "undone":
                continue
            by_status[status] = by_status.get(status, 0) + n
            by_reviewer.setdefault(reviewer, {})[status] = n
        return {"reviewed": sum(by_status.values()), "decisions": total_rows, "by_status": by_status,
                "by_reviewer": by_reviewer}  # fmt: skip

    def seen_notice(self, reviewer: str) -> int:
        """The newest conflict-notice revision ``reviewer`` was shown (0: none), kept across browsers."""
        rows = self._read("SELECT revision FROM seen_notices WHERE reviewer = ?", (reviewer,))
        return int(rows[0][0]) if rows else 0

    def mark_seen(self, reviewer: str, revision: int) -> None:
        """Remember that ``reviewer`` was shown the conflict notices up to ``revision`` (never goes back)."""
        with self._lock:
            self._conn.execute("INSERT INTO seen_notices (reviewer, revision) VALUES (?, ?) ON CONFLICT (reviewer) "
                               "DO UPDATE SET revision = MAX(revision, excluded.revision)",
                               (reviewer, int(revision)))  # fmt: skip

    def has_status(self, status: str) -> bool:
        """Whether any journal row has ``status`` (the export checks for ``adjudicated`` rows this way)."""
        with self._read_lock:
            return self._reader.execute("SELECT 1 FROM decisions WHERE status = ? LIMIT 1", (status,)).fetchone() \
                is not None  # fmt: skip

    def to_table(self) -> pa.Table:
        """Every journal row, oldest first, as a :data:`DECISIONS` table."""
        return self._table(f"SELECT {_COLUMNS} FROM decisions ORDER BY revision")

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` answer (``'ok'`` when the file is sound)."""
        with self._read_lock:
            return self._reader.execute("PRAGMA integrity_check").fetchone()[0]
