"""The command scorers: pycocoevalcap's BLEU-1..4, ROUGE-L, METEOR and CIDEr, per unique string."""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence

import numpy as np

from v2c_data.evaluation import EvaluationError, MeteorError
from v2c_data.evaluation.text import PTB_TOKENIZER, PYTHON_TOKENIZER, java_path, ptb_tokenize, python_tokenize, sanitize

METRICS: tuple[str, ...] = ("bleu1", "bleu2", "bleu3", "bleu4", "rouge_l", "meteor", "cider")
"""Command metrics, in the paper's column order (B-1..B-4, R, M, C)."""

METRIC_LABELS: dict[str, str] = {"bleu1": "B-1", "bleu2": "B-2", "bleu3": "B-3", "bleu4": "B-4",
                                 "rouge_l": "R", "meteor": "M", "cider": "C"}  # fmt: skip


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
