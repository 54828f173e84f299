import pytest

from v2c_data import schema
from v2c_data.splits import LeakageError, assign_splits, check_no_leakage


def clips(*rows):
    return schema.from_rows([dict(r) for r in rows], schema.CLIPS, "test clips")


@pytest.mark.parametrize(
    ("row", "split"),
    [
        pytest.param({"source_split": "train", "primitive": "put", "object_set": "standard"}, "train", id="train"),
        pytest.param({"source_split": "train", "primitive": "put", "object_set": "novel"}, "test_novel", id="novel"),
        pytest.param({"source_split": "validation", "primitive": "put", "object_set": "other"}, "test", id="test"),
        pytest.param({"source_split": "validation", "primitive": "pick", "object_set": "novel"}, "test_novel",
                     id="validation-novel"),
        pytest.param({"source_split": "test", "object_set": "other"}, "unlabelled", id="test-list"),
        pytest.param({"source_split": "self", "primitive": "pick", "object_set": "novel"}, "self", id="self"),
        pytest.param({"source_split": "self", "object_set": "other"}, "unlabelled", id="new-recording"),
        pytest.param({"source_split": "train", "excluded_reason": "showing", "object_set": "other"}, "excluded",
                     id="excluded"),
    ],
)  # fmt: skip
def test_assign_splits(row, split):
    assert assign_splits(clips({"clip_id": "ssv2:1", "source": "ssv2", **row})).to_pylist() == [split]


def test_novel_object_in_train_fails_the_build():
    table = clips({"clip_id": "ssv2:1", "split": "train", "object": "cup", "target": "lemon"})
    with pytest.raises(LeakageError, match=r"1 train clips have a novel target: ssv2:1 \(lemon\)"):
        check_no_leakage(table)


def test_duplicate_clip_ids_fail():
    with pytest.raises(LeakageError, match="more than once"):
        check_no_leakage(clips({"clip_id": "ssv2:1", "split": "test"}, {"clip_id": "ssv2:1", "split": "train"}))


def test_clean_table_passes():
    check_no_leakage(clips({"clip_id": "ssv2:1", "split": "train", "object": "cup"},
                           {"clip_id": "ssv2:2", "split": "test_novel", "object": "lemon"}))  # fmt: skip
