"""Agreement, per-reviewer statistics, double review and adjudication, from a real SQLite journal."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from v2c_data import schema
from v2c_data.cli import cli
from v2c_data.review import agreement as ag
from v2c_data.review.store import DECISIONS, ReviewStore
from v2c_data.workspace import Workspace

# (clip, ana's decision, ben's decision): a decision is (action, object, preposition, target) or "rejected".
DOUBLE = [
    ("ssv2:1", ("pick", "cup", None, None), ("pick", "cup", None, None)),
    ("ssv2:2", ("pick", "cup", None, None), ("pick", "spoon", None, None)),
    ("ssv2:3", ("push", "box", None, None), ("push", "box", None, None)),
    ("ssv2:4", ("push", "box", None, None), ("pull", "box", None, None)),
    ("ssv2:5", ("put", "apple", "into", "bowl"), ("put", "apple", "into", "plate")),
    ("ssv2:6", ("put", "apple", "into", "bowl"), ("put", "apple", "into", "bowl")),
    ("ssv2:7", "rejected", "rejected"),
    ("ssv2:8", ("pick", "cup", None, None), "rejected"),
]


def _clip(clip_id: str, split: str = "train", primitive: str | None = "pick", obj: str | None = "cup") -> dict:
    command = f"{primitive} {obj}" if primitive else None
    return {"clip_id": clip_id, "source": "ssv2", "source_split": "train", "split": split, "primitive": primitive,
            "object": obj, "command": command, "object_set": "standard"}  # fmt: skip


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    workspace = Workspace.create(tmp_path / "ws", name="team")
    clips = [_clip(f"ssv2:{i}") for i in range(1, 13)]
    workspace.write_clips(schema.from_rows(clips, schema.CLIPS, "test clips"))
    return workspace


def _record(store: ReviewStore, clip_id: str, reviewer: str, decision, base: int | None):
    if decision == "rejected":
        return store.record(clip_id, reviewer, "rejected", base_revision=base)
    action, obj, prep, target = decision
    return store.record(clip_id, reviewer, "corrected", action=action, object=obj, preposition=prep, target=target,
                        base_revision=base)  # fmt: skip


def _double_review(ws: Workspace) -> None:
    """ana decides every clip of DOUBLE, then ben reviews each again (saving on ana's revision: no conflict)."""
    with ReviewStore.open(ws) as store:
        firsts = {clip: _record(store, clip, "ana", a, None).revision for clip, a, _ in DOUBLE}
        for clip, _, b in DOUBLE:
            _record(store, clip, "ben", b, firsts[clip])
        store.record("ssv2:9", "ana", "corrected", action="pick", object="spoon")
        store.undo_last("ana", clip_id="ssv2:9")  # undone: not a judgement of ana's
        store.record("ssv2:9", "ben", "accepted", action="pick", object="cup")
        store.record("ssv2:10", "ben", "skipped")  # skips are never judgements
        store.record("ssv2:10", "ana", "accepted", action="pick", object="cup")


def test_kappa_and_exact_match_on_a_hand_computed_journal(ws: Workspace):
    _double_review(ws)
    result = ag.agreement(ag.read_journal(ws))
    # Labels ana: pick pick push push put put rejected pick; ben: pick pick push pull put put rejected rejected.
    # Observed agreement 6/8; marginals ana {pick 3, push 2, put 2, rejected 1}, ben {pick 2, push 1, pull 1,
    # put 2, rejected 2}: expected (3*2 + 2*1 + 2*2 + 1*2) / 64 = 14/64; kappa = (48/64 - 14/64) / (50/64) = 0.68.
    o = result.overall
    assert result.double_reviewed == 8 and result.reviewers == ["ana", "ben"] and result.more_than_two == 0
    assert o.clips == 8 and o.kappa == pytest.approx(0.68)
    assert o.exact_match == pytest.approx(4 / 8)  # clips 1, 3, 6 and 7 (both rejected)
    assert o.object_agreement == pytest.approx(5 / 6) and o.object_pairs == 6  # both gave a command: 1-6
    assert o.target_agreement == pytest.approx(1 / 2) and o.target_pairs == 2  # 5 (bowl/plate), 6
    assert o.kappa_low <= o.kappa <= o.kappa_high and -1 <= o.kappa_low and o.kappa_high <= 1
    [pair] = result.pairs
    assert pair.reviewers == ("ana", "ben") and pair.kappa == pytest.approx(0.68) and pair.clips == 8
    confusion = pd.DataFrame(result.confusion, index=result.labels, columns=result.labels)
    assert confusion.loc["pick", "pick"] == 2 and confusion.loc["pick", "rejected"] == 1
    assert confusion.loc["push", "pull"] == 1 and int(confusion.to_numpy().sum()) == 8
    assert result.krippendorff_alpha is not None and result.krippendorff_alpha < o.exact_match + 0.5


def test_three_reviewers_give_every_pair(ws: Workspace):
    _double_review(ws)
    with ReviewStore.open(ws) as store:
        for clip, a, _ in DOUBLE[:3]:
            _record(store, clip, "cara", a, store.latest_decision(clip).revision)
    result = ag.agreement(ag.read_journal(ws))
    assert [p.reviewers for p in result.pairs] == [("ana", "ben"), ("ana", "cara"), ("ben", "cara")]
    by_pair = {p.reviewers: p for p in result.pairs}
    assert by_pair[("ana", "cara")].exact_match == 1.0 and by_pair[("ana", "cara")].clips == 3
    assert by_pair[("ben", "cara")].exact_match == pytest.approx(2 / 3)  # clip 2: spoon vs cup
    assert result.more_than_two == 3 and result.overall.clips == 8 + 3 + 3


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=2, max_size=60))
def test_vectorised_kappa_matches_scikit_learn(pairs):
    from sklearn.metrics import cohen_kappa_score

    a, b = (np.array(x) for x in zip(*pairs, strict=True))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = cohen_kappa_score(a, b, labels=[0, 1, 2, 3])
    found = ag._kappas_of(np.bincount(a * 4 + b, minlength=16).reshape(1, 4, 4).astype(float))[0]  # the bootstrap's
    assert (np.isnan(found) and np.isnan(expected)) or found == pytest.approx(expected)


