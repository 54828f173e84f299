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
import math
import os
import re
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from v2c_data.action.topk import topk_accuracy
from v2c_data.errors import V2CError
from v2c_data.export_format import load_export
from v2c_data.pipeline.runs import load_run_file, run_of_file
from v2c_data.schema import EXPORT_SPLITS, OBJECT_SETS, PRIMITIVES

METRICS: tuple[str, ...] = ("bleu1", "bleu2", "bleu3", "bleu4", "rouge_l", "meteor", "cider")
"""Command metrics, in the paper's column order (B-1..B-4, R, M, C)."""

METRIC_LABELS: dict[str, str] = {"bleu1": "B-1", "bleu2": "B-2", "bleu3": "B-3", "bleu4": "B-4",
                                 "rouge_l": "R", "meteor": "M", "cider": "C"}  # fmt: skip

PTB_PUNCTUATION: frozenset[str] = frozenset(
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--", "...", ";"]
)
"""Tokens the toolkit's PTBTokenizer wrapper drops (``pycocoevalcap.tokenizer.ptbtokenizer.PUNCTUATIONS``)."""

PTB_TOKENIZER = "ptb"
PYTHON_TOKENIZER = "python"


class EvaluationError(V2CError, ValueError):
    """Predictions or ground truth cannot be evaluated; the message names the input."""


class MeteorError(V2CError, RuntimeError):
    """The METEOR jar stopped answering."""


def java_path() -> str | None:
    """The ``java`` the toolkit would run (it calls ``java`` from PATH), or None."""
    return shutil.which("java")


def sanitize(text: str | None) -> str:
    """One line, single spaces, no ``|||``: what METEOR's line protocol and the PTB jar need.

    >>> sanitize("put apple\\ninto ||| bowl  ")
    'put apple into bowl'
    >>> sanitize(None)
    ''
    """
    if text is None or (isinstance(text, float) and math.isnan(text)):
        return ""
    return " ".join(str(text).replace("|||", " ").split())


_PUNCT_SPLIT = re.compile(r"(\.\.\.|--|``|''|[.,;:?!`'()\[\]{}-])")


def python_tokenize(text: str) -> str:
    """PTB-like tokens without Java: lower case, punctuation split off and dropped as the toolkit does.

    Gives the PTB jar's tokens on commands of the grammar (lower-case words, optional trailing period or
    commas); it differs on contractions (PTB splits ``don't`` into ``do n't``) and on brackets.

    >>> python_tokenize("Put the Apple, into bowl.")
    'put the apple into bowl'
    """
    spaced = _PUNCT_SPLIT.sub(r" \1 ", text.lower())
    return " ".join(tok for tok in spaced.split() if tok not in PTB_PUNCTUATION and tok not in "()[]{}")


def ptb_tokenize(texts: Sequence[str]) -> list[str]:
    """Tokenise sanitised one-line ``texts`` with the toolkit's Stanford PTBTokenizer jar, in one JVM call.

    Same command line and punctuation removal as ``pycocoevalcap.tokenizer.ptbtokenizer.PTBTokenizer``;
    the input file goes to a temp folder rather than into the installed package.
    """
    from pycocoevalcap.tokenizer import ptbtokenizer

    if not texts:
        return []
    jar = Path(ptbtokenizer.__file__).resolve().parent / ptbtokenizer.STANFORD_CORENLP_3_4_1_JAR
    with tempfile.TemporaryDirectory(prefix="v2c-ptb-") as tmp:
        source = Path(tmp) / "sentences.txt"
        source.write_text("\n".join(texts), encoding="utf-8")
        cmd = ["java", "-cp", str(jar), "edu.stanford.nlp.process.PTBTokenizer",
               "-preserveLines", "-lowerCase", str(source)]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, check=False)
    lines = done.stdout.decode("utf-8").split("\n")
    if done.returncode != 0 or len(lines) < len(texts):
        raise EvaluationError(
            f"PTBTokenizer ({jar.name}) failed: exit {done.returncode}, {len(lines)} lines for {len(texts)} "
            f"strings: {done.stderr.decode('utf-8', 'replace').strip()[-500:]}"
        )
    lines = lines[: len(texts)]
    return [" ".join(w for w in line.rstrip().split(" ") if w not in PTB_PUNCTUATION) for line in lines]


