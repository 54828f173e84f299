"""Team review rules, computed from the journal: judgements, the double-review sample, what a blind second
reviewer may see, and the adjudicate set (:mod:`v2c_data.review.agreement` computes agreement statistics on
top of them).

Everything here reads the journal (:meth:`ReviewStore.to_table`, one row per decision) and never writes
it. The rules the review UI needs are plain functions over that table, so they are tested without a
browser:

- :func:`double_review_sample`: the deterministic share of clips a second reviewer gets (seeded by clip id,
  stratified by split and primitive).
- :func:`second_review_ids` and :func:`blind_view`: which of those a reviewer may get (never a clip they
  decided themselves) and what their page may hold (nothing of the first decision).
- :func:`adjudicate_set`: clips with a conflict or a double-review disagreement, not yet adjudicated.
- :func:`effective_decisions`: the journal's effective decision per clip over a journal *table*
  (:meth:`ReviewStore.latest` owns the rule and answers it from SQLite; this is the same rule for a table
  already in memory, and the tests check that both agree).

**Judgements.** A reviewer's judgement of a clip is their own latest ``accepted`` / ``corrected`` /
``rejected`` / ``flagged`` row of it, leaving out undo rows (copies of an earlier state) and rows that
were undone. A clip is *double-reviewed* when two or more reviewers have a judgement of it. Its label for
kappa is the action of an accepted / corrected judgement, else the status (``rejected``, ``flagged``); its
*verdict* (for exact match) is the whole command, else the status.

**Where the other modules apply these rules.** ``store.py`` accepts ``adjudicated`` and owns the effective
decision (an adjudication that was not undone wins over later rows), which the queue, the progress counts and
the export take. The review app saves a blind second review with the revision its view hid as
``base_revision`` (the page never sees it), so a double review is not recorded as a stale-view conflict;
``queue.py`` builds the ``second_review`` and ``adjudicate`` queues from these functions once per journal
revision.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Collection, Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.review.store import DECISIONS, GROUND_TRUTH_STATUSES, ReviewStore
from v2c_data.workspace import Workspace

ADJUDICATED = "adjudicated"
"""Status of an adjudicator's final decision (fields like ``corrected``; see :func:`effective_decisions`)."""

JUDGEMENT_STATUSES: tuple[str, ...] = ("accepted", "corrected", "rejected", "flagged")
"""Statuses of a reviewer's own judgement of a clip (what agreement compares)."""

_VERDICT_FIELDS = ["clip_id", "reviewer", "status", "action", "object", "preposition", "target", "command", "revision",
                   "created_at"]  # fmt: skip


class AgreementError(V2CError, ValueError):
    """A double-review or agreement request that cannot be answered (bad share, unreadable journal...)."""


# ---- reading ----------------------------------------------------------------------------------------
def read_journal(ws: Workspace) -> pa.Table:
    """Every journal row of ``ws`` (:data:`DECISIONS`, oldest first); empty when there is no journal yet."""
    if not ws.review_db_path.exists():
        return schema.empty(DECISIONS)
    with ReviewStore(ws.review_db_path) as store:
        return store.to_table()


def _pandas(table: pa.Table) -> pd.DataFrame:
    """``table`` as a DataFrame with object strings (pandas 3's Arrow strings make ``isin`` a Python loop)."""
    return pd.DataFrame({
        name: (pd.Series(np.asarray(column.to_numpy(zero_copy_only=False), dtype=object), dtype=object)
               if pa.types.is_string(column.type) else column.to_pandas())
        for name, column in zip(table.column_names, table.columns, strict=True)
    })  # fmt: skip


def journal_frame(journal: pa.Table | pd.DataFrame) -> pd.DataFrame:
    """The journal as a DataFrame sorted by revision; every function here takes it in place of the table,
    so a caller asking several questions converts it once. A DataFrame is returned as it is."""
    if isinstance(journal, pd.DataFrame):
        return journal
    return _pandas(journal).sort_values("revision", kind="stable").reset_index(drop=True)


_frame = journal_frame


def _undone(df: pd.DataFrame) -> np.ndarray:
    """Mask of rows that a later undo row undid."""
    return df["revision"].isin(df["undoes"].dropna().astype("int64")).to_numpy()


