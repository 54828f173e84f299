"""schema.py on its own: validate's rules (missing, extra, order, casts), from_rows, empty, and every table
schema round-tripping through Parquet."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from v2c_data import schema
from v2c_data.schema import SchemaError, empty, from_rows, validate

TABLES = {"CLIPS": schema.CLIPS, "EXPORT": schema.EXPORT, "ACTION_PREDICTIONS": schema.ACTION_PREDICTIONS,
          "REJECTED": schema.REJECTED, "PREDICTIONS": schema.PREDICTIONS}  # fmt: skip


def test_primitives_and_splits_are_the_papers():
    assert schema.PRIMITIVES == ("touch", "pick", "move", "put", "open", "close", "push", "pull", "pour", "drop")
    assert schema.TRANSFER_PRIMITIVES == {"move", "put", "pour"} and schema.TRANSFER_PRIMITIVES < set(schema.PRIMITIVES)
    assert set(schema.EXPORT_SPLITS) < set(schema.SPLITS) and "excluded" not in schema.EXPORT_SPLITS


def test_validate_orders_columns_and_casts_safely():
    table = pa.table({"score": [0.5], "clip_id": ["ssv2:1"], "action_id": pa.array([3], pa.int64())})
    target = pa.schema([("clip_id", pa.string()), ("action_id", pa.int32()), ("score", pa.float64())])
    out = validate(table, target, "t.parquet")
    assert out.schema.equals(target) and out.to_pylist() == [{"clip_id": "ssv2:1", "action_id": 3, "score": 0.5}]
    with pytest.raises(SchemaError, match=r"t.parquet: column types do not match the schema"):
        validate(table.set_column(2, "action_id", pa.array([2**40])), target, "t.parquet")  # int32 overflow
    with pytest.raises(SchemaError, match=r"t.parquet: missing columns \['score'\]"):
        validate(table.drop(["score"]), target, "t.parquet")
    with pytest.raises(SchemaError, match=r"t.parquet: unexpected columns \['extra'\]; expected exactly"):
        validate(table.append_column("extra", pa.array([1])), target, "t.parquet")
    with pytest.raises(SchemaError, match="column types"):
        validate(table.set_column(0, "score", pa.array(["high"])), target, "t.parquet")


def test_validate_drops_the_schemas_metadata():
    target = pa.schema([("clip_id", pa.string())]).with_metadata({b"k": b"v"})
    assert validate(pa.table({"clip_id": ["a"]}), target, "t").schema.metadata is None


@pytest.mark.parametrize("name", sorted(TABLES))
def test_every_table_schema_round_trips_through_parquet(name, tmp_path):
    table_schema = TABLES[name]
    assert empty(table_schema).num_rows == 0 and empty(table_schema).schema.equals(table_schema)
    rows = from_rows([{"clip_id": "ssv2:1"}, {"clip_id": "self:ab"}], table_schema, name)  # the rest null
    assert rows.schema.equals(table_schema.remove_metadata()) and rows.num_rows == 2
    assert all(rows[n].null_count == 2 for n in table_schema.names if n != "clip_id")
    pq.write_table(rows, tmp_path / "t.parquet")
    assert validate(pq.read_table(tmp_path / "t.parquet"), table_schema, name).equals(rows)


@pytest.mark.parametrize("name", sorted(TABLES))
def test_a_table_read_back_is_validated_as_a_cast_would_give_it(name, tmp_path):
    """Parquet names a list's child "element", the schemas "item": validate views the same buffers with the
    schema's types (no pyarrow.compute import) and gives exactly what the cast gives."""
    table_schema = TABLES[name]
    rows = from_rows([{"clip_id": "ssv2:1"}, {"clip_id": "self:ab"}], table_schema, name)
    pq.write_table(rows, tmp_path / "t.parquet")
    read = pq.read_table(tmp_path / "t.parquet")
    validated = validate(read, table_schema, name)
    cast = read.select(table_schema.names).cast(table_schema.remove_metadata())
    assert validated.schema.equals(cast.schema, check_metadata=True) and validated.equals(cast)
    validated.validate(full=True)


def test_from_rows_fills_nested_columns_and_names_where_a_bad_value_is():
    topk = [{"action": "put", "score": 0.7}, {"action": "move", "score": 0.2}]
    row = {"clip_id": "ssv2:1", "split": "test", "action": "put", "action_id": 3, "action_score": 0.7,
           "action_topk": topk}  # fmt: skip
    assert from_rows([row], schema.ACTION_PREDICTIONS, "p").to_pylist() == [row]
    with pytest.raises(SchemaError, match=r"^p: column 'action_id': "):
        from_rows([{**row, "action_id": "three"}], schema.ACTION_PREDICTIONS, "p")


