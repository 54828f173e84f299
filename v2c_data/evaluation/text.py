"""Commands as the toolkit sees them: sanitised, then tokenised by its PTB jar or the Python equivalent."""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from v2c_data.evaluation import EvaluationError

PTB_PUNCTUATION: frozenset[str] = frozenset(
    ["''", "'", "``", "`", "-LRB-", "-RRB-", "-LCB-", "-RCB-", ".", "?", "!", ",", ":", "-", "--", "...", ";"]
)
"""Tokens the toolkit's PTBTokenizer wrapper drops (``pycocoevalcap.tokenizer.ptbtokenizer.PUNCTUATIONS``)."""

PTB_TOKENIZER = "ptb"
PYTHON_TOKENIZER = "python"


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