def judgements(journal: pa.Table | pd.DataFrame) -> pd.DataFrame:
    """Each reviewer's own latest judgement per clip (see the module docstring), sorted by revision.

    Columns: clip_id, reviewer, status, action, object, preposition, target, command, revision, created_at,
    label, verdict.
    """
    df = _frame(journal)
    own = df["status"].isin(JUDGEMENT_STATUSES).to_numpy() & df["undoes"].isna().to_numpy() & ~_undone(df)
    df = df.loc[own, _VERDICT_FIELDS].drop_duplicates(["clip_id", "reviewer"], keep="last")
    gives_command = df["status"].isin(GROUND_TRUTH_STATUSES)
    df["label"] = df["action"].where(gives_command & df["action"].notna(), df["status"])
    df["verdict"] = df["command"].where(gives_command & df["command"].notna(), "<" + df["status"] + ">")
    return df.reset_index(drop=True)


def judges_in_order(journal: pa.Table | pd.DataFrame) -> dict[str, tuple[str, ...]]:
    """Per clip, the reviewers with a judgement of it (see :func:`judgements`), in the order of their first
    judgement row: the first is the clip's *first reviewer*, the others judged it after someone else had (blind,
    when the clip was sampled for double review).

    >>> from v2c_data import schema
    >>> rows = [{"revision": r, "clip_id": "ssv2:1", "reviewer": who, "status": "accepted", "conflict": False}
    ...         for r, who in ((1, "ana"), (2, "ben"), (3, "ana"))]
    >>> judges_in_order(schema.from_rows(rows, DECISIONS, "journal"))
    {'ssv2:1': ('ana', 'ben')}
    """
    df = _frame(journal)
    if df.empty:
        return {}
    own = df["status"].isin(JUDGEMENT_STATUSES).to_numpy() & df["undoes"].isna().to_numpy() & ~_undone(df)
    marks = judgements(df)  # the reviewers whose latest judgement stands
    standing = set(zip(marks["clip_id"], marks["reviewer"], strict=True))
    rows = df.loc[own, ["clip_id", "reviewer"]].drop_duplicates(keep="first")
    out: dict[str, tuple[str, ...]] = {}
    for clip_id, reviewer in zip(rows["clip_id"], rows["reviewer"], strict=True):
        if (clip_id, reviewer) in standing:
            out[clip_id] = (*out.get(clip_id, ()), reviewer)
    return out


# ---- effective decisions and adjudication -----------------------------------------------------------
def effective_decisions(journal: pa.Table | pd.DataFrame) -> pa.Table:
    """One row per clip (:data:`DECISIONS`, sorted by clip id): the decision the export takes.

    A clip's latest ``adjudicated`` row that was not undone wins, even over later rows (an adjudication is
    final until an adjudicator records another or undoes it); otherwise its latest row that is not
    ``skipped`` (as :meth:`ReviewStore.latest`). Same shape as ``latest()``, so :func:`v2c_data.export.ground_truth`
    takes it as it is.
    """
    if isinstance(journal, pd.DataFrame):
        journal = pa.Table.from_pandas(journal[DECISIONS.names], schema=DECISIONS, preserve_index=False)
    decided = journal.filter(pc.not_equal(journal["status"], "skipped"))
    undone = pc.is_in(decided["revision"], value_set=journal["undoes"].drop_null())
    adjudicated = decided.filter(pc.and_(pc.equal(decided["status"], ADJUDICATED), pc.invert(undone)))
    final = adjudicated.group_by("clip_id").aggregate([("revision", "max")])
    latest = decided.group_by("clip_id").aggregate([("revision", "max")])
    latest = latest.filter(pc.invert(pc.is_in(latest["clip_id"], value_set=final["clip_id"])))
    winners = pa.chunked_array([*final["revision_max"].chunks, *latest["revision_max"].chunks], pa.int64())
    table = journal.filter(pc.is_in(journal["revision"], value_set=winners)).sort_by("clip_id")
    return schema.validate(table, DECISIONS, "effective decisions")