def _random_value(type_: pa.DataType, rng, depth: int = 0):
    """A plain Python value of ``type_`` (None a fifth of the time): what v2c's rows hold."""
    import random

    assert isinstance(rng, random.Random)
    if rng.random() < 0.2:
        return None
    if type_ == pa.string():
        return rng.choice(["", "a", "put apple into bowl", "ü€😀", "x" * rng.randint(0, 40)])
    if type_ == pa.int32():
        return rng.choice([0, -1, 1, 2**31 - 1, -(2**31), rng.randint(-1000, 1000)])
    if type_ == pa.int64():
        return rng.choice([0, 2**63 - 1, -(2**63), rng.randint(-(10**12), 10**12)])
    if type_ == pa.float64():
        return rng.choice([0.0, -0.0, 1.5, float("inf"), float("-inf"), rng.uniform(-1e6, 1e6), 3, -(2**53)])
    if type_ == pa.bool_():
        return rng.random() < 0.5
    if pa.types.is_list(type_):
        return [_random_value(type_.value_type, rng, depth + 1) for _ in range(rng.randint(0, 4))]
    if pa.types.is_fixed_size_list(type_):
        return tuple(_random_value(type_.value_type, rng, depth + 1) for _ in range(type_.list_size))
    if pa.types.is_struct(type_):
        return {f.name: _random_value(f.type, rng, depth + 1) for f in type_ if rng.random() < 0.9}
    raise AssertionError(type_)


@pytest.mark.parametrize("name", sorted(TABLES))
def test_from_rows_of_plain_values_equals_pyarrows_conversion(name):
    """from_rows builds the arrays of plain Python values itself (pyarrow's converter imports pandas): the
    same table as pyarrow's, NaN, infinities, unicode, int32/int64 limits, nested nulls included."""
    import random

    rng = random.Random(name)
    table_schema = TABLES[name]
    nan_row = {"clip_id": "nan"} | {f.name: float("nan") for f in table_schema if f.type == pa.float64()}
    for rows in [[], [nan_row], *([{f.name: _random_value(f.type, rng) for f in table_schema} for _ in range(n)]
                                  for n in (1, 7, 64, 200))]:  # fmt: skip
        built = from_rows(rows, table_schema, name)
        expected = validate(pa.table({n: [r.get(n) for r in rows] for n in table_schema.names}, schema=table_schema),
                            table_schema, name)  # fmt: skip
        built.validate(full=True)
        assert built.schema.equals(expected.schema, check_metadata=True)
        assert built.equals(expected) or rows == [nan_row]  # NaN is not equal to itself; as text it is
        assert str(built.to_pylist()) == str(expected.to_pylist())


@pytest.mark.parametrize(("values", "type_"), [
    pytest.param([2**31], pa.int32(), id="int32-overflow"),
    pytest.param([True], pa.int32(), id="bool-as-int"),
    pytest.param([1.5], pa.int64(), id="float-as-int"),
    pytest.param([2**53 + 1], pa.float64(), id="int-not-exactly-a-float"),
    pytest.param([b"bytes"], pa.string(), id="bytes-as-string"),
    pytest.param(["\ud800"], pa.string(), id="lone-surrogate"),
    pytest.param([[1.0, 2.0]], pa.list_(pa.float64(), 4), id="short-fixed-list"),
    pytest.param([{"action": "put", "other": 1}], schema.ACTION_TOPK.value_type, id="extra-struct-key"),
    pytest.param([1], pa.string(), id="int-as-string"),
])  # fmt: skip
def test_to_array_leaves_what_is_not_plain_to_pyarrow(values, type_):
    """Outside plain values to_array is pa.array: the same array, or the same error."""
    try:
        expected = pa.array(values, type=type_)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError, UnicodeEncodeError) as err:
        with pytest.raises(type(err)):
            schema.to_array(values, type_)
    else:
        assert schema.to_array(values, type_).equals(expected)


def test_numpy_values_are_converted_by_pyarrow():
    import numpy as np

    rows = [{"clip_id": "a", "num_frames": np.int64(3), "fps": np.float32(2.5), "keyframes": np.array([1, 2])}]
    assert from_rows(rows, schema.CLIPS, "c").to_pylist()[0] | {} == {
        **{n: None for n in schema.CLIPS.names}, "clip_id": "a", "num_frames": 3, "fps": 2.5, "keyframes": [1, 2]}


@pytest.mark.parametrize("name", sorted(TABLES))
def test_empty_is_pyarrows_empty_table(name):
    built = empty(TABLES[name])
    assert built.equals(TABLES[name].empty_table()) and built.schema.equals(TABLES[name], check_metadata=True)


def test_writing_plain_rows_imports_no_pandas():
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from v2c_data import schema\n"
        "rows = [{'clip_id': 'self:1', 'keyframes': [1, 2], 'fps': 30.0, 'num_frames': 3}]\n"
        "schema.from_rows(rows, schema.CLIPS, 'c')\n"
        "schema.from_rows([{'clip_id': 'a', 'tracks': [{'track_id': 1, 'xyxy': [[0.0, 1.0, 2.0, 3.0]]}]}],"
        " schema.PREDICTIONS, 'p')\n"
        "schema.to_array(['a'], schema.CLIPS.field('clip_id').type)\n"
        "schema.empty(schema.PREDICTIONS)\n"
        "print('pandas' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "False"
