"""Evaluation: known answers, agreement with direct pycocoevalcap calls, failure-mode guards, accounting."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import orjson
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from pycocoevalcap.bleu.bleu import Bleu
from pycocoevalcap.cider.cider import Cider
from pycocoevalcap.meteor.meteor import Meteor
from pycocoevalcap.rouge.rouge import Rouge
from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

from v2c_data import evaluate as ev
from v2c_data import schema
from v2c_data.cli import main
from v2c_data.commands import render_command
from v2c_data.export import ExportError, write_manifest
from v2c_data.objects import object_set_of, vocabulary
from v2c_data.schema import SchemaError

needs_java = pytest.mark.skipif(ev.java_path() is None, reason="needs Java for PTBTokenizer and METEOR")


def generated_pairs(n: int, seed: int = 0) -> tuple[list[str], list[str], list[str]]:
    """``n`` (reference, hypothesis, object set) triples of grammar commands; about half the hypotheses differ."""
    rng = random.Random(seed)
    names = vocabulary().names

    def command() -> tuple[str, str]:
        action, obj = rng.choice(schema.PRIMITIVES), rng.choice(names)
        if action in schema.TRANSFER_PRIMITIVES and rng.random() < 0.6:
            return render_command(action, obj, rng.choice(["into", "onto", "next to"]), rng.choice(names)), obj
        return render_command(action, obj), obj

    refs, hyps, sets = [], [], []
    for _ in range(n):
        ref, obj = command()
        refs.append(ref)
        sets.append(object_set_of(obj))
        hyps.append(command()[0] if rng.random() < 0.5 else ref)
    return refs, hyps, sets


def direct_scores(refs: list[str], hyps: list[str], meteor: Meteor | None) -> dict[str, float]:
    """pycocoevalcap called directly, the way its COCOEvalCap does (PTB tokenisation, then each scorer)."""
    tokenizer = PTBTokenizer()
    gts = tokenizer.tokenize({i: [{"caption": r}] for i, r in enumerate(refs)})
    res = tokenizer.tokenize({i: [{"caption": h}] for i, h in enumerate(hyps)})
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    scores = dict(zip(["bleu1", "bleu2", "bleu3", "bleu4"], bleu, strict=True))
    scores["rouge_l"] = Rouge().compute_score(gts, res)[0]
    scores["cider"] = Cider().compute_score(gts, res)[0]
    if meteor is not None:
        scores["meteor"] = meteor.compute_score(gts, res)[0]
    return scores


@pytest.fixture(scope="module")
def scorer():
    """One PTB + METEOR scorer for the module (its JVM starts once)."""
    if ev.java_path() is None:
        pytest.skip("needs Java")
    with ev.CommandScorer() as shared:
        yield shared


@pytest.fixture(scope="module")
def direct_meteor(scorer) -> Meteor:
    """pycocoevalcap's own ``Meteor`` object, the one ``scorer`` runs (one JVM start saved per test run)."""
    scorer.score(["pick spoon"], ["pick cup"])
    return scorer._jar._meteor


# ---- known answers ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("ref", "hyp", "expected"),
    [
        pytest.param("pick spoon", "pick spoon", {"bleu1": 1.0, "bleu2": 1.0, "rouge_l": 1.0}, id="exact"),
        # unigrams 3/4, bigrams 1/3 ("put apple"), equal length: B-1 0.75, B-2 sqrt(0.75/3) = 0.5;
        # LCS "put apple bowl" = 3 of 4: P = R = 0.75, so ROUGE-L 0.75.
        pytest.param("put apple into bowl", "put apple onto bowl", {"bleu1": 0.75, "bleu2": 0.5, "rouge_l": 0.75},
                     id="one-word-off"),
        # B-1 = 1 * brevity penalty exp(1 - 4/2) = e^-1; LCS 2: P = 1, R = 0.5,
        # F = (1 + 1.2^2) * 1 * 0.5 / (0.5 + 1.2^2 * 1) = 1.22 / 1.94.
        pytest.param("put apple into bowl", "put apple", {"bleu1": math.exp(-1), "rouge_l": 1.22 / 1.94},
                     id="short-hypothesis"),
        pytest.param("push block", "open box", {"bleu1": 0.0, "rouge_l": 0.0}, id="disjoint"),
    ],
)
def test_known_answers(ref: str, hyp: str, expected: dict[str, float]) -> None:
    with ev.CommandScorer(tokenizer="python", meteor=False) as scorer:
        scores = scorer.score([ref], [hyp])["overall"]
    for metric, value in expected.items():
        assert scores[metric] == pytest.approx(value, rel=1e-6, abs=1e-9), metric
    assert scores["meteor"] is None and scores["n"] == 1


