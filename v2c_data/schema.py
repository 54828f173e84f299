"""Arrow schemas of every workspace table, declared once and checked on write and read.

The ten primitives and their ids live here too (like HF datasets' ``ClassLabel``): every table that
stores an action id uses :data:`PRIMITIVES` to map it (declared in :mod:`v2c_data._vocabulary` with the
other plain values, which need no pyarrow).

>>> PRIMITIVES.index("put")
3
>>> validate(pa.table({"clip_id": ["ssv2:1"]}), CLIPS, "clips.parquet")
Traceback (most recent call last):
...
v2c_data.schema.SchemaError: clips.parquet: missing columns ['source', 'source_split', ...]
"""

from __future__ import annotations

import pyarrow as pa

from v2c_data._vocabulary import (  # noqa: F401 - declared there without pyarrow, re-exported here
    EXPORT_SPLITS,
    OBJECT_SETS,
    PRIMITIVES,
    SCHEMA_VERSION,
    SOURCES,
    SPLITS,
    TRANSFER_PRIMITIVES,
)
from v2c_data.errors import V2CError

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
        ("flag_note", pa.string()),  # the reviewer's note when the clip is flagged (kept from its label), else null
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

# ---- predictions (owner: issue 6, v2c_data/pipeline) ---------------------------------------------------
PREDICTION_STATUSES: tuple[str, ...] = ("ok", "partial", "failed")
"""ok: a command from the pipeline; partial: a part missing (see ``reason``); failed: nothing to compose."""

PREDICTION_REASONS: tuple[str, ...] = (
    "no_video",  # no video file for the clip (video_path null or missing)
    "unreadable_video",  # OpenCV could not decode it
    "no_detections",  # the detector found no object box
    "no_usable_track",  # object boxes, but no track long enough to select from
    "too_many_objects",  # more than two interacting objects: not guessed
    "no_namer",  # no --vlm / --namer given, or no crop to name (no video)
    "unnamed",  # the namer's answer normalised to nothing
    "no_action",  # neither --action nor a label primitive
    "detector_error",  # the detector raised for this clip (detail has the message)
)
"""Machine-readable values of ``PREDICTIONS.reason`` (the first missing piece, in pipeline order)."""

TRACK = pa.struct(
    [
        ("track_id", pa.int32()),
        ("kind", pa.string()),  # hand | object
        ("label", pa.string()),  # detector's category when it gives one (Something-Else), else null
        ("role", pa.string()),  # P1 | P2 for object tracks that were classified, null otherwise
        ("displacement", pa.float64()),  # D(o) = sum of centre steps, pixels
        ("vertical_variance", pa.float64()),  # V(o) = Var of the centre's y, pixels^2
        ("frame_index", pa.list_(pa.int32())),  # per box, ascending
        ("xyxy", pa.list_(pa.list_(pa.float64(), 4))),  # per box, pixels of the decoded frame
        ("score", pa.list_(pa.float64())),  # per box, detector confidence in [0, 1]
        ("contact", pa.list_(pa.string())),  # per box: none|self|other|portable|stationary
        ("side", pa.list_(pa.string())),  # per box (hand-object detector): left | right
    ]
)
"""One trajectory of :class:`v2c_data.pipeline.tracks.Tracks`, stored nested in ``PREDICTIONS.tracks``."""

SELECTION = pa.struct(
    [
        ("role", pa.string()),  # object | target | candidate (--no-selection)
        ("track_id", pa.int32()),
        ("frame_index", pa.int32()),  # frame of the chosen instance (crop)
        ("xyxy", pa.list_(pa.float64(), 4)),
        ("blur", pa.float64()),  # B(o): variance of the Laplacian of the crop (null without video)
        ("hand_iou", pa.float64()),  # IoU(o, h) with the hand box in the same frame (0 without a hand)
        ("quality", pa.float64()),  # alpha * B_normalised - beta * IoU, the value argmax'ed
        ("crop_path", pa.string()),  # JPEG relative to WS/media (under ws.clip_media_dir), null without video
        ("answer", pa.string()),  # the namer's raw answer ("unknown" under its threshold), null when not named
        ("name", pa.string()),  # the canonical name (objects.normalize of the answer), null when unknown
        ("name_set", pa.string()),  # standard | novel | other
        ("score", pa.float64()),  # the namer's confidence in ``name`` (of its best name when unknown), null if none
        # where the name came from: imagenet | coco | openimages | learned | vlm | clip (pipeline.names.NAME_SOURCES);
        # null when not named. Added after version 1's first files: a run written without it reads it as null.
        ("name_source", pa.string()),
    ]
)
"""One selected object instance of a clip and what the namer called it."""

