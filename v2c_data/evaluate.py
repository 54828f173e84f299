"""Evaluation: the paper's metrics over a run's predictions and the reviewed ground truth.

Command metrics are BLEU-1..4, ROUGE-L, METEOR and CIDEr of the COCO caption toolkit
(``pycocoevalcap``), so the numbers compare with the published tables; action metrics are top-1/top-5
accuracy, per-primitive precision/recall and a confusion matrix. Scores are reported per object set
(standard / novel, as in the paper's Table 2) and overall.

How the toolkit is called, and why it gives the same numbers as calling it directly:

- Strings are sanitised first (whitespace runs, newlines included, become one space; ``|||`` is removed),
  which leaves clean commands unchanged and keeps METEOR's line protocol from splitting or hanging.
- With Java, commands are tokenised by the toolkit's Stanford PTBTokenizer jar (one JVM call for all
  unique strings); without Java by :func:`python_tokenize` (lower case, PTB punctuation split off and
  dropped: the same tokens for commands of the grammar), and METEOR is reported as missing.
- Per-clip work is done once per unique string or (reference, hypothesis) pair and shared by every set
  and run: BLEU's cooked n-grams, ROUGE-L, METEOR's sufficient statistics and CIDEr's n-gram counts. The
  corpus scores of each set are then computed by the toolkit's own scorers (``BleuScorer``,
  ``CiderScorer``, METEOR's ``EVAL`` over the set's statistics), so they equal direct calls.
- One METEOR JVM serves a whole evaluation (:class:`CommandScorer` is a context manager).

>>> with CommandScorer(tokenizer="python", meteor=False) as scorer:
...     scores = scorer.score(["pick spoon", "put apple into bowl"], ["pick spoon", "put apple onto bowl"])
>>> round(scores["overall"]["bleu1"], 3), round(scores["overall"]["rouge_l"], 3), scores["overall"]["meteor"]
(0.833, 0.875, None)
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from v2c_data.action.topk import topk_accuracy
from v2c_data.evaluation import EvaluationError, MeteorError
from v2c_data.evaluation.actions import NO_ACTION, action_metrics, confusion_figure, confusion_frame
from v2c_data.evaluation.inputs import (
    BY_CHOICES,
    GROUND_TRUTH_SPLITS,
    load_ground_truth,
    load_predictions,
    read_table,
)
from v2c_data.evaluation.scorers import METRIC_LABELS, METRICS, CommandScorer
from v2c_data.evaluation.text import (
    PTB_PUNCTUATION,
    PTB_TOKENIZER,
    PYTHON_TOKENIZER,
    java_path,
    ptb_tokenize,
    python_tokenize,
    sanitize,
)
from v2c_data.schema import EXPORT_SPLITS, OBJECT_SETS

__all__ = [
    "BY_CHOICES", "GROUND_TRUTH_SPLITS", "METRICS", "METRIC_LABELS", "NO_ACTION", "PTB_PUNCTUATION", "PTB_TOKENIZER",
    "PYTHON_TOKENIZER", "CommandScorer", "EvaluationError", "EvaluationReport", "MeteorError", "RunResult",
    "action_metrics", "confusion_figure", "confusion_frame", "evaluate", "java_path", "load_ground_truth",
    "load_predictions", "parse_run", "ptb_tokenize", "python_tokenize", "read_table", "sanitize", "topk_accuracy",
]  # fmt: skip


# ---- the evaluation and its report --------------------------------------------------------------------
SET_TITLES: dict[str, str] = {"standard": "a) Standard objects", "novel": "b) Novel objects (zero-shot)",
                              "other": "Other objects", "overall": "Overall"}  # fmt: skip


@dataclass
class RunResult:
    """The scores of one predictions file against the ground truth."""

    name: str
    path: str
    sets: dict[str, dict]  # set -> {"n": ..., metric: value}; {} when the run has no commands
    action: dict | None  # action_metrics(...) plus "sets": {set: {"n", "top1", "top5"}}; None without actions
    missing: dict[str, list[str]]  # "predictions": ground-truth clips it lacks; "ground_truth": extra clips
    notes: list[str] = field(default_factory=list)
    gain: dict[str, dict[str, float | None]] | None = None  # set (or "action") -> metric -> relative gain

    def to_dict(self) -> dict:
        action = None if self.action is None else {k: v for k, v in self.action.items() if k != "confusion"}
        if action is not None:
            action["confusion"] = self.action["confusion"]
        return {"name": self.name, "path": self.path, "sets": self.sets, "action": action,
                "missing": self.missing, "gain": self.gain, "notes": self.notes}  # fmt: skip


@dataclass
class EvaluationReport:
    """Every run's scores, the ground truth they were scored on, and how. Written by :meth:`to_files`."""

    runs: list[RunResult]
    ground_truth: str
    splits: list[str] | None
    by: str
    baseline: str | None
    tokenizer: str
    notes: list[str]

    def to_dict(self) -> dict:
        """The ``report.json`` object: ``{"runs": [...], "missing": {...}, ...}`` (metrics as fractions)."""
        missing = {side: sorted({c for run in self.runs for c in run.missing[side]})
                   for side in ("predictions", "ground_truth")}  # fmt: skip
        return {"runs": [run.to_dict() for run in self.runs], "missing": missing,
                "ground_truth": self.ground_truth, "splits": self.splits, "by": self.by,
                "baseline": self.baseline, "tokenizer": self.tokenizer, "notes": self.notes}  # fmt: skip

    def to_frame(self) -> pd.DataFrame:
        """One row per run and set: ``run, set, n, bleu1..cider, top1, top5`` (the ``report.csv`` rows)."""
        rows = []
        for run in self.runs:
            action_sets = (run.action or {}).get("sets", {})
            for name in dict.fromkeys([*run.sets, *action_sets]):
                scores = run.sets.get(name, {})
                action = action_sets.get(name, {})
                rows.append({"run": run.name, "set": name, "n": scores.get("n", action.get("n")),
                             **{m: scores.get(m) for m in METRICS},
                             "top1": action.get("top1"), "top5": action.get("top5")})  # fmt: skip
        return pd.DataFrame(rows, columns=["run", "set", "n", *METRICS, "top1", "top5"])

    def to_markdown(self) -> str:
        """The report as Markdown: one table per set like the paper's Table 2, then actions and notes."""
        splits = ", ".join(self.splits) if self.splits else "all rows"
        lines = ["# Evaluation", "", f"Ground truth: `{self.ground_truth}` ({splits}). "
                 f"Tokenizer: {self.tokenizer}. Sets by: {self.by}.", ""]  # fmt: skip
        header = "| Run | n | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |"
        rule = "|---|---:|" + "---:|" * len(METRICS)
        for set_name in dict.fromkeys(s for run in self.runs for s in run.sets):
            lines += [f"## {SET_TITLES.get(set_name, set_name)}", "", header, rule]
            for run in (run for run in self.runs if set_name in run.sets):
                scores = run.sets[set_name]
                cells = [_fmt(scores.get(m)) for m in METRICS]
                lines.append(f"| {run.name} | {scores['n']} | " + " | ".join(cells) + " |")
            gains = [run for run in self.runs if run.gain and set_name in run.gain]
            if gains:
                lines += ["", f"Relative gain over `{self.baseline}`:", "", header, rule]
                for run in gains:
                    cells = [_pct(run.gain[set_name].get(m)) for m in METRICS]
                    lines.append(f"| {run.name} | {run.sets[set_name]['n']} | " + " | ".join(cells) + " |")
            lines.append("")
        with_action = [run for run in self.runs if run.action]
        if with_action:
            sets = list(dict.fromkeys(s for run in with_action for s in run.action["sets"]))
            lines += ["## Action", "", "| Run | " + " | ".join(f"{s} n | {s} Top-1 | {s} Top-5" for s in sets) + " |",
                      "|---|" + "---:|" * (3 * len(sets))]  # fmt: skip
            for run in with_action:
                cells = []
                for s in sets:
                    a = run.action["sets"].get(s, {})
                    cells += [str(a.get("n", "")), _fmt(a.get("top1")), _fmt(a.get("top5"))]
                lines.append(f"| {run.name} | " + " | ".join(cells) + " |")
            lines.append("")
            for run in with_action:
                lines += [f"### Per primitive: {run.name}", "", "| Primitive | support | precision | recall |",
                          "|---|---:|---:|---:|"]  # fmt: skip
                for primitive, m in run.action["per_primitive"].items():
                    lines.append(f"| {primitive} | {m['support']} | {_fmt(m['precision'])} | {_fmt(m['recall'])} |")
                lines += ["", f"Confusion matrix (rows: true, columns: predicted): `confusion_{_slug(run.name)}.csv`, "
                          f"`confusion_{_slug(run.name)}.png`.", ""]  # fmt: skip
        lines += ["## Missing clips", ""]
        for run in self.runs:
            lacking = _listing(run.missing["predictions"], "ground-truth clips without a prediction")
            extra = _listing(run.missing["ground_truth"], "predicted clips not in the ground truth")
            lines.append(f"- {run.name}: {lacking}; {extra}")
        notes = self.notes + [f"{run.name}: {note}" for run in self.runs for note in run.notes]
        if notes:
            lines += ["", "## Notes", "", *[f"- {note}" for note in notes]]
        return "\n".join(lines) + "\n"

    def to_files(self, out: str | os.PathLike) -> dict[str, Path]:
        """Write report.md, report.json, report.csv and each run's confusion matrix (CSV, PNG) into ``out``."""
        import orjson

        from v2c_data.workspace import write_bytes_atomic

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        written = {"md": out / "report.md", "json": out / "report.json", "csv": out / "report.csv"}
        write_bytes_atomic(written["md"], self.to_markdown().encode())
        json_bytes = orjson.dumps(self.to_dict(), option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
        write_bytes_atomic(written["json"], json_bytes + b"\n")
        write_bytes_atomic(written["csv"], self.to_frame().to_csv(index=False).encode())
        for run in self.runs:
            if run.action:
                slug = _slug(run.name)
                csv_path, png_path = out / f"confusion_{slug}.csv", out / f"confusion_{slug}.png"
                write_bytes_atomic(csv_path, confusion_frame(run.action).to_csv().encode())
                with io.BytesIO() as buffer:
                    confusion_figure(run.action, title=f"{run.name}: top-1 {run.action['top1']:.3f}").savefig(
                        buffer, format="png", dpi=110
                    )
                    write_bytes_atomic(png_path, buffer.getvalue())
                written[f"confusion_{slug}.csv"], written[f"confusion_{slug}.png"] = csv_path, png_path
        return written


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value * 100:+.1f}%"


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def _listing(ids: Sequence[str], what: str, shown: int = 10) -> str:
    if not ids:
        return f"0 {what}"
    more = f", ... ({len(ids) - shown} more; all in report.json)" if len(ids) > shown else ""
    return f"{len(ids)} {what} ({', '.join(ids[:shown])}{more})"