def _to_adjudicate(df: pd.DataFrame, marks: pd.DataFrame) -> tuple[list[str], set[str], set[str]]:
    """Sorted clip ids of the adjudicate set, and the conflicted and disagreeing clips (settled ones too)."""
    conflicted = set(df.loc[df["conflict"].astype(bool).to_numpy(), "clip_id"])
    shared = marks[marks["clip_id"].duplicated(keep=False)]
    verdicts = shared.drop_duplicates(["clip_id", "verdict"])["clip_id"]
    disagreeing = set(verdicts[verdicts.duplicated()])
    settled = set(df.loc[(df["status"] == ADJUDICATED).to_numpy() & ~_undone(df), "clip_id"])
    return sorted((conflicted | disagreeing) - settled), conflicted, disagreeing


def adjudicate_set(journal: pa.Table | pd.DataFrame, marks: pd.DataFrame | None = None) -> list[dict]:
    """Clips that need an adjudicator, sorted by clip id, with every reviewer's judgement side by side.

    A clip is in the set when one of its rows was saved from a stale view (``conflict``) or two reviewers'
    judgements differ in verdict, and it has no ``adjudicated`` row that was not undone (then its effective
    decision is adjudicated, :func:`effective_decisions`). Each entry: ``clip_id``, ``reasons``
    (``conflict``, ``disagreement``) and ``judgements`` (reviewer, status, command, revision, created_at;
    oldest first). ``marks``: :func:`judgements` of the journal, when the caller has them already.
    """
    df = _frame(journal)
    if df.empty:
        return []
    marks = judgements(df) if marks is None else marks
    wanted, conflicted, disagreeing = _to_adjudicate(df, marks)
    side_by_side: dict[str, list[dict]] = {clip_id: [] for clip_id in wanted}
    shown = marks.loc[marks["clip_id"].isin(side_by_side), ["clip_id", "reviewer", "status", "command", "revision",
                                                            "created_at"]]  # fmt: skip
    for row in _clean(shown.astype(object).where(shown.notna(), None).to_dict("records")):
        side_by_side[row.pop("clip_id")].append(row)
    return [{"clip_id": clip_id, "reasons": [r for r, s in (("conflict", conflicted), ("disagreement", disagreeing))
                                             if clip_id in s], "judgements": side_by_side[clip_id]}
            for clip_id in wanted]  # fmt: skip


