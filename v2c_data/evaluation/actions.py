"""Action metrics: top-1/top-5 (the one rule of :mod:`v2c_data.action.topk`), per-primitive precision and
recall, the confusion matrix."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from v2c_data.action.topk import topk_accuracy
from v2c_data.schema import PRIMITIVES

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