class _MeteorJar:
    """pycocoevalcap's ``Meteor`` process, fed in bulk: one writer thread, so no round trip per clip."""

    def __init__(self) -> None:
        from pycocoevalcap.meteor.meteor import Meteor

        self._meteor = Meteor()
        self._proc = self._meteor.meteor_p

    def _exchange(self, lines: Sequence[str], num_replies: int) -> list[str]:
        """Write ``lines`` (from a thread) while reading ``num_replies`` reply lines."""

        def write() -> None:
            try:
                for line in lines:
                    self._proc.stdin.write(f"{line}\n".encode())
                self._proc.stdin.flush()
            except OSError:  # the jar died; the reader below reports it with its stderr
                pass

        with self._meteor.lock:
            writer = threading.Thread(target=write, daemon=True)
            writer.start()
            replies = []
            for _ in range(num_replies):
                reply = self._proc.stdout.readline()
                if not reply:
                    self._proc.kill()
                    err = self._proc.stderr.read().decode("utf-8", "replace").strip()[-500:]
                    raise MeteorError(
                        f"METEOR jar exited (code {self._proc.wait()}): {err or 'no message'}; "
                        "skip METEOR with --no-meteor (meteor=False)"
                    )
                replies.append(reply.decode().strip())
            writer.join()
        return replies

    def stats(self, pairs: Sequence[tuple[str, str]]) -> list[str]:
        """METEOR's sufficient statistics of each sanitised ``(reference, hypothesis)`` pair."""
        # Same line as Meteor._stat: "SCORE ||| reference ||| hypothesis".
        lines = [" ||| ".join(("SCORE", ref, hyp.replace("|||", "").replace("  ", " ")))
                 for ref, hyp in pairs]
        return self._exchange(lines, len(lines))

    def corpus_score(self, stats: Sequence[str]) -> tuple[float, list[float]]:
        """Corpus METEOR and per-clip scores of ``stats``, as ``Meteor.compute_score`` computes them."""
        replies = self._exchange(["EVAL" + "".join(f" ||| {s}" for s in stats)], len(stats) + 1)
        return float(replies[-1]), [float(r) for r in replies[:-1]]

    def close(self) -> None:
        """Stop the JVM (the same steps as ``Meteor.__del__``)."""
        with self._meteor.lock:
            if self._proc.poll() is None:
                self._proc.stdin.close()
                self._proc.kill()
                self._proc.wait()