PREDICTIONS = pa.schema(
    [
        ("clip_id", pa.string()),
        ("run", pa.string()),
        ("status", pa.string()),  # PREDICTION_STATUSES
        ("reason", pa.string()),  # PREDICTION_REASONS, null when ok
        ("detail", pa.string()),  # human-readable: everything that is missing and why
        ("num_frames", pa.int32()),  # decoded frames (or annotated frames without video)
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("keyframes", pa.list_(pa.int32())),  # frame indices the detector saw, in time order
        ("tracks", pa.list_(TRACK)),
        ("object_selection", SELECTION),  # P1 (or the best P2 when no track is pickable); null if none
        ("target_selection", SELECTION),  # P2 when there is a P1; null otherwise
        ("candidates", pa.list_(SELECTION)),  # --no-selection: every object track, named; else []
        ("action", pa.string()),  # top-1 primitive, null when none
        ("action_score", pa.float64()),
        ("action_topk", ACTION_TOPK),
        ("action_source", pa.string()),  # model | prior | label_prior | label | none (pipeline.predict)
        ("object", pa.string()),  # canonical name of the object (from object_selection.name)
        ("preposition", pa.string()),  # transfer primitives with a target only
        ("target", pa.string()),  # canonical name of the target (transfer primitives only)
        ("command", pa.string()),  # commands.render_command(...); null without an object
    ]
)
"""``WS/predictions/RUN.parquet``: one row per clip of a ``v2c predict`` run.

The run's settings (detector, namer, thresholds, ablation switches) are stored twice: as JSON in the
Parquet schema metadata under ``b"v2c.run"`` and in the sidecar ``WS/predictions/RUN.json``.
"""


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
    target = schema.remove_metadata()
    if table.schema.equals(target):  # the same types up to field names and metadata (a table read back: lists'
        return _relabelled(table, target)  # child is "element" in Parquet, "item" here): no cast needed
    try:
        return table.cast(target)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as err:
        raise SchemaError(f"{where}: column types do not match the schema: {err}") from err


def _relabelled(table: pa.Table, target: pa.Schema) -> pa.Table:
    """``table.cast(target)`` for a table whose types equal ``target``'s but for nested field names and
    metadata: the same buffers viewed with ``target``'s types (a cast imports pyarrow.compute, ~0.1 s a process)."""
    columns = []
    for column, field in zip(table.columns, target, strict=True):
        if column.type.equals(field.type, check_metadata=True):
            columns.append(column)
        else:
            columns.append(pa.chunked_array([chunk.view(field.type) for chunk in column.chunks], field.type))
    return pa.Table.from_arrays(columns, schema=target)


def empty(schema: pa.Schema) -> pa.Table:
    """An empty table of ``schema`` (``schema.empty_table()``, which imports pandas, ~0.3 s of CPU)."""
    try:
        return pa.Table.from_arrays([_plain_array([], field.type) for field in schema], schema=schema)
    except _NotPlain:  # a type the plain converter lacks
        return schema.empty_table()


def from_rows(rows: list[dict], schema: pa.Schema, where: str) -> pa.Table:
    """Build a table of ``schema`` from dict rows; keys not given are null. A value of the wrong type is a
    :class:`SchemaError` naming ``where`` and the column.

    Rows of plain Python values (str, int, float, bool, None, lists, tuples and dicts of them) are converted
    by :func:`to_array`'s own converter, anything else by pyarrow's, with the same result.
    """
    columns = {name: [row.get(name) for row in rows] for name in schema.names}
    try:
        table = pa.Table.from_arrays([_plain_array(columns[f.name], f.type) for f in schema], schema=schema)
    except _NotPlain:
        try:
            table = pa.table(columns, schema=schema)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as err:
            bad = next((n for n in schema.names if not _converts(columns[n], schema.field(n).type)), None)
            raise SchemaError(f"{where}: column {bad!r}: {err}" if bad else f"{where}: {err}") from err
    return validate(table, schema, where)


def to_array(values: list, type_: pa.DataType) -> pa.Array:
    """``pa.array(values, type_)``, built from the values' bytes when they are plain Python values (str, int,
    float, bool, None; lists, tuples and dicts of them for list, fixed-size list and struct types), else by
    pyarrow. The same array either way; the point is that pyarrow's converter imports pandas (~0.3-0.4 s of CPU
    a process) at its first use, which a ``v2c`` command writing its rows does not need.

    >>> to_array(["a", None, "ü"], pa.string()).to_pylist()
    ['a', None, 'ü']
    >>> to_array([[1, 2], None, []], pa.list_(pa.int32())).to_pylist()
    [[1, 2], None, []]
    """
    try:
        return _plain_array(values, type_)
    except _NotPlain:
        return pa.array(values, type=type_)


