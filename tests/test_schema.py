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