def parse_run(spec: str | os.PathLike | tuple[str, str | os.PathLike]) -> tuple[str, Path]:
    """``(name, path)`` of a ``--predictions`` value: ``PATH`` (named by its stem) or ``NAME=PATH``.

    >>> parse_run("full=runs/a.parquet")
    ('full', PosixPath('runs/a.parquet'))
    >>> parse_run("predictions/baseline.parquet")
    ('baseline', PosixPath('predictions/baseline.parquet'))
    """
    if isinstance(spec, tuple):
        return spec[0], Path(spec[1])
    text = str(spec)
    if "=" in text and not Path(text).exists():
        name, _, path = text.partition("=")
        if name:
            return name, Path(path)
    return Path(text).stem, Path(text)


def _set_rows(truth: pd.DataFrame, by: str) -> tuple[dict[str, np.ndarray], list[str]]:
    """Row positions of ``overall`` and each group of ``by``, plus notes on groups that cannot be formed."""
    overall = {"overall": np.arange(len(truth))}
    if by == "none":
        return overall, []
    if by not in truth.columns:
        return overall, [f"ground truth has no '{by}' column: only the overall set is reported"]
    values = truth[by].to_numpy()
    order = OBJECT_SETS if by == "object_set" else EXPORT_SPLITS
    names = [v for v in order if (values == v).any() or (by == "object_set" and v != "other")]
    names += sorted({v for v in values if isinstance(v, str)} - set(order))
    return {name: np.flatnonzero(values == name) for name in names} | overall, []