class CommandScorer:
    """BLEU-1..4, ROUGE-L, METEOR and CIDEr of command pairs, by pycocoevalcap, cached per unique string.

    Not a tokenizer-free scorer: references and hypotheses are sanitised and tokenised first (see the
    module note). The METEOR JVM starts with the scorer (it loads in the background) and stops at
    :meth:`close`; use the scorer as a context manager and reuse it for every set and run of an evaluation.

    Args:
        tokenizer: ``"auto"`` (PTB jar when Java is present, else Python), ``"ptb"`` or ``"python"``.
        meteor: compute METEOR (needs Java); without Java it is None and :attr:`notes` says why.
    """

    def __init__(self, tokenizer: str = "auto", meteor: bool = True) -> None:
        has_java = java_path() is not None
        if tokenizer not in ("auto", PTB_TOKENIZER, PYTHON_TOKENIZER):
            raise EvaluationError(f"tokenizer must be auto, ptb or python, not {tokenizer!r}")
        if tokenizer == PTB_TOKENIZER and not has_java:
            raise EvaluationError("tokenizer 'ptb' needs Java ('java' is not on PATH); install a JRE")
        if tokenizer == "auto":
            tokenizer = PTB_TOKENIZER if has_java else PYTHON_TOKENIZER
        self.tokenizer = tokenizer
        self.notes: list[str] = []
        if not has_java:
            self.notes.append(
                "Java not found ('java' is not on PATH): METEOR is missing; commands tokenised by the Python "
                "PTB-equivalent tokenizer (lower case, punctuation dropped). Install a JRE for METEOR."
            )
        elif meteor is False:
            self.notes.append("METEOR not requested: reported as missing")
        self.with_meteor = meteor and has_java
        # Started now: the JVM loads METEOR's paraphrase table while the strings are tokenised and cooked.
        self._jar: _MeteorJar | None = _MeteorJar() if self.with_meteor else None
        self._closed = False
        self._tokens: dict[str, str] = {}
        self._bleu_refs: dict[str, tuple] = {}
        self._bleu_tests: dict[tuple[str, str], dict] = {}
        self._cider_counts: dict[str, dict] = {}
        self._rouge: dict[tuple[str, str], float] = {}
        self._meteor_stats: dict[tuple[str, str], str] = {}

    def __enter__(self) -> CommandScorer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the METEOR JVM; the scorer cannot compute METEOR afterwards."""
        if self._jar is not None:
            self._jar.close()
            self._jar = None
        self.with_meteor, self._closed = False, True

    def tokenize(self, texts: Sequence[str | None]) -> list[str]:
        """Sanitised, tokenised ``texts`` (each unique string tokenised once per scorer)."""
        clean = [sanitize(t) for t in texts]
        todo = sorted({t for t in clean if t and t not in self._tokens})
        if todo:
            if self.tokenizer == PTB_TOKENIZER:
                tokens = ptb_tokenize(todo)
            else:
                tokens = [python_tokenize(t) for t in todo]
            self._tokens.update(zip(todo, tokens, strict=True))
        return [self._tokens[t] if t else "" for t in clean]

    def score(
        self,
        references: Sequence[str],
        hypotheses: Sequence[str | None],
        sets: Mapping[str, Sequence[int] | np.ndarray] | None = None,
    ) -> dict[str, dict[str, float | int | None]]:
        """Corpus metrics of each set of clips (row positions), ``{"overall": all rows}`` by default.

        A missing or empty hypothesis scores 0 on its clip; a set of no clips has None metrics. References
        must be non-empty (raise :class:`EvaluationError` otherwise).
        """
        if self._closed:
            raise EvaluationError("this CommandScorer is closed; make a new one")
        if len(references) != len(hypotheses):
            raise EvaluationError(f"{len(references)} references but {len(hypotheses)} hypotheses")
        refs = self.tokenize(references)
        hyps = self.tokenize(hypotheses)
        if empty := [i for i, r in enumerate(refs) if not r]:
            raise EvaluationError(f"empty reference command at rows {empty[:10]}: every clip needs a command")
        pairs = list(zip(refs, hyps, strict=True))
        self._cook(pairs)
        if sets is None:
            sets = {"overall": np.arange(len(pairs))}
        return {name: self._score_set([pairs[i] for i in rows]) for name, rows in sets.items()}

    def _cook(self, pairs: Sequence[tuple[str, str]]) -> None:
        """Fill the per-string and per-pair caches the set scores are computed from."""
        from pycocoevalcap.bleu import bleu_scorer
        from pycocoevalcap.cider import cider_scorer
        from pycocoevalcap.rouge.rouge import Rouge

        rouge = Rouge()
        new_pairs = [p for p in dict.fromkeys(pairs) if p not in self._rouge]
        for ref, hyp in new_pairs:
            if ref not in self._bleu_refs:
                self._bleu_refs[ref] = bleu_scorer.cook_refs([ref])
            self._bleu_tests[ref, hyp] = bleu_scorer.cook_test(hyp, self._bleu_refs[ref])
            for text in (ref, hyp):
                if text not in self._cider_counts:
                    self._cider_counts[text] = cider_scorer.precook(text)
            self._rouge[ref, hyp] = rouge.calc_score([hyp], [ref])
        if self.with_meteor:
            if todo := [p for p in new_pairs if p not in self._meteor_stats]:
                self._meteor_stats.update(zip(todo, self._jar.stats(todo), strict=True))

    def _score_set(self, pairs: Sequence[tuple[str, str]]) -> dict[str, float | int | None]:
        from pycocoevalcap.bleu.bleu_scorer import BleuScorer
        from pycocoevalcap.cider.cider_scorer import CiderScorer

        result: dict[str, float | int | None] = {"n": len(pairs)} | dict.fromkeys(METRICS)
        if not pairs:
            return result
        bleu = BleuScorer(n=4)  # what Bleu(4).compute_score builds, from cached cooked n-grams
        bleu.crefs = [self._bleu_refs[ref] for ref, _ in pairs]
        bleu.ctest = [self._bleu_tests[pair] for pair in pairs]
        bleu_scores, _ = bleu.compute_score(option="closest", verbose=0)
        result.update(zip(("bleu1", "bleu2", "bleu3", "bleu4"), map(float, bleu_scores), strict=True))
        result["rouge_l"] = float(np.mean(np.array([self._rouge[pair] for pair in pairs])))
        if self.with_meteor:
            result["meteor"] = self._jar.corpus_score([self._meteor_stats[pair] for pair in pairs])[0]
        cider = CiderScorer(n=4, sigma=6.0)  # what Cider().compute_score builds
        cider.crefs = [[self._cider_counts[ref]] for ref, _ in pairs]
        cider.ctest = [self._cider_counts[hyp] for _, hyp in pairs]
        result["cider"] = float(cider.compute_score()[0])
        return result



# ---- reading predictions and ground truth -------------------------------------------------------------
GROUND_TRUTH_SPLITS: tuple[str, ...] = ("test", "test_novel", "self")
"""Export splits evaluated by default: every split but train."""

BY_CHOICES: tuple[str, ...] = ("object_set", "split", "none")
"""How clips are grouped into sets besides ``overall``: the paper's standard / novel, the split, or not."""


