"""Top-k accuracy of action predictions: the one rule of ``v2c test-action`` and ``v2c evaluate``.

Accuracies are fractions in [0, 1] everywhere they are printed or stored (``0.406``, not ``40.6``).
Torch-free, so the core (evaluate) imports it.
"""

from __future__ import annotations

from collections.abc import Sequence

TOP_K = 5
"""How many primitives a clip's prediction lists, best first (``action_topk``), and the k of top-5."""


def topk_accuracy(true_actions: Sequence[str], topk: Sequence[Sequence[str]]) -> dict[str, float | None]:
    """Top-1 and top-5 accuracy (fractions; None without clips): the one top-k rule of ``v2c evaluate`` and
    ``v2c test-action``. ``topk`` holds each clip's predicted primitives, best first (empty: counted wrong).

    >>> topk_accuracy(["put", "pick"], [["put", "pick"], ["move", "put", "pick"]])
    {'top1': 0.5, 'top5': 1.0}
    """
    n = len(true_actions)
    if not n:
        return {"top1": None, "top5": None}
    pairs = list(zip(true_actions, topk, strict=True))
    return {"top1": sum(bool(len(k)) and k[0] == t for t, k in pairs) / n,
            "top5": sum(t in list(k)[:TOP_K] for t, k in pairs) / n}  # fmt: skip