def _score_run(scorer: CommandScorer, name: str, path: Path, predictions: pd.DataFrame, truth: pd.DataFrame,
               by: str) -> RunResult:  # fmt: skip
    in_truth = predictions["clip_id"].isin(truth["clip_id"])
    joined = truth.merge(predictions, on="clip_id", how="inner", suffixes=("", "_predicted"))
    missing = {"predictions": sorted(set(truth["clip_id"]) - set(predictions["clip_id"])),
               "ground_truth": sorted(predictions["clip_id"][~in_truth])}  # fmt: skip
    if joined.empty:
        raise EvaluationError(
            f"{path}: none of its {len(predictions)} clips is in the ground truth "
            f"(first ids: {predictions['clip_id'].head(3).tolist()} vs {truth['clip_id'].head(3).tolist()})"
        )
    rows, notes = _set_rows(joined, by)
    if missing["predictions"] or missing["ground_truth"]:
        notes.append(f"scored on the {len(joined)} clips on both sides; "
                     f"{len(missing['predictions'])} ground-truth clips have no prediction and "
                     f"{len(missing['ground_truth'])} predictions are not in the ground truth (listed)")  # fmt: skip
    sets: dict[str, dict] = {}
    if "command_predicted" in joined.columns:
        if empty := [c for c, t in zip(joined["clip_id"], scorer.tokenize(joined["command"]), strict=True) if not t]:
            raise EvaluationError(f"ground truth: {len(empty)} commands are empty once tokenised: {empty[:5]}")
        hypotheses = joined["command_predicted"].tolist()
        if num_empty := sum(not sanitize(h) for h in hypotheses):
            notes.append(f"{num_empty} clips have no predicted command: each scores 0 on that clip")
        sets = scorer.score(joined["command"].tolist(), hypotheses, rows)
        for set_name, scores in sets.items():
            if scores["n"] == 1:
                notes.append(f"set {set_name} has one clip: CIDEr's document frequency is degenerate "
                             "(every n-gram's idf is log(1/1) = 0, so CIDEr is 0)")  # fmt: skip
            elif scores["n"] == 0:
                notes.append(f"set {set_name} has no clips: its metrics are missing")
    else:
        notes.append("predictions have no 'command' column (action predictions only): command metrics not computed")
    action = _score_actions(joined, rows, notes) if "topk" in joined.columns else None
    return RunResult(name=name, path=str(path), sets=sets, action=action, missing=missing, notes=notes)


