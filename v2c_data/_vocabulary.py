"""The workspace schema's plain values: the primitives, splits, object sets, sources and the schema's version.

No pyarrow here: a command's main process needs these (a workspace's version, a clip's source) before any
table, and :mod:`v2c_data.schema`, which re-exports them, imports pyarrow (~0.1 s). Read them from there.
"""

from __future__ import annotations

PRIMITIVES: tuple[str, ...] = ("touch", "pick", "move", "put", "open", "close", "push", "pull", "pour", "drop")
"""The ten manipulation primitives, in the paper's order; the position is the action id."""

TRANSFER_PRIMITIVES: frozenset[str] = frozenset({"move", "put", "pour"})
"""Primitives whose command may add ``preposition target``; the others name only the object."""

SPLITS: tuple[str, ...] = ("train", "test", "test_novel", "self", "excluded", "unlabelled")
EXPORT_SPLITS: tuple[str, ...] = ("train", "test", "test_novel", "self")
OBJECT_SETS: tuple[str, ...] = ("standard", "novel", "other")
SOURCES: tuple[str, ...] = ("ssv2", "self")

SCHEMA_VERSION = 1