def test_bleu_corpus_known_answer() -> None:
    # Corpus BLEU-1 sums clipped counts: (2 + 3) correct of (2 + 4) guessed, lengths equal.
    with ev.CommandScorer(tokenizer="python", meteor=False) as scorer:
        scores = scorer.score(["pick spoon", "put apple into bowl"], ["pick spoon", "put apple onto bowl"])
    assert scores["overall"]["bleu1"] == pytest.approx(5 / 6, rel=1e-6)
    assert scores["overall"]["rouge_l"] == pytest.approx((1.0 + 0.75) / 2)


def test_action_metrics_known_answer() -> None:
    truth = ["pick", "pick", "put", "pour"]
    topk = [["pick", "touch"], ["touch", "pick"], ["put"], []]
    m = ev.action_metrics(truth, topk)
    assert m["top1"] == 0.5 and m["top5"] == 0.75
    assert m["per_primitive"]["pick"] == {"precision": 1.0, "recall": 0.5, "support": 2}
    assert m["per_primitive"]["touch"] == {"precision": 0.0, "recall": None, "support": 0}
    confusion = ev.confusion_frame(m)
    assert confusion.shape == (10, 11)
    assert confusion.loc["pick", "touch"] == 1 and confusion.loc["pour", ev.NO_ACTION] == 1
    assert int(confusion.to_numpy().sum()) == 4


# ---- agreement with direct pycocoevalcap calls ---------------------------------------------------------
@needs_java
def test_agrees_with_direct_pycocoevalcap(scorer, direct_meteor) -> None:
    refs, hyps, sets = generated_pairs(300, seed=1)
    hyps[0], hyps[1] = "Put the Apple, into bowl.", "pick spoon ."  # the tokenizer has work to do
    standard = np.flatnonzero(np.array(sets) == "standard")
    ours = scorer.score(refs, hyps, {"overall": np.arange(len(refs)), "standard": standard})
    for name, rows in (("overall", range(len(refs))), ("standard", standard)):
        direct = direct_scores([refs[i] for i in rows], [hyps[i] for i in rows], direct_meteor)
        for metric, value in direct.items():
            assert ours[name][metric] == value, (name, metric)  # exactly equal, not approximately


@needs_java
def test_ptb_tokenize_equals_the_toolkit_wrapper() -> None:
    texts = ["Put the Apple, into bowl.", "pick spoon", "don't drop the (red) egg!", "move cup next-to pan"]
    wrapper = PTBTokenizer().tokenize({i: [{"caption": t}] for i, t in enumerate(texts)})
    assert ev.ptb_tokenize(texts) == [wrapper[i][0] for i in range(len(texts))]


@needs_java
def test_python_tokenizer_matches_ptb_on_commands() -> None:
    refs, hyps, _ = generated_pairs(200, seed=2)
    texts = sorted(set(refs + hyps)) + ["Put the Apple, into bowl.", "PICK SPOON ."]
    assert [ev.python_tokenize(t) for t in texts] == ev.ptb_tokenize(texts)


# ---- failure-mode guards -------------------------------------------------------------------------------
@needs_java
def test_newline_and_separator_do_not_split_meteor(scorer) -> None:
    refs = ["put apple\ninto bowl", "pick ||| spoon", "push\r\nblock", "open box"]
    hyps = ["put apple into\nbowl", "pick spoon |||", "push block", "open\u2028box"]
    dirty = scorer.score(refs, hyps)["overall"]
    clean = scorer.score([ev.sanitize(r) for r in refs], [ev.sanitize(h) for h in hyps])["overall"]
    assert dirty == clean
    assert dirty["meteor"] == pytest.approx(1.0, abs=0.01) and dirty["bleu1"] == pytest.approx(1.0)