def read_table(path: str | os.PathLike, columns: Sequence[str] | None = None) -> pd.DataFrame:
    """Read a Parquet, JSONL (one object per line) or CSV file into a DataFrame, by its suffix.

    Args:
        path: the file.
        columns: columns to read where present (others are skipped); all when None.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise EvaluationError(f"{path}: no such file")
    try:
        if suffix == ".parquet":
            names = pq.read_schema(path).names
            keep = None if columns is None else [c for c in columns if c in names]
            return pq.read_table(path, columns=keep).to_pandas()
        if suffix in (".jsonl", ".ndjson"):
            return _read_jsonl(path)
        if suffix == ".csv":
            return pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    except (OSError, ValueError) as err:
        raise EvaluationError(f"{path}: cannot read it as {suffix[1:]}: {err}") from err
    raise EvaluationError(f"{path}: unknown format {suffix!r}; expected .parquet, .jsonl or .csv")


def _read_jsonl(path: Path) -> pd.DataFrame:
    import orjson

    rows = []
    with path.open("rb") as fh:
        for number, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                row = orjson.loads(line)
            except orjson.JSONDecodeError as err:
                raise EvaluationError(f"{path}:{number}: not a JSON object ({err})") from err
            if not isinstance(row, dict):
                raise EvaluationError(f"{path}:{number}: expected a JSON object, found {type(row).__name__}")
            rows.append(row)
    return pd.DataFrame(rows)


def _check_ids(frame: pd.DataFrame, where: str) -> pd.DataFrame:
    if "clip_id" not in frame.columns:
        raise EvaluationError(f"{where}: missing column 'clip_id' (found {list(frame.columns)})")
    frame = frame[frame["clip_id"].notna()].copy() if frame["clip_id"].isna().any() else frame
    frame["clip_id"] = frame["clip_id"].astype(str)
    duplicated = frame["clip_id"][frame["clip_id"].duplicated()].unique().tolist()
    if duplicated:
        raise EvaluationError(f"{where}: {len(duplicated)} clip ids appear more than once: {duplicated[:5]}")
    return frame.reset_index(drop=True)


def load_ground_truth(path: str | os.PathLike, splits: Sequence[str] | None = None) -> pd.DataFrame:
    """Ground truth as ``clip_id, command[, action, object_set, split]`` rows.

    Args:
        path: an export folder (``WS/exports/NAME/``, reading ``{split}.parquet``) or one
            Parquet/JSONL/CSV file with ``clip_id`` and ``command``.
        splits: export splits to read (default :data:`GROUND_TRUTH_SPLITS`); for a file, rows whose
            ``split`` column is in ``splits`` (all rows when None).
    """

    path = Path(path)
    wanted = ["clip_id", "command", "action", "object_set", "split"]
    if path.is_dir():
        names = tuple(splits) if splits else GROUND_TRUTH_SPLITS
        frames = []
        for split in names:
            if split not in EXPORT_SPLITS:
                raise EvaluationError(f"split {split!r} is not an export split ({', '.join(EXPORT_SPLITS)})")
            table = load_export(path, split)
            frames.append(table.select([c for c in wanted if c in table.column_names]).to_pandas().assign(split=split))
        frame = pd.concat(frames, ignore_index=True)
    else:
        frame = read_table(path, wanted)
        if splits and "split" in frame.columns:
            frame = frame[frame["split"].isin(list(splits))]
    frame = _check_ids(frame, str(path))
    if "command" not in frame.columns:
        raise EvaluationError(f"{path}: missing column 'command' (found {list(frame.columns)})")
    empty = frame["clip_id"][frame["command"].map(sanitize) == ""].tolist()
    if empty:
        raise EvaluationError(f"{path}: {len(empty)} clips have no ground-truth command: {empty[:5]}")
    if "action" in frame.columns:
        _check_actions(frame["action"], frame["clip_id"], f"{path}: field 'action'")
    return frame[[c for c in wanted if c in frame.columns]]


def _check_actions(actions: pd.Series, clip_ids: pd.Series, where: str) -> None:
    bad = actions.notna() & ~actions.isin(PRIMITIVES)
    if bad.any():
        first = int(np.flatnonzero(bad.to_numpy())[0])
        raise EvaluationError(
            f"{where}: clip {clip_ids.iloc[first]}: {actions.iloc[first]!r} is not one of the ten primitives "
            f"({', '.join(PRIMITIVES)}); {int(bad.sum())} such rows"
        )


def _topk_names(value: object, where: str) -> list[str]:
    """Action names, best first, from a topk cell: list of {action, score}, list of names, or JSON text."""
    import orjson

    if value is None or (isinstance(value, float) and math.isnan(value)):
        return []
    if isinstance(value, str):
        if not value.strip():
            return []
        try:
            value = orjson.loads(value)
        except orjson.JSONDecodeError as err:
            raise EvaluationError(f"{where}: not a JSON list ({err})") from err
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, list):
        raise EvaluationError(f"{where}: expected a list of {{action, score}} or of names, found {value!r}")
    names = [item.get("action") if isinstance(item, dict) else item for item in value]
    if bad := [n for n in names if n not in PRIMITIVES]:
        raise EvaluationError(f"{where}: {bad[0]!r} is not one of the ten primitives ({', '.join(PRIMITIVES)})")
    return names


def load_predictions(path: str | os.PathLike) -> pd.DataFrame:
    """Predictions as ``clip_id[, command][, topk]`` rows (``topk``: action names, best first).

    Reads a workspace run (``WS/predictions/RUN.parquet``), ``v2c test-action`` output (no command: action
    metrics only) or any Parquet/JSONL/CSV with ``clip_id`` and ``command`` and/or ``action_topk``/``action``.
    A row whose ``action_source`` is ``label`` (the pipeline copied the clip's label primitive) has ``topk``
    None: it is not a model's prediction and must not count as one.
    """
    path = Path(path)
    wanted = ["clip_id", "command", "action", "action_topk", "action_source"]
    if run_of_file(path) is not None:  # a workspace run: read (and checked) by its owner
        table, info = load_run_file(path)
        if info is not None and info.in_progress:
            raise EvaluationError(f"{path}: run {info.name!r} is in progress or interrupted ({table.num_rows} clips "
                                  f"so far, {info.num_parts} parts); let `v2c predict` finish it")  # fmt: skip
        frame = _check_ids(table.select(wanted).to_pandas(), str(path))
    else:
        frame = _check_ids(read_table(path, wanted), str(path))
    if "command" not in frame.columns and "action_topk" not in frame.columns and "action" not in frame.columns:
        raise EvaluationError(f"{path}: needs a 'command' or 'action_topk' column (found {list(frame.columns)})")
    out = frame[["clip_id"]].copy()
    if "command" in frame.columns:
        out["command"] = frame["command"]
    if "action_topk" in frame.columns:
        out["topk"] = [_topk_names(v, f"{path}: clip {c}: field 'action_topk'")
                       for c, v in zip(frame["clip_id"], frame["action_topk"], strict=True)]  # fmt: skip
        if "action" in frame.columns:  # a row may have a top-1 action but no list
            top1 = frame["action"].tolist()
            out["topk"] = [t or ([a] if isinstance(a, str) else []) for t, a in zip(out["topk"], top1, strict=True)]
    elif "action" in frame.columns:
        out["topk"] = [[a] if isinstance(a, str) and a else [] for a in frame["action"]]
    if "topk" in out.columns:
        _check_actions(out["topk"].map(lambda t: t[0] if t else None), out["clip_id"], f"{path}: field 'action'")
        if "action_source" in frame.columns:
            from_label = (frame["action_source"] == "label").to_numpy()
            out["topk"] = [None if label else t for t, label in zip(out["topk"], from_label, strict=True)]
    return out


# ---- action metrics -----------------------------------------------------------------------------------
NO_ACTION = "none"
"""Confusion-matrix column of clips with no predicted action."""


def action_metrics(true_actions: Sequence[str], topk: Sequence[Sequence[str]]) -> dict:
    """Top-1/top-5 accuracy, per-primitive precision/recall and the confusion matrix.

    Args:
        true_actions: the ground-truth primitive of each clip.
        topk: predicted primitives of each clip, best first (empty: no prediction, counted wrong).

    >>> m = action_metrics(["pick", "put", "put"], [["pick", "put"], ["move", "put"], []])
    >>> m["top1"], m["top5"], m["per_primitive"]["put"]
    (0.3333333333333333, 0.6666666666666666, {'precision': None, 'recall': 0.0, 'support': 2})
    """
    n = len(true_actions)
    top1 = [k[0] if len(k) else NO_ACTION for k in topk]
    columns = [*PRIMITIVES, NO_ACTION]
    counts = np.zeros((len(PRIMITIVES), len(columns)), dtype=np.int64)
    for truth, guess in zip(true_actions, top1, strict=True):
        counts[PRIMITIVES.index(truth), columns.index(guess)] += 1
    per_primitive = {}
    for i, primitive in enumerate(PRIMITIVES):
        predicted, support, hits = int(counts[:, i].sum()), int(counts[i].sum()), int(counts[i, i])
        per_primitive[primitive] = {"precision": hits / predicted if predicted else None,
                                    "recall": hits / support if support else None, "support": support}  # fmt: skip
    return {
        "n": n,
        **topk_accuracy(true_actions, topk),
        "per_primitive": per_primitive,
        "confusion": {"true": list(PRIMITIVES), "predicted": columns, "counts": counts.tolist()},
    }


def confusion_frame(action: Mapping) -> pd.DataFrame:
    """The confusion matrix of :func:`action_metrics` as a DataFrame (rows: true, columns: predicted)."""
    confusion = action["confusion"]
    frame = pd.DataFrame(confusion["counts"], index=confusion["true"], columns=confusion["predicted"])
    frame.index.name, frame.columns.name = "true", "predicted"
    return frame


def confusion_figure(action: Mapping, title: str = ""):
    """A matplotlib ``Figure`` of the confusion matrix (row-normalised colours, counts written in cells)."""
    from matplotlib.figure import Figure

    frame = confusion_frame(action)
    counts = frame.to_numpy()
    rates = counts / np.maximum(counts.sum(axis=1, keepdims=True), 1)
    fig = Figure(figsize=(7.5, 6.0), layout="constrained")
    ax = fig.add_subplot()
    image = ax.imshow(rates, cmap="Blues", vmin=0.0, vmax=1.0)
    ax.set_xticks(range(len(frame.columns)), frame.columns, rotation=45, ha="right")
    ax.set_yticks(range(len(frame.index)), frame.index)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for (row, col), count in np.ndenumerate(counts):
        if count:
            ax.text(col, row, str(count), ha="center", va="center", fontsize=8,
                    color="white" if rates[row, col] > 0.5 else "black")  # fmt: skip
    fig.colorbar(image, ax=ax, label="fraction of the true class")
    ax.set_title(title or f"confusion matrix (top-1 {action['top1']:.3f})")
    return fig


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


def _score_run(scorer: CommandScorer, name: str, path: Path, truth: pd.DataFrame, by: str) -> RunResult:
    predictions = load_predictions(path)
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
    with CommandScorer(tokenizer=tokenizer, meteor=meteor) as scorer:  # METEOR's JVM loads meanwhile
        truth = load_ground_truth(ground_truth, splits)
        runs = [_score_run(scorer, name, Path(path), truth, by) for name, path in runs_in]
        tokenizer_used, notes = scorer.tokenizer, list(scorer.notes)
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
