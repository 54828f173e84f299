"""The parts of ``v2c evaluate`` (:mod:`v2c_data.evaluate` is the entry point and re-exports them):

- :mod:`.text`: sanitising and tokenising commands (the toolkit's PTB jar, or the Python equivalent);
- :mod:`.scorers`: :class:`~.scorers.CommandScorer`, BLEU-1..4, ROUGE-L, METEOR (one JVM) and CIDEr by
  pycocoevalcap, cached per unique string;
- :mod:`.inputs`: reading predictions and ground truth (export folders, runs, Parquet/JSONL/CSV);
- :mod:`.actions`: action metrics (top-k from :mod:`v2c_data.action.topk`, per primitive, confusion);
- :mod:`v2c_data.evaluate`: the evaluation of runs against the ground truth and its report writers.
"""

from v2c_data.errors import V2CError


class EvaluationError(V2CError, ValueError):
    """Predictions or ground truth cannot be evaluated; the message names the input."""


class MeteorError(V2CError, RuntimeError):
    """The METEOR jar stopped answering."""