@needs_java
def test_empty_predictions_score_zero_without_crashing(scorer, direct_meteor) -> None:
    refs = ["pick spoon", "put apple into bowl", "push block"]
    hyps = [None, "put apple into bowl", "   "]
    ours = scorer.score(refs, hyps)["overall"]
    assert ours == {"n": 3} | direct_scores(refs, ["", hyps[1], ""], direct_meteor)
    alone = scorer.score(["pick spoon"], [""])["overall"]
    assert all(alone[m] == 0 for m in ev.METRICS)


def test_empty_reference_is_an_error() -> None:
    with ev.CommandScorer(tokenizer="python", meteor=False) as scorer:
        with pytest.raises(ev.EvaluationError, match=r"empty reference command at rows \[1\]"):
            scorer.score(["pick spoon", " \n"], ["pick spoon", "pick spoon"])


@needs_java
def test_one_meteor_jvm_per_evaluation(tmp_path, monkeypatch) -> None:
    starts = []
    original = Meteor.__init__

    def counting_init(self) -> None:
        starts.append(self)
        original(self)

    monkeypatch.setattr(Meteor, "__init__", counting_init)
    gt, _ = write_ground_truth(tmp_path)
    preds = [write_predictions(tmp_path / f"run{i}.jsonl", seed=i) for i in range(3)]
    report = ev.evaluate(preds, gt)
    assert len(starts) == 1  # three runs, three sets each: one JVM
    assert all(run.sets[s]["meteor"] is not None for run in report.runs for s in ("overall", "standard", "novel"))
    assert starts[0].meteor_p.poll() is not None  # stopped when the evaluation ended


@needs_java
def test_a_dead_meteor_jar_is_a_clear_error() -> None:
    with ev.CommandScorer(tokenizer="python") as scorer:
        scorer._jar._proc.kill()
        with pytest.raises(ev.MeteorError, match=r"METEOR jar exited .*--no-meteor"):
            scorer.score(["pick spoon"], ["pick cup"])


def test_without_java_meteor_is_missing(tmp_path, monkeypatch) -> None:
    gt, _ = write_ground_truth(tmp_path)
    pred = write_predictions(tmp_path / "run.jsonl")
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    assert ev.java_path() is None
    report = ev.evaluate([pred], gt)
    overall = report.runs[0].sets["overall"]
    assert overall["meteor"] is None and overall["bleu4"] is not None
    assert "Python PTB-equivalent" in report.tokenizer
    assert any("Java not found" in note for note in report.notes)
    with pytest.raises(ev.EvaluationError, match="needs Java"):
        ev.CommandScorer(tokenizer="ptb")


# ---- reading, joining, accounting ----------------------------------------------------------------------
def write_ground_truth(tmp_path, n: int = 40) -> tuple[str, pd.DataFrame]:
    refs, _, sets = generated_pairs(n, seed=7)
    frame = pd.DataFrame({"clip_id": [f"ssv2:{i}" for i in range(n)], "command": refs,
                          "action": [r.split()[0] for r in refs], "object_set": sets})  # fmt: skip
    path = tmp_path / "gt.parquet"
    frame.to_parquet(path)
    return str(path), frame


def write_predictions(path, seed: int = 0, n: int = 40) -> str:
    _, hyps, _ = generated_pairs(n, seed=7 + 100 * (seed + 1))
    rows = [{"clip_id": f"ssv2:{i}", "command": h, "action_topk": [{"action": h.split()[0], "score": 0.9}]}
            for i, h in enumerate(hyps)]  # fmt: skip
    path.write_bytes(b"\n".join(orjson.dumps(r) for r in rows) + b"\n")
    return str(path)