def _score_actions(joined: pd.DataFrame, rows: Mapping[str, np.ndarray], notes: list[str]) -> dict | None:
    """Action metrics of the clips whose action came from a model, overall and per set."""
    if "action" not in joined.columns or joined["action"].isna().any():
        notes.append("ground truth has no 'action' for every clip: action metrics not computed")
        return None
    by_model = np.array([t is not None for t in joined["topk"]], dtype=bool)
    if not by_model.any():
        notes.append("actions come from the clips' labels (action_source = label), not from a model: "
                     "action metrics not computed")  # fmt: skip
        return None
    if not by_model.all():
        notes.append(f"{int((~by_model).sum())} clips have their label's action (action_source = label): "
                     "left out of the action metrics")  # fmt: skip
    truth, topk = joined["action"].to_numpy(), joined["topk"].to_numpy()
    action = action_metrics(truth[by_model].tolist(), topk[by_model].tolist())
    action["sets"] = {}
    for set_name, positions in rows.items():
        keep = positions[by_model[positions]]
        part = action_metrics(truth[keep].tolist(), topk[keep].tolist())
        action["sets"][set_name] = {k: part[k] for k in ("n", "top1", "top5")}
    return action


def _relative_gains(run: RunResult, base: RunResult) -> dict[str, dict[str, float | None]]:
    def gain(value: float | None, reference: float | None) -> float | None:
        return None if value is None or not reference else (value - reference) / reference

    gains = {s: {m: gain(scores.get(m), base.sets[s].get(m)) for m in METRICS}
             for s, scores in run.sets.items() if s in base.sets}  # fmt: skip
    if run.action and base.action:
        gains["action"] = {k: gain(run.action[k], base.action[k]) for k in ("top1", "top5")}
    return gains