def test_reports_written_and_cli(ws: Workspace, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    _double_review(ws)
    monkeypatch.chdir(tmp_path)
    out = CliRunner().invoke(cli, ["agreement", "ws", "--out", "reports_here"])
    assert out.exit_code == 0, out.output
    assert "double-reviewed clips: 8" in out.output and "kappa on actions: 0.680" in out.output
    folder = tmp_path / "reports_here"
    report = json.loads((folder / "agreement.json").read_text())
    assert report["overall"]["kappa"] == pytest.approx(0.68) and report["double_reviewed"] == 8
    assert report["adjudicate"] == 5  # disagreements 2, 4, 5, 8; conflict 9 (ben saved over ana's undo)
    assert [s["reviewer"] for s in report["reviewer_stats"]] == ["ana", "ben"]
    md = (folder / "agreement.md").read_text()
    assert "| ana / ben | 8 | 0.680 [" in md and "exact match on whole commands: 0.500" in md
    csv = (folder / "agreement_confusion.csv").read_text().splitlines()
    assert csv[0].startswith("earlier \\ later,touch,pick") and csv[2].startswith("pick,0,2,")
    assert (folder / "agreement_confusion.png").read_bytes()[:4] == b"\x89PNG"
    assert CliRunner().invoke(cli, ["agreement", "ws"]).exit_code == 0  # default: WS/reports
    assert (ws.reports_dir / "agreement.json").is_file()


def test_agreement_without_journal(ws: Workspace):
    report = ag.write_agreement(ws)
    assert report.result.double_reviewed == 0 and report.result.overall.kappa is None
    assert report.result.reviewer_stats == [] and report.paths["md"].is_file()
    missing = CliRunner().invoke(cli, ["agreement", str(ws.root / "nope")])
    assert missing.exit_code == 2 and "nope" in missing.output


def _rows(*rows: tuple) -> pd.DataFrame:
    out = []
    for i, (clip, reviewer, status, action, obj, time) in enumerate(rows):
        out.append({"revision": i + 1, "clip_id": clip, "reviewer": reviewer, "status": status, "action": action,
                    "object": obj, "command": f"{action} {obj}" if action else None, "conflict": False,
                    "created_at": f"2026-03-01T{time}.000Z"})  # fmt: skip
    return schema.from_rows(out, DECISIONS, "journal")


def test_reviewer_stats_cut_idle_gaps():
    journal = _rows(
        ("ssv2:1", "ana", "accepted", "pick", "cup", "10:00:00"),
        ("ssv2:2", "ana", "corrected", "push", "cup", "10:00:30"),  # 30 s
        ("ssv2:3", "ana", "skipped", None, None, "10:01:30"),  # 60 s: work, but no clip
        ("ssv2:4", "ana", "corrected", "pick", "spoon", "10:30:00"),  # 28.5 min: idle, cut
        ("ssv2:5", "ana", "rejected", None, None, "10:30:20"),  # 20 s
        ("ssv2:1", "ben", "accepted", "pick", "cup", "11:00:00"),
    )
    proposals = pd.DataFrame({"clip_id": [f"ssv2:{i}" for i in range(1, 6)], "action": ["pick"] * 5,
                              "object": ["cup"] * 5, "preposition": [None] * 5, "target": [None] * 5})  # fmt: skip
    ana, ben = ag.reviewer_stats(journal, proposals)
    assert ana["reviewer"] == "ana" and ana["clips"] == 4 and ana["decisions"] == 5
    assert ana["active_hours"] == pytest.approx(110 / 3600)
    assert ana["clips_per_hour"] == pytest.approx(4 / (110 / 3600))
    assert ana["median_seconds_per_clip"] == pytest.approx(25)  # judgements after 30 s and 20 s
    # accepted / corrected: 1 (pick cup), 2 (push cup), 4 (pick spoon) against pick cup each
    assert ana["corrected_share"] == {"action": pytest.approx(1 / 3), "object": pytest.approx(1 / 3),
                                      "preposition": 0.0, "target": 0.0}  # fmt: skip
    assert ben["clips"] == 1 and ben["clips_per_hour"] is None and ben["median_seconds_per_clip"] is None
    lines = ag.reviewer_stats_markdown([ana, ben])
    assert lines[2].startswith("| ana | 4 | 5 | 130.9 | 25.0 | 0.33 | 0.33 | 0.00 | 0.00 |")


def test_card_section_lists_reviewers(ws: Workspace):
    _double_review(ws)
    text = "\n".join(ag.card_section(ws))
    assert "## Reviewers" in text and "| ana |" in text and "| ben |" in text
    assert "Double-reviewed clips: 8; Cohen's kappa on actions 0.680 [" in text


# ---- double review ----------------------------------------------------------------------------------
def _clips_table(n: int = 400):
    rows = [_clip(f"ssv2:{i}", split=("train", "test")[i % 2], primitive=("pick", "push", "put", None)[i // 2 % 4])
            for i in range(n)]  # fmt: skip
    rows += [_clip(f"ssv2:x{i}", split="excluded", primitive=None) for i in range(50)]
    return schema.from_rows(rows, schema.CLIPS, "clips")


def test_double_review_sample_is_deterministic_and_stratified():
    clips = _clips_table()
    sample = ag.double_review_sample(clips, 0.1, seed=7)
    assert sample == ag.double_review_sample(clips, 0.1, seed=7) == sorted(sample)
    assert sample != ag.double_review_sample(clips, 0.1, seed=8)
    assert not [c for c in sample if c.startswith("ssv2:x")]  # excluded clips are never sampled
    frame = clips.to_pandas().set_index("clip_id")
    strata = frame.loc[sample].groupby(["split", frame.loc[sample]["primitive"].fillna("-")]).size()
    assert len(strata) == 8 and all(4 <= n <= 6 for n in strata)  # 50 clips per stratum -> 5 +- 1
    reordered = clips.take(np.random.default_rng(0).permutation(clips.num_rows))
    assert ag.double_review_sample(reordered, 0.1, seed=7) == sample  # fixed by clip id, not by row order
    assert ag.double_review_sample(clips, 0, seed=7) == []
    assert len(ag.double_review_sample(clips, 1, seed=7)) == 400
    bigger = ag.double_review_sample(clips, 0.2, seed=7)
    assert len(bigger) == pytest.approx(80, abs=8)


@pytest.mark.parametrize("share", [-0.1, 1.5, "0.1", True])
def test_double_review_share_must_be_a_fraction(share):
    with pytest.raises(ag.AgreementError, match="share .* expected a number from 0 to 1"):
        ag.double_review_sample(_clips_table(10), share)


def test_second_review_never_goes_to_the_first_decider(ws: Workspace):
    with ReviewStore.open(ws) as store:
        for i in (1, 2, 3, 4):
            store.record(f"ssv2:{i}", "ana", "accepted", action="pick", object="cup")
        store.record("ssv2:3", "ana", "skipped")
        store.record("ssv2:6", "ben", "accepted", action="pick", object="cup")
        store.record("ssv2:7", "ana", "accepted", action="pick", object="cup")
        store.undo_last("ana", clip_id="ssv2:7")  # undone: nobody decided 7
    sample = ["ssv2:1", "ssv2:2", "ssv2:3", "ssv2:5", "ssv2:6", "ssv2:7"]  # not 4: not sampled
    journal = ag.read_journal(ws)
    assert ag.second_review_ids(journal, sample, "ben") == ["ssv2:1", "ssv2:2", "ssv2:3"]
    assert ag.second_review_ids(journal, sample, "ana") == ["ssv2:6"]
    assert ag.second_review_ids(journal, sample, "cara") == ["ssv2:1", "ssv2:2", "ssv2:3", "ssv2:6"]
    with ReviewStore.open(ws) as store:
        store.record("ssv2:1", "cara", "accepted", action="pick", object="cup", base_revision=1)
    assert ag.second_review_ids(ag.read_journal(ws), sample, "ben") == ["ssv2:2", "ssv2:3"]  # 1 is done
    assert ag.first_deciders(ag.read_journal(ws))["ssv2:1"] == "ana"


def test_blind_view_holds_nothing_of_the_first_decision(ws: Workspace):
    with ReviewStore.open(ws) as store:
        first = store.record("ssv2:1", "ana", "corrected", action="push", object="cup", note="two cups?").to_dict()
    view = {"clip_id": "ssv2:1", "label": "pick cup", "prediction": {"command": "pick cup", "score": 0.4},
            "decision": first, "history": [first], "status": "corrected", "panel": {"reviewer": "ana"}}  # fmt: skip
    blind = ag.blind_view(view, first, shown=("pick cup",))
    assert blind == {"clip_id": "ssv2:1", "label": "pick cup", "prediction": {"command": "pick cup", "score": 0.4},
                     "panel": {}}  # fmt: skip
    assert ag.leaked_fields(blind, first, shown=("pick cup",)) == []
    with pytest.raises(ag.AgreementError, match="clip ssv2:1: blind view still shows the first decision's note"):
        ag.blind_view({**view, "caption": "two cups?"}, first, shown=("pick cup",))
    with pytest.raises(ag.AgreementError, match="command"):
        ag.blind_view({**view, "fields": {"text": "push cup"}}, first, shown=("pick cup",))
    assert ag.leaked_fields({"rev": {"revision": first["revision"]}}, first) == ["revision"]


# ---- adjudication -----------------------------------------------------------------------------------
def test_adjudicate_set_lists_conflicts_and_disagreements(ws: Workspace):
    _double_review(ws)
    with ReviewStore.open(ws) as store:
        store.record("ssv2:11", "ana", "accepted", action="pick", object="cup")
        store.record("ssv2:11", "ana", "accepted", action="pick", object="cup", base_revision=None)  # stale view
    entries = {e["clip_id"]: e for e in ag.adjudicate_set(ag.read_journal(ws))}
    # 9: ben's judgement was saved while ana's undo was the effective row (base None): a conflict
    assert sorted(entries) == ["ssv2:11", "ssv2:2", "ssv2:4", "ssv2:5", "ssv2:8", "ssv2:9"]
    assert entries["ssv2:2"]["reasons"] == ["disagreement"] and entries["ssv2:11"]["reasons"] == ["conflict"]
    side_by_side = entries["ssv2:4"]["judgements"]
    assert [(j["reviewer"], j["command"]) for j in side_by_side] == [("ana", "push box"), ("ben", "pull box")]
    assert entries["ssv2:8"]["judgements"][1]["status"] == "rejected"


def _table(rows: list[dict]):
    for i, row in enumerate(rows):
        row.setdefault("revision", i + 1)
        row.setdefault("conflict", False)
        row.setdefault("created_at", f"2026-03-01T10:00:{i:02d}.000Z")
    return schema.from_rows(rows, DECISIONS, "journal")


def test_adjudicated_decision_wins_and_settles_the_clip():
    rows = [
        {"clip_id": "ssv2:1", "reviewer": "ana", "status": "corrected", "action": "push", "object": "box",
         "command": "push box"},
        {"clip_id": "ssv2:1", "reviewer": "ben", "status": "corrected", "action": "pull", "object": "box",
         "command": "pull box", "base_revision": 1},
        {"clip_id": "ssv2:1", "reviewer": "judge", "status": "adjudicated", "action": "pull", "object": "box",
         "command": "pull box", "base_revision": 2},
        {"clip_id": "ssv2:1", "reviewer": "ana", "status": "corrected", "action": "push", "object": "box",
         "command": "push box", "base_revision": 3},  # a later row does not undo the adjudication
        {"clip_id": "ssv2:2", "reviewer": "ana", "status": "accepted", "action": "pick", "object": "cup",
         "command": "pick cup"},
        {"clip_id": "ssv2:2", "reviewer": "ben", "status": "skipped"},
    ]  # fmt: skip
    journal = _table(rows)
    effective = {r["clip_id"]: r for r in ag.effective_decisions(journal).to_pylist()}
    assert effective["ssv2:1"]["status"] == "adjudicated" and effective["ssv2:1"]["reviewer"] == "judge"
    assert effective["ssv2:1"]["command"] == "pull box" and effective["ssv2:1"]["created_at"].endswith("02.000Z")
    assert effective["ssv2:2"]["revision"] == 5  # skipped rows never win
    assert ag.adjudicate_set(journal) == []  # adjudicated: settled
    undone = _table([*(dict(r) for r in rows[:3]),
                     {"clip_id": "ssv2:1", "reviewer": "judge", "status": "corrected", "action": "pull",
                      "object": "box", "command": "pull box", "undoes": 3}])  # fmt: skip
    assert ag.effective_decisions(undone).to_pylist()[0]["revision"] == 4  # an undone adjudication is gone
    assert [e["clip_id"] for e in ag.adjudicate_set(undone)] == ["ssv2:1"]


def test_proposals_read_the_newest_object_run_through_runs_never_an_actions_file(ws: Workspace):
    import os
    import time

    from v2c_data.pipeline.runs import RunPaths
    from v2c_data.workspace import write_parquet_atomic

    def run_rows(action, obj):
        return schema.from_rows([{"clip_id": "ssv2:1", "run": "r", "status": "ok", "action": action, "object": obj,
                                  "command": f"{action} {obj}"}], schema.PREDICTIONS, "run")  # fmt: skip

    write_parquet_atomic(ws.predictions_dir / "r.parquet", run_rows("push", "box"), schema.PREDICTIONS)
    parts = RunPaths.of(ws, "live").parts  # a newer run in progress: only its part files so far
    parts.mkdir(parents=True)
    write_parquet_atomic(parts / "part-00000.parquet", run_rows("pull", "spoon"), schema.PREDICTIONS)
    actions = ws.predictions_dir / "live.actions.parquet"  # an actions file, newest of all: no object columns
    actions.write_bytes(b"not the predictions")
    later = time.time() + 5
    os.utime(actions, (later, later))
    proposed = ag._proposals(ws, ["ssv2:1", "ssv2:2"]).set_index("clip_id")
    assert proposed.loc["ssv2:1", "action"] == "pull" and proposed.loc["ssv2:1", "object"] == "spoon"
    assert proposed.loc["ssv2:2", "action"] == "pick"  # no prediction: the label's fields (the review page's rule)