def test_missing_clips_are_counted_and_listed(tmp_path) -> None:
    gt, frame = write_ground_truth(tmp_path)
    preds = pd.DataFrame({"clip_id": [*frame["clip_id"][2:], "ssv2:999"], "command": [*frame["command"][2:], "x"]})
    path = tmp_path / "run.csv"
    preds.to_csv(path, index=False)
    report = ev.evaluate([path], gt, tokenizer="python", meteor=False, out=tmp_path / "out")
    run = report.runs[0]
    assert run.missing == {"predictions": ["ssv2:0", "ssv2:1"], "ground_truth": ["ssv2:999"]}
    assert run.sets["overall"]["n"] == 38 and run.sets["overall"]["bleu4"] == pytest.approx(1.0)
    assert run.sets["standard"]["n"] + run.sets["novel"]["n"] + run.sets.get("other", {"n": 0})["n"] == 38
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["missing"] == {"predictions": ["ssv2:0", "ssv2:1"], "ground_truth": ["ssv2:999"]}
    assert "2 ground-truth clips without a prediction (ssv2:0, ssv2:1)" in (tmp_path / "out" / "report.md").read_text()


def test_report_files_and_shape(tmp_path) -> None:
    gt, _ = write_ground_truth(tmp_path)
    runs = [f"full={write_predictions(tmp_path / 'a.jsonl', seed=0)}",
            f"ablation={write_predictions(tmp_path / 'b.jsonl', seed=1)}"]
    report = ev.evaluate(runs, gt, baseline="full", tokenizer="python", meteor=False, out=tmp_path / "out")
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [r["name"] for r in saved["runs"]] == ["full", "ablation"]
    for run in saved["runs"]:
        assert set(run["sets"]) - {"other"} == {"standard", "novel", "overall"}
        assert set(run["sets"]["overall"]) == {"n", *ev.METRICS}
        assert set(run["action"]) >= {"top1", "top5", "per_primitive", "confusion"}
    ablation = report.runs[1]
    base, other = report.runs[0].sets["overall"]["bleu1"], ablation.sets["overall"]["bleu1"]
    assert ablation.gain["overall"]["bleu1"] == pytest.approx((other - base) / base)
    assert report.runs[0].gain is None
    table = pd.read_csv(tmp_path / "out" / "report.csv")
    assert list(table.columns) == ["run", "set", "n", *ev.METRICS, "top1", "top5"] and len(table) == 8
    markdown = (tmp_path / "out" / "report.md").read_text()
    assert "| Run | n | B-1 | B-2 | B-3 | B-4 | R | M | C |" in markdown and "Relative gain over `full`" in markdown
    assert (tmp_path / "out" / "confusion_full.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert pd.read_csv(tmp_path / "out" / "confusion_ablation.csv", index_col=0).shape == (10, 11)


def test_export_folder_and_action_only_predictions(tmp_path, monkeypatch) -> None:
    export = tmp_path / "exports" / "v1"
    export.mkdir(parents=True)
    refs, _, sets = generated_pairs(12, seed=3)
    parts = {"train": range(0, 3), "test": range(3, 8), "test_novel": range(8, 11), "self": range(11, 12)}
    for split, part in parts.items():
        rows = [{"clip_id": f"c{i}", "split": split, "action": refs[i].split()[0],
                 "action_id": schema.PRIMITIVES.index(refs[i].split()[0]), "command": refs[i],
                 "object_set": sets[i], "provenance": "label"} for i in part]  # fmt: skip
        pq.write_table(schema.from_rows(rows, schema.EXPORT, split), export / f"{split}.parquet")
    write_manifest(export, "v1", {split: len(part) for split, part in parts.items()})
    topk = [{"action": "pick", "score": 0.6}, {"action": "put", "score": 0.3}]
    rows = [{"clip_id": f"c{i}", "split": "test", "action": "pick", "action_id": 1, "action_score": 0.6,
             "action_topk": topk} for i in range(12)]  # fmt: skip
    pq.write_table(schema.from_rows(rows, schema.ACTION_PREDICTIONS, "p"), tmp_path / "action_predictions.parquet")
    starts = []
    monkeypatch.setattr(Meteor, "__init__", lambda self: starts.append(self))  # METEOR left at its default (on)
    report = ev.evaluate([tmp_path / "action_predictions.parquet"], export, by="split", tokenizer="python")
    assert starts == [] and not any("METEOR" in note for note in report.notes)  # no command scored: no JVM
    run = report.runs[0]
    assert run.sets == {} and any("no 'command' column" in note for note in run.notes)
    assert run.action["n"] == 9 and set(run.action["sets"]) == {"test", "test_novel", "self", "overall"}
    assert run.missing["ground_truth"] == ["c0", "c1", "c2"]  # train clips are not evaluated by default
    truth = [refs[i].split()[0] for i in range(3, 12)]
    assert run.action["top1"] == pytest.approx(np.mean([a == "pick" for a in truth]))
    assert run.action["top5"] == pytest.approx(np.mean([a in ("pick", "put") for a in truth]))
    only_test = ev.load_ground_truth(export, splits=["test"])
    assert only_test["clip_id"].tolist() == [f"c{i}" for i in range(3, 8)]


def test_workspace_run_predictions(tmp_path) -> None:
    gt, frame = write_ground_truth(tmp_path, n=5)
    rows = [{"clip_id": c, "run": "r1", "status": "ok", "command": cmd, "action": cmd.split()[0],
             "action_topk": [{"action": cmd.split()[0], "score": 1.0}]}
            for c, cmd in zip(frame["clip_id"], frame["command"], strict=True)]  # fmt: skip
    for row in rows:
        row["action_source"] = "model"
    rows[0].update(status="failed", command=None, action=None, action_topk=None, action_source="none")
    rows[1]["action_source"] = "label"  # the pipeline copied the label: not a prediction
    path = tmp_path / "predictions" / "r1.parquet"
    path.parent.mkdir()
    pq.write_table(schema.from_rows(rows, schema.PREDICTIONS, "p"), path)
    run = ev.evaluate([path], gt, tokenizer="python", meteor=False).runs[0]
    assert run.name == "r1" and run.sets["overall"]["n"] == 5
    assert any("1 clips have no predicted command" in note for note in run.notes)
    assert run.action["n"] == 4 and run.action["top1"] == pytest.approx(0.75)  # row 0 wrong, row 1 left out
    assert any("1 clips have their label's action" in note for note in run.notes)
    for row in rows:
        row["action_source"] = "label"
    pq.write_table(schema.from_rows(rows, schema.PREDICTIONS, "p"), path)
    run = ev.evaluate([path], gt, tokenizer="python", meteor=False).runs[0]
    assert run.action is None and any("actions come from the clips' labels" in note for note in run.notes)


@pytest.mark.parametrize(
    ("content", "suffix", "match"),
    [
        pytest.param("clip_id,command\na,pick spoon\na,pick cup\n", ".csv",
                     r"1 clip ids appear more than once: \['a'\]", id="duplicate-ids"),
        pytest.param("command\npick spoon\n", ".csv", "missing column 'clip_id'", id="no-clip-id"),
        pytest.param('{"clip_id": "ssv2:0", "command": "x"}\n{oops\n', ".jsonl", r"run\.jsonl:2: not a JSON object",
                     id="bad-json-line"),
        pytest.param('{"clip_id": "ssv2:0", "action_topk": ["fly"]}\n', ".jsonl",
                     "clip ssv2:0: field 'action_topk': 'fly' is not one of the ten primitives", id="bad-action"),
        pytest.param("clip_id,action_topk\nssv2:0,[pick\n", ".csv", "clip ssv2:0: field 'action_topk': not a JSON list",
                     id="bad-topk-json"),
        pytest.param("clip_id,score\nssv2:0,1\n", ".csv", "needs a 'command' or 'action_topk' column", id="no-command"),
        pytest.param("x", ".txt", "unknown format '.txt'", id="unknown-format"),
        pytest.param("clip_id,command\nnope,pick spoon\n", ".csv", "none of its 1 clips is in the ground truth",
                     id="disjoint-ids"),
    ],
)
def test_bad_predictions_name_the_input(tmp_path, content: str, suffix: str, match: str) -> None:
    gt, _ = write_ground_truth(tmp_path, n=3)
    path = tmp_path / f"run{suffix}"
    path.write_text(content)
    with pytest.raises(ev.EvaluationError, match=match):
        ev.evaluate([path], gt, tokenizer="python", meteor=False)


def test_punctuation_only_reference_names_the_clip(tmp_path) -> None:
    gt = tmp_path / "gt.csv"
    gt.write_text("clip_id,command\na,pick spoon\nb,...\n")
    pred = tmp_path / "run.csv"
    pred.write_text("clip_id,command\na,pick spoon\nb,pick cup\n")
    with pytest.raises(ev.EvaluationError, match=r"1 commands are empty once tokenised: \['b'\]"):
        ev.evaluate([pred], gt, tokenizer="python", meteor=False)


def test_workspace_runs_are_read_by_their_owner(tmp_path) -> None:
    from v2c_data.pipeline.runs import RunPaths, write_part
    from v2c_data.workspace import Workspace

    gt, frame = write_ground_truth(tmp_path, n=3)
    ws = Workspace.create(tmp_path / "ws")
    paths = RunPaths.of(ws, "r1")
    rows = [{"clip_id": c, "run": "r1", "status": "ok", "command": cmd} for c, cmd in zip(frame["clip_id"],
                                                                                       frame["command"], strict=True)]
    write_part(paths, rows, 0)
    with pytest.raises(ev.EvaluationError, match=r"r1.parquet: run 'r1' is in progress or interrupted \(3 clips"):
        ev.evaluate([paths.table], gt, tokenizer="python", meteor=False)
    paths.parts.joinpath("part-000000.parquet").unlink()
    pq.write_table(pa.table({"clip_id": frame["clip_id"], "command": frame["command"]}), paths.table)
    with pytest.raises(SchemaError, match=r"predictions/r1.parquet: missing columns \['run', 'status'"):
        ev.evaluate([paths.table], gt, tokenizer="python", meteor=False)


def test_bad_ground_truth_names_the_input(tmp_path) -> None:
    path = tmp_path / "gt.csv"
    path.write_text("clip_id,command\na,pick spoon\nb,\nc,push block\n")
    with pytest.raises(ev.EvaluationError, match=r"gt\.csv: 1 clips have no ground-truth command: \['b'\]"):
        ev.load_ground_truth(path)
    with pytest.raises(ExportError, match="not an export folder"):
        ev.load_ground_truth(tmp_path)
    with pytest.raises(ev.EvaluationError, match="'validation' is not an export split"):
        ev.load_ground_truth(tmp_path, splits=["validation"])


def test_run_names(tmp_path) -> None:
    gt, _ = write_ground_truth(tmp_path, n=3)
    pred = write_predictions(tmp_path / "run.jsonl", n=3)
    with pytest.raises(ev.EvaluationError, match="two predictions files are named 'run'"):
        ev.evaluate([pred, pred], gt, tokenizer="python", meteor=False)
    with pytest.raises(ev.EvaluationError, match="baseline 'full' is not one of the runs"):
        ev.evaluate([pred], gt, baseline="full", tokenizer="python", meteor=False)


# ---- CLI -----------------------------------------------------------------------------------------------
def test_cli_evaluate(tmp_path, capsys) -> None:
    gt, _ = write_ground_truth(tmp_path)
    pred = write_predictions(tmp_path / "run.jsonl")
    main(["evaluate", "-p", pred, "-g", gt, "--tokenizer", "python", "--no-meteor", "--by", "none",
          "--out", str(tmp_path / "o")])  # fmt: skip
    out = capsys.readouterr().out
    assert "overall" in out and "bleu4" in out and "report written to" in out
    assert (tmp_path / "o" / "report.json").is_file()


def test_cli_errors(tmp_path, capsys) -> None:
    gt, _ = write_ground_truth(tmp_path, n=3)
    with pytest.raises(SystemExit) as done:
        main(["evaluate", "-p", "x.csv"])
    assert done.value.code == 2 and "--ground-truth" in capsys.readouterr().err
    pred = write_predictions(tmp_path / "run.jsonl", n=3)
    with pytest.raises(SystemExit) as done:
        main(["evaluate", "-p", pred, "-g", gt, "--baseline", "nope", "--tokenizer", "python"])
    assert done.value.code == 1 and "baseline 'nope' is not one of the runs" in capsys.readouterr().err