def scalar(value: object, type_: pa.DataType) -> pa.Scalar:
    """``pa.scalar(value, type_)`` by :func:`to_array` (a compute function given a Python value converts it with
    pyarrow's converter, which imports pandas).

    >>> scalar("self", pa.string())
    <pyarrow.StringScalar: 'self'>
    """
    return to_array([value], type_)[0]


class _NotPlain(Exception):
    """A value the plain converter leaves to pyarrow's (a numpy scalar, an out-of-range int, a type it lacks)."""


def _typecode(size: int) -> str:
    from array import array

    return next(code for code in "ilq" if array(code).itemsize == size)


_INT_CODES = {pa.int32(): _typecode(4), pa.int64(): _typecode(8)}
_EXACT_FLOAT_INT = 2**53  # larger ints are not exactly a float64: pyarrow refuses them, so does this


def _validity(values: list) -> tuple[pa.Buffer | None, int]:
    bitmap = bytearray((len(values) + 7) // 8)
    nulls = 0
    for i, value in enumerate(values):
        if value is None:
            nulls += 1
        else:
            bitmap[i >> 3] |= 1 << (i & 7)
    return (pa.py_buffer(bitmap) if nulls else None), nulls


def _plain_array(values: list, type_: pa.DataType) -> pa.Array:
    """The array of plain Python ``values`` (see :func:`to_array`); raise :class:`_NotPlain` for others."""
    from array import array
    from itertools import accumulate

    n = len(values)
    validity, nulls = _validity(values)
    try:
        if type_ == pa.string():
            if any(type(v) is not str for v in values if v is not None):
                raise _NotPlain
            parts = [b"" if v is None else v.encode("utf-8") for v in values]
            offsets = array(_INT_CODES[pa.int32()], [0, *accumulate(map(len, parts))])
            return pa.Array.from_buffers(type_, n, [validity, pa.py_buffer(offsets), pa.py_buffer(b"".join(parts))],
                                         null_count=nulls)  # fmt: skip
        if type_ in _INT_CODES:
            if any(type(v) is not int for v in values if v is not None):
                raise _NotPlain
            data = array(_INT_CODES[type_], [0 if v is None else v for v in values])
            return pa.Array.from_buffers(type_, n, [validity, pa.py_buffer(data)], null_count=nulls)
        if type_ == pa.float64():
            if any(type(v) is not float and not (type(v) is int and -_EXACT_FLOAT_INT <= v <= _EXACT_FLOAT_INT)
                   for v in values if v is not None):  # fmt: skip
                raise _NotPlain
            data = array("d", [0.0 if v is None else v for v in values])
            return pa.Array.from_buffers(type_, n, [validity, pa.py_buffer(data)], null_count=nulls)
        if type_ == pa.bool_():
            if any(type(v) is not bool for v in values if v is not None):
                raise _NotPlain
            bits, _ = _validity([True if v else None for v in values])
            return pa.Array.from_buffers(type_, n, [validity, bits or pa.py_buffer(b"\xff" * ((n + 7) // 8))],
                                         null_count=nulls)  # fmt: skip
        if pa.types.is_list(type_):
            if any(type(v) not in (list, tuple) for v in values if v is not None):
                raise _NotPlain
            flat = [item for v in values if v is not None for item in v]
            offsets = array(_INT_CODES[pa.int32()], [0, *accumulate(0 if v is None else len(v) for v in values)])
            child = _plain_array(flat, type_.value_type)
            return pa.Array.from_buffers(type_, n, [validity, pa.py_buffer(offsets)], null_count=nulls,
                                         children=[child])  # fmt: skip
        if pa.types.is_fixed_size_list(type_):
            size = type_.list_size
            if any(type(v) not in (list, tuple) or len(v) != size for v in values if v is not None):
                raise _NotPlain
            flat = [item for v in values for item in ((None,) * size if v is None else v)]
            child = _plain_array(flat, type_.value_type)
            return pa.Array.from_buffers(type_, n, [validity], null_count=nulls, children=[child])
        if pa.types.is_struct(type_):
            names = {field.name for field in type_}
            if any(type(v) is not dict or not v.keys() <= names for v in values if v is not None):
                raise _NotPlain
            children = [_plain_array([None if v is None else v.get(field.name) for v in values], field.type)
                        for field in type_]  # fmt: skip
            return pa.Array.from_buffers(type_, n, [validity], null_count=nulls, children=children)
    except (OverflowError, UnicodeEncodeError) as err:  # pyarrow's converter says what is wrong
        raise _NotPlain from err
    raise _NotPlain


def _converts(values: list, type_: pa.DataType) -> bool:
    try:
        pa.array(values, type=type_)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        return False
    return True
