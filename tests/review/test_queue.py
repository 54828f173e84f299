"""The review queue over a small workspace: filters, order, neighbours, cached positions and progress."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from v2c_data import schema
from v2c_data.review.queue import QueueError, QueueFilter, ReviewQueue
from v2c_data.review.store import ReviewStore
from v2c_data.workspace import Workspace

N = 12


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    ws = Workspace.create(tmp_path / "ws")
    rows = [{"clip_id": f"ssv2:{i:02d}", "source": "ssv2", "split": "train" if i % 2 else "test",
             "primitive": "pick" if i % 3 else "open", "command": "pick cup", "object_set": "standard"}
            for i in range(1, N + 1)]  # fmt: skip
    ws.write_clips(schema.from_rows(rows, schema.CLIPS, "clips"))
    return ws


def test_neighbour_and_position_follow_the_queue_as_decisions_change(ws: Workspace):
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        unreviewed = QueueFilter(status="unreviewed", order="id")
        assert queue.neighbour(unreviewed, None, +1) == "ssv2:01"
        assert queue.position(unreviewed, "ssv2:03") == (3, N)
        store.record("ssv2:02", "ana", "rejected")  # written past the queue: it must notice
        assert queue.position(unreviewed, "ssv2:03") == (2, N - 1)
        assert queue.position(unreviewed, "ssv2:02") == (None, N - 1)
        assert queue.neighbour(unreviewed, "ssv2:01", +1) == "ssv2:03"
        assert queue.neighbour(unreviewed, "ssv2:02", +1) == "ssv2:03"  # a decided clip keeps its place
        assert queue.neighbour(unreviewed, "ssv2:03", -1) == "ssv2:01"
        assert queue.neighbour(unreviewed, "ssv2:12", +1) is None
        train_picks = QueueFilter(split="train", primitive="pick", order="id")
        assert queue.ids(train_picks) == ["ssv2:01", "ssv2:05", "ssv2:07", "ssv2:11"]
        with pytest.raises(QueueError, match="status filter 'done'"):
            queue.ids(QueueFilter(status="done"))


def test_progress_is_kept_up_to_date_and_matches_the_store(ws: Workspace):
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        store.record("ssv2:01", "ana", "accepted", action="pick", object="cup")
        store.record("ssv2:02", "ana", "flagged", note="?")
        store.record("ssv2:03", "ben", "rejected")
        store.record("ssv2:03", "ana", "accepted", action="open", object="box", base_revision=3)  # ben -> ana
        store.record("ssv2:04", "ben", "skipped")
        store.record("ssv2:05", "ben", "rejected")
        store.undo_last("ben")  # ssv2:05 unreviewed again
        progress = queue.progress()
        assert progress == {
            "total": N,
            "reviewed": 3,
            "by_status": {"unreviewed": N - 3, "accepted": 2, "corrected": 0, "rejected": 0, "flagged": 1,
                          "adjudicated": 0},
            "by_reviewer": {"ana": 3},
        }
        decided = {status: n for status, n in progress["by_status"].items() if n and status != "unreviewed"}
        assert decided == store.progress()["by_status"]
        # A fresh queue loaded from the journal agrees with the one kept up to date row by row.
        assert ReviewQueue(ws, store).progress() == progress


def test_another_process_s_decisions_reach_the_queue(ws: Workspace):
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        accepted = QueueFilter(status="accepted", order="id")
        assert queue.ids(accepted) == []
        script = textwrap.dedent(f"""
            from v2c_data.review.store import ReviewStore
            with ReviewStore({str(ws.review_db_path)!r}) as store:
                store.record("ssv2:07", "carl", "accepted", action="pick", object="cup")
        """)
        subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
        assert queue.ids(accepted) == ["ssv2:07"]
        assert queue.status_of("ssv2:07") == ("accepted", 1)


def test_default_queue_holds_reviewable_clips_only_and_conflicts_wait_for_adjudication(tmp_path: Path):
    ws = Workspace.create(tmp_path / "ws")
    rows = [{"clip_id": f"ssv2:{i}", "source": "ssv2", "split": "excluded" if i == 1 else "train",
             "primitive": None if i == 1 else "pick", "command": None if i == 1 else "pick cup",
             "object_set": "standard"} for i in range(1, 5)]  # fmt: skip
    ws.write_clips(schema.from_rows(rows, schema.CLIPS, "clips"))
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        store.record("ssv2:2", "ana", "rejected")
        assert queue.ids(QueueFilter(order="id")) == ["ssv2:3", "ssv2:4"]
        assert queue.ids(QueueFilter(split="excluded", order="id")) == ["ssv2:1"]  # on purpose
        assert queue.ids(QueueFilter(status="rejected", order="id")) == ["ssv2:2"]
        store.record("ssv2:3", "ben", "rejected")
        store.record("ssv2:3", "ana", "accepted", action="pick", object="cup", base_revision=None)  # stale view
        assert queue.ids(QueueFilter(status="conflict", order="id")) == ["ssv2:3"]
        store.record("ssv2:3", "cy", "accepted", action="pick", object="cup", base_revision=3)  # adjudicated
        assert queue.ids(QueueFilter(status="conflict", order="id")) == []


def test_scores_copied_from_the_label_are_no_confidence(ws: Workspace):
    preds = [{"clip_id": f"ssv2:{i:02d}", "run": "r", "status": "ok", "action": "pick", "action_score": 1.0,
              "action_source": "label", "command": "pick cup"} for i in range(1, N + 1)]  # fmt: skip
    ws.predictions_dir.mkdir(parents=True, exist_ok=True)
    import pyarrow.parquet as pq

    pq.write_table(schema.from_rows(preds, schema.PREDICTIONS, "r"), ws.predictions_dir / "r.parquet")
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        f = QueueFilter()
        assert queue.order_note(f) == ("no model scores (scores come from label): uncertainty order falls back "
                                       "to id order")
        assert queue.ids(f) == sorted(queue.ids(f))
        row = queue.page(f, 0, 1)[0][0]
        assert row["score"] is None and row["score_source"] == "label"
        assert queue.score_of("ssv2:01") == (None, "label")
        assert queue.order_note(QueueFilter(order="id")) is None
        assert queue.ids(QueueFilter(disagree=True)) == []  # every predicted command equals its label's
        assert queue.order_note(QueueFilter(order="id", disagree=True)) is None


def test_claims_keep_reviewers_apart_until_they_lapse():
    from v2c_data.review.queue import Claims

    now = [0.0]
    claims = Claims(seconds=10, clock=lambda: now[0])
    claims.claim("ssv2:1", "ana")
    assert claims.held_by_other("ssv2:1", "ben") and not claims.held_by_other("ssv2:1", "ana")
    claims.claim("ssv2:2", "ana")  # ana moved on: ssv2:1 is free
    assert not claims.held_by_other("ssv2:1", "ben") and claims.held_by_other("ssv2:2", "ben")
    now[0] = 11.0
    assert not claims.held_by_other("ssv2:2", "ben")


def test_the_disagreement_filter_says_when_it_cannot_match(ws: Workspace):
    import pyarrow.parquet as pq

    preds = [{"clip_id": f"ssv2:{i:02d}", "run": "r", "status": "partial", "action": "pick", "action_score": 0.5,
              "action_source": "model", "command": None} for i in range(1, N + 1)]  # fmt: skip
    ws.predictions_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(schema.from_rows(preds, schema.PREDICTIONS, "r"), ws.predictions_dir / "r.parquet")
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        note = queue.order_note(QueueFilter(order="id", disagree=True))
        assert note.startswith("no clip has both a predicted and a label command") and "--vlm" in note
        assert queue.order_note(QueueFilter()) is None  # model scores: uncertainty order is what it says


def test_suggestions_for_many_clips_follow_the_one_clip_rule():
    import pyarrow as pa

    from v2c_data.review.queue import suggestion, suggestions

    clips = [  # labelled; unlabelled; labelled but predicted; unlabelled and predicted without a command
        {"clip_id": "a", "primitive": "pick", "object": "cup", "preposition": None, "target": None,
         "command": "pick cup"},
        {"clip_id": "b", "primitive": "push", "object": None, "preposition": None, "target": None, "command": None},
        {"clip_id": "c", "primitive": "put", "object": "cup", "preposition": "into", "target": "bowl",
         "command": "put cup into bowl"},
        {"clip_id": "d", "primitive": None, "object": None, "preposition": None, "target": None, "command": None},
    ]  # fmt: skip
    predictions = [
        {"clip_id": "c", "action": "pour", "object": "kettle", "preposition": "into", "target": "cup",
         "command": "pour kettle into cup"},
        {"clip_id": "d", "action": "open", "object": None, "preposition": None, "target": None, "command": None},
    ]  # fmt: skip
    table = suggestions(pa.Table.from_pylist(clips), pa.Table.from_pylist(predictions)).to_pylist()
    by_id = {p["clip_id"]: p for p in predictions}
    assert table == [{"clip_id": c["clip_id"], **suggestion(c, by_id.get(c["clip_id"]))} for c in clips]
    assert [row["source"] for row in table] == ["label", "none", "prediction", "none"]


SCORED = [  # (clip, prediction fields, what the page's header says, the score the uncertainty order sorts by)
    pytest.param("ssv2:01", {"action_source": "model", "action_score": 0.91, "command": "pick cup"},
                 "action score 0.91 (model)", 0.91, id="model"),
    pytest.param("ssv2:02", {"action_source": "prior", "action_score": 0.62, "command": "pick cup"},
                 "action score 0.62 (trajectory prior)", 0.62, id="prior"),
    pytest.param("ssv2:03", {"action_source": "label_prior", "action_score": 0.34, "command": None},
                 "action score 0.34 (trajectory prior of the label's action) · no command: first in uncertainty "
                 "order", 0.0, id="label-prior-no-command"),
    pytest.param("ssv2:04", {"action_source": "model", "action_score": 0.9, "command": "pick cup",
                             "object_selection": {"name": "cup", "score": 0.5}},
                 "command score 0.45 = action 0.90 (model) × object name 0.50", 0.45, id="model-times-name"),
    pytest.param("ssv2:05", {"action_source": "label", "action_score": 1.0, "command": "pick cup"},
                 "score: label (copied from the label, not a confidence)", None, id="label"),
    pytest.param("ssv2:06", {"action_source": "none", "action": None, "action_score": None, "command": None},
                 "no score (no action was proposed)", None, id="none"),
]  # fmt: skip


@pytest.fixture
def scored_queue(ws: Workspace):
    """A queue over a run whose six clips have every kind of score of :data:`SCORED`."""
    import pyarrow.parquet as pq

    preds = [{"clip_id": p.values[0], "run": "r", "status": "ok", "action": "pick", **p.values[1]} for p in SCORED]
    ws.predictions_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(schema.from_rows(preds, schema.PREDICTIONS, "r"), ws.predictions_dir / "r.parquet")
    with ReviewStore.open(ws) as store:
        yield ReviewQueue(ws, store)


@pytest.mark.parametrize(("clip", "fields", "note", "score"), SCORED)
def test_the_header_says_which_score_the_uncertainty_order_sorts_by(scored_queue, clip, fields, note, score):
    """A proposal's score note names the number the queue sorts by (never a bare "top-1 0.000" for a proposal
    without a command, whose action the trajectory prior scored 0.34)."""
    proposal = scored_queue.proposal(clip)
    assert proposal["score_note"] == note
    assert proposal["score"] == (None if score is None else pytest.approx(score))
    assert scored_queue.score_of(clip)[0] == proposal["score"]


def test_the_uncertainty_order_is_the_order_of_the_scores_the_header_shows(scored_queue):
    order = scored_queue.ids(QueueFilter())
    assert order[:6] == ["ssv2:03", "ssv2:04", "ssv2:02", "ssv2:01", "ssv2:05", "ssv2:06"]  # no score: last
    rows = scored_queue.page(QueueFilter(), 0, 6)[0]
    assert [(r["score"], r["no_command"]) for r in rows] == [(0.0, True), (0.45, False), (0.62, False), (0.91, False),
                                                             (None, False), (None, False)]  # fmt: skip
    assert scored_queue.proposal("ssv2:07")["score_note"] is None  # no prediction: nothing to say


def test_a_target_the_command_does_not_name_does_not_lower_its_score(ws: Workspace):
    """The target's name score counts only where the command names the target: "pick cup" drops the target the
    detector found (and an ``unknown`` target names nothing), so its low score must not sink the clip."""
    import pyarrow.parquet as pq

    base = {"run": "r", "status": "ok", "action_source": "model", "action_score": 0.9,
            "object_selection": {"name": "cup", "score": 0.5}, "target_selection": {"name": "bowl", "score": 0.2}}
    preds = [{**base, "clip_id": "ssv2:01", "action": "pick", "object": "cup", "target": None, "command": "pick cup"},
             {**base, "clip_id": "ssv2:02", "action": "put", "object": "cup", "preposition": "into", "target": "bowl",
              "command": "put cup into bowl"}]  # fmt: skip
    ws.predictions_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(schema.from_rows(preds, schema.PREDICTIONS, "r"), ws.predictions_dir / "r.parquet")
    with ReviewStore.open(ws) as store:
        queue = ReviewQueue(ws, store)
        dropped, named = queue.proposal("ssv2:01"), queue.proposal("ssv2:02")
    assert dropped["score"] == pytest.approx(0.45)
    assert dropped["score_note"] == "command score 0.45 = action 0.90 (model) × object name 0.50"
    assert named["score"] == pytest.approx(0.09)
    assert named["score_note"] == "command score 0.09 = action 0.90 (model) × object name 0.50 × target name 0.20"


def test_proposals_without_a_command_come_first_least_sure_action_first(ws: Workspace):
    """Every proposal without a command scores 0 (a correction is needed for sure); among them the uncertainty
    order puts the least sure action first, not the clip ids' order (the generated sample has 56 such clips)."""
    import pyarrow.parquet as pq

    scores = {"ssv2:01": 0.6, "ssv2:02": 0.3, "ssv2:03": 0.45}
    preds = [{"clip_id": c, "run": "r", "status": "partial", "action": "pick", "action_source": "prior",
              "action_score": v, "command": None} for c, v in scores.items()]  # fmt: skip
    preds.append({"clip_id": "ssv2:04", "run": "r", "status": "ok", "action": "pick", "action_source": "prior",
                  "action_score": 0.2, "object": "cup", "command": "pick cup"})
    ws.predictions_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(schema.from_rows(preds, schema.PREDICTIONS, "r"), ws.predictions_dir / "r.parquet")
    with ReviewStore.open(ws) as store:
        order = ReviewQueue(ws, store).ids(QueueFilter())
    assert order[:4] == ["ssv2:02", "ssv2:03", "ssv2:01", "ssv2:04"]
