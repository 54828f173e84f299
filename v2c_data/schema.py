"""Arrow schemas of every workspace table, declared once and checked on write and read.

The ten primitives and their ids live here too (like HF datasets' ``ClassLabel``): every table that
stores an action id uses :data:`PRIMITIVES` to map it.

>>> PRIMITIVES.index("put")
3
>>> validate(pa.table({"clip_id": ["ssv2:1"]}), CLIPS, "clips.parquet")
Traceback (most recent call last):
...
v2c_data.schema.SchemaError: clips.parquet: missing columns ['source', 'source_split', ...]
"""

from __future__ import annotations

import pyarrow as pa

from v2c_data.errors import V2CError

PRIMITIVES: tuple[str, ...] = ("touch", "pick", "move", "put", "open", "close", "push", "pull", "pour", "drop")
"""The ten manipulation primitives, in the paper's order; the position is the action id."""

TRANSFER_PRIMITIVES: frozenset[str] = frozenset({"move", "put", "pour"})
"""Primitives whose command may add ``preposition target``; the others name only the object."""

SPLITS: tuple[str, ...] = ("train", "test", "test_novel", "self", "excluded", "unlabelled")
EXPORT_SPLITS: tuple[str, ...] = ("train", "test", "test_novel", "self")
OBJECT_SETS: tuple[str, ...] = ("standard", "novel", "other")
SOURCES: tuple[str, ...] = ("ssv2", "self")

SCHEMA_VERSION = 1

CLIPS = pa.schema(
    [
        ("clip_id", pa.string()),  # ssv2:<id> | self:<sha256 prefix>
        ("source", pa.string()),  # ssv2 | self
        ("source_split", pa.string()),  # train | validation | test | self
        ("video_path", pa.string()),  # absolute or workspace-relative path of the original video, null if none
        ("video_status", pa.string()),  # ok | missing | null (not checked)
        ("template_id", pa.int32()),
        ("template", pa.string()),
        ("label", pa.string()),
        ("placeholders", pa.list_(pa.string())),
        ("primitive", pa.string()),  # null when excluded or unlabelled
        ("excluded_reason", pa.string()),
        ("object_text", pa.string()),
        ("object", pa.string()),
        ("target_text", pa.string()),
        ("target", pa.string()),
        ("preposition", pa.string()),
        ("command", pa.string()),  # null when excluded or unlabelled
        ("object_set", pa.string()),  # standard | novel | other
        ("split", pa.string()),  # train | test | test_novel | self | excluded | unlabelled
        # Filled by ingest (self-recorded) and `v2c keyframes`; null until then.
        ("sha256", pa.string()),
        ("num_frames", pa.int32()),
        ("fps", pa.float64()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("duration_s", pa.float64()),
        ("codec", pa.string()),
        ("rotation", pa.int32()),
        ("media_path", pa.string()),  # browser-playable copy, relative to WS/media
        ("thumbnail_path", pa.string()),  # relative to WS/media
        ("keyframes", pa.list_(pa.int32())),  # frame indices, in time order
        ("keyframe_paths", pa.list_(pa.string())),  # JPEGs relative to WS/media
    ]
)

ACTION_TOPK = pa.list_(pa.struct([("action", pa.string()), ("score", pa.float64())]))
"""Top-k actions, best first, scores as probabilities."""

EXPORT = pa.schema(
    [
        ("clip_id", pa.string()),
        ("video_path", pa.string()),
        ("split", pa.string()),  # train | test | test_novel | self
        ("action", pa.string()),
        ("action_id", pa.int32()),  # PRIMITIVES.index(action)
        ("object", pa.string()),
        ("preposition", pa.string()),
        ("target", pa.string()),
        ("command", pa.string()),
        ("object_set", pa.string()),  # standard | novel | other
        ("provenance", pa.string()),  # label | reviewed
        ("reviewer", pa.string()),
        ("reviewed_at", pa.string()),  # ISO 8601 UTC, null for label provenance
        ("revision", pa.int64()),  # journal revision the row comes from, null for label provenance
    ]
)
"""One ground-truth row of ``exports/NAME/{split}.parquet``; training and evaluation read this."""

ACTION_PREDICTIONS = pa.schema(
    [
        ("clip_id", pa.string()),
        ("split", pa.string()),
        ("action", pa.string()),  # top-1
        ("action_id", pa.int32()),
        ("action_score", pa.float64()),
        ("action_topk", ACTION_TOPK),
    ]
)
"""What ``v2c test-action`` writes; ``v2c predict --action`` and ``v2c evaluate`` read it."""

REJECTED = pa.schema(
    [
        ("source", pa.string()),  # ssv2 | self
        ("source_file", pa.string()),
        ("entry_index", pa.int64()),  # position in the source file (0-based), null for files
        ("entry_id", pa.string()),  # SSv2 id or file name, null when the entry has none
        ("field", pa.string()),
        ("reason", pa.string()),  # short machine-readable reason, e.g. missing_field
        ("detail", pa.string()),  # human-readable explanation
    ]
)


class SchemaError(V2CError, ValueError):
    """A table does not match its declared schema."""


def validate(table: pa.Table, schema: pa.Schema, where: str) -> pa.Table:
    """Return ``table`` with exactly ``schema``'s columns, order and types, or raise :class:`SchemaError`.

    Missing columns are an error; extra columns are an error; types are cast safely (int64 -> int32
    fails loudly on overflow).
    """
    missing = [n for n in schema.names if n not in table.column_names]
    extra = [n for n in table.column_names if n not in schema.names]
    if missing:
        raise SchemaError(f"{where}: missing columns {missing}")
    if extra:
        raise SchemaError(f"{where}: unexpected columns {extra}; expected exactly {schema.names}")
    table = table.select(schema.names)
    try:
        return table.cast(schema.remove_metadata())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
        raise SchemaError(f"{where}: column types do not match the schema: {err}") from err


def empty(schema: pa.Schema) -> pa.Table:
    """An empty table of ``schema``."""
    return schema.empty_table()


def from_rows(rows: list[dict], schema: pa.Schema, where: str) -> pa.Table:
    """Build a table of ``schema`` from dict rows; keys not given are null."""
    columns = {name: [row.get(name) for row in rows] for name in schema.names}
    return validate(pa.table(columns, schema=schema), schema, where)