# ---- double review ----------------------------------------------------------------------------------
def _unit(seed: int, text: str) -> float:
    """A uniform number in [0, 1) fixed by ``seed`` and ``text`` (blake2b: the same on every machine)."""
    digest = hashlib.blake2b(f"{seed}\x00{text}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2**64


def double_review_sample(clips: pa.Table, share: float, seed: int = 0) -> list[str]:
    """The clip ids queued for a second review: a deterministic ``share`` of each (split, primitive) stratum.

    Each clip gets a number fixed by ``seed`` and its clip id; a stratum of n clips sends its
    ``floor(share * n + u)`` lowest-numbered clips, ``u`` being the stratum's own number, so the expected
    count is exactly ``share * n`` and every stratum is within one clip of it. Excluded clips are never
    sampled. The same clips, share and seed give the same sample; a new clip moves at most a few others.

    >>> clips = pa.table({"clip_id": [f"ssv2:{i}" for i in range(100)], "split": ["train"] * 100,
    ...                   "primitive": ["pick", "push"] * 50})
    >>> sample = double_review_sample(clips, 0.1, seed=3)
    >>> len(sample), sample == double_review_sample(clips, 0.1, seed=3)
    (10, True)
    """
    if isinstance(share, bool) or not isinstance(share, int | float) or not 0 <= share <= 1:
        raise AgreementError(f"double-review share {share!r}: expected a number from 0 to 1 (0.1 = one clip in ten)")
    for column in ("clip_id", "split", "primitive"):
        if column not in clips.column_names:
            raise AgreementError(f"clips table: column {column!r} is missing (needs clip_id, split, primitive)")
    ids = clips["clip_id"].to_pylist()
    splits = clips["split"].to_pylist()
    primitives = clips["primitive"].to_pylist()
    strata: dict[tuple[str, str], list[tuple[float, str]]] = {}
    for clip_id, split, primitive in zip(ids, splits, primitives, strict=True):
        if split == "excluded":
            continue
        strata.setdefault((split or "", primitive or ""), []).append((_unit(seed, clip_id), clip_id))
    chosen: list[str] = []
    for (split, primitive), members in strata.items():
        take = math.floor(share * len(members) + _unit(seed, f"stratum\x00{split}\x00{primitive}"))
        chosen += [clip_id for _, clip_id in sorted(members)[:take]]
    return sorted(chosen)


def first_deciders(journal: pa.Table | pd.DataFrame) -> dict[str, str]:
    """``{clip_id: reviewer}`` of each clip's first judgement that was not undone."""
    marks = judgements(journal).sort_values("revision")
    first = marks.drop_duplicates("clip_id", keep="first")
    return dict(zip(first["clip_id"], first["reviewer"], strict=True))


def second_review_ids(journal: pa.Table | pd.DataFrame, sample: Collection[str], reviewer: str) -> list[str]:
    """The sampled clips ``reviewer`` may take for second review, sorted by clip id.

    A clip qualifies when exactly one reviewer, someone else, has judged it (so never its first decider,
    and never a clip already double-reviewed). Claiming (two second reviewers never starting on the same
    clip) is the queue's job: it hands each of these to one reviewer at a time.
    """
    marks = judgements(journal)
    marks = marks[marks["clip_id"].isin(set(sample))]
    reviewers = marks.groupby("clip_id")["reviewer"].agg(set)
    return sorted(cid for cid, names in reviewers.items() if len(names) == 1 and reviewer not in names)


BLIND_KEYS: frozenset[str] = frozenset({"decision", "history", "status", "reviewer", "revision", "base_revision",
                                        "note", "conflict", "conflicts", "reviewed_at", "created_at", "undoes"})
"""Keys of a clip view that carry a decision; :func:`blind_view` drops them."""


def blind_view(view: Mapping, first: Mapping | None = None, shown: Collection[str] = ()) -> dict:
    """The clip view a second reviewer may see: ``view`` without :data:`BLIND_KEYS`, at any depth.

    The clip's own data (video, label, prediction) stays. With ``first`` (the first decision, a
    :class:`~v2c_data.review.store.Decision` as a dict), raises :class:`AgreementError` when the view
    still shows its reviewer, note or revision, or its command where that is not in ``shown`` (the label's
    and prediction's commands, which the page shows anyway). The server keeps the first decision's
    revision to save the second review with (``base_revision``), so the pair is not a stale-view conflict.

    >>> blind_view({"clip_id": "ssv2:1", "label": "pick cup", "decision": {"reviewer": "ana"}, "history": [1]})
    {'clip_id': 'ssv2:1', 'label': 'pick cup'}
    """
    def strip(value):
        if isinstance(value, Mapping):
            return {k: strip(v) for k, v in value.items() if k not in BLIND_KEYS}
        if isinstance(value, list | tuple):
            return [strip(v) for v in value]
        return value

    blind = strip(view)
    if first is not None:
        leaks = leaked_fields(blind, first, shown)
        if leaks:
            raise AgreementError(f"clip {first.get('clip_id')}: blind view still shows the first decision's "
                                 f"{', '.join(leaks)}")  # fmt: skip
    return blind


def leaked_fields(payload: object, first: Mapping, shown: Collection[str] = ()) -> list[str]:
    """Which of the first decision's reviewer, note, revision and command appear in ``payload`` (JSON-able).

    ``shown`` are the commands the page may show anyway (the label's, the prediction's): the first
    decision's command leaks only when it is none of them. For the UI's tests of what the page sends.
    """
    text = json.dumps(payload, default=str)
    found = [key for key in ("reviewer", "note") if first.get(key) and json.dumps(first[key]) in text]
    if first.get("revision") is not None and re.search(rf'"revision": {int(first["revision"])}\b', text):
        found.append("revision")
    command = first.get("command")
    if command and command not in shown and json.dumps(command) in text:
        found.append("command")
    return found


def _clean(value):
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _clean(value.item())
    return value