def evaluate(
    predictions: Sequence[str | os.PathLike | tuple[str, str | os.PathLike]],
    ground_truth: str | os.PathLike,
    *,
    splits: Sequence[str] | None = None,
    by: str = "object_set",
    baseline: str | None = None,
    out: str | os.PathLike | None = None,
    tokenizer: str = "auto",
    meteor: bool = True,
) -> EvaluationReport:
    """Score each predictions file against the ground truth; one report row per run.

    Args:
        predictions: files (``PATH`` or ``NAME=PATH``, or ``(name, path)``): workspace runs, ``v2c
            test-action`` output, or any Parquet/JSONL/CSV with ``clip_id`` and ``command``/``action_topk``.
        ground_truth: an export folder or a file (see :func:`load_ground_truth`).
        splits: export splits to evaluate (default test, test_novel, self).
        by: sets besides ``overall``: ``object_set`` (standard / novel), ``split`` or ``none``.
        baseline: name of the run the others' relative gains are computed against.
        out: folder for report.md / report.json / report.csv and confusion matrices (nothing written if None).
        tokenizer: ``auto``, ``ptb`` or ``python`` (see :class:`CommandScorer`).
        meteor: compute METEOR (needs Java).
    """
    if by not in BY_CHOICES:
        raise EvaluationError(f"by must be one of {', '.join(BY_CHOICES)}, not {by!r}")
    if not predictions:
        raise EvaluationError("give at least one predictions file")
    runs_in = [parse_run(spec) for spec in predictions]
    names = [name for name, _ in runs_in]
    if duplicated := sorted({n for n in names if names.count(n) > 1}):
        raise EvaluationError(f"two predictions files are named {duplicated[0]!r}; name them with NAME=PATH")
    if baseline is not None and baseline not in names:
        raise EvaluationError(f"baseline {baseline!r} is not one of the runs ({', '.join(names)})")
    loaded = [load_predictions(Path(path)) for _, path in runs_in]
    # METEOR's JVM (seconds to load its paraphrase table) only when a run has commands, e.g. not for action-only
    # `v2c test-action` output; it loads while the ground truth is read.
    has_commands = any("command" in predictions.columns for predictions in loaded)
    with CommandScorer(tokenizer=tokenizer, meteor=meteor and has_commands) as scorer:
        truth = load_ground_truth(ground_truth, splits)
        runs = [_score_run(scorer, name, Path(path), predictions, truth, by)
                for (name, path), predictions in zip(runs_in, loaded, strict=True)]  # fmt: skip
        tokenizer_used = scorer.tokenizer
        notes = [note for note in scorer.notes if has_commands or not note.startswith("METEOR not requested")]
    if baseline is not None:
        base = runs[names.index(baseline)]
        for run in runs:
            if run is not base:
                run.gain = _relative_gains(run, base)
    split_names = list(splits) if splits else (list(GROUND_TRUTH_SPLITS) if Path(ground_truth).is_dir() else None)
    described = ("PTB (Stanford CoreNLP 3.4.1 jar of pycocoevalcap)" if tokenizer_used == PTB_TOKENIZER
                 else "Python PTB-equivalent (lower case, PTB punctuation dropped)")  # fmt: skip
    report = EvaluationReport(runs=runs, ground_truth=str(ground_truth), splits=split_names, by=by,
                              baseline=baseline, tokenizer=described, notes=notes)  # fmt: skip
    if out is not None:
        report.to_files(out)
    return report
