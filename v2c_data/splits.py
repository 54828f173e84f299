"""Split assignment and leakage checks, vectorised over the clips table.

- train: SSv2 train clips whose object and target are not novel.
- test: SSv2 validation clips whose object and target are not novel (the action test set).
- test_novel: SSv2 train or validation clips whose object or target is a novel category; never in train.
- self: labelled self-recorded clips. unlabelled: clips with no label yet (the SSv2 test list, new recordings).
- excluded: clips whose template is not mapped to a primitive (``excluded_reason`` says why).

>>> import pyarrow as pa
>>> t = pa.table({"source_split": ["train", "train", "validation", "test"],
...               "excluded_reason": [None, None, None, None], "object_set": ["standard", "novel", "other", "other"],
...               "primitive": ["put", "pick", "push", None]})
>>> assign_splits(t).to_pylist()
['train', 'test_novel', 'test', 'unlabelled']
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

from v2c_data.errors import V2CError
from v2c_data.objects import vocabulary


class LeakageError(V2CError):
    """A novel category or a clip id reached a split it must not be in."""


def assign_splits(clips: pa.Table) -> pa.Array:
    """The split of every row, from ``source_split``, ``excluded_reason``, ``primitive`` and ``object_set``."""
    source = clips["source_split"]
    rules = [  # the first rule that holds gives the split
        (pc.is_valid(clips["excluded_reason"]), "excluded"),
        (pc.is_null(clips["primitive"]), "unlabelled"),
        (pc.equal(source, "self"), "self"),
        (pc.equal(clips["object_set"], "novel"), "test_novel"),
        (pc.equal(source, "train"), "train"),
        (pc.equal(source, "validation"), "test"),
    ]
    split = pa.scalar("unlabelled")
    for condition, name in reversed(rules):
        split = pc.if_else(pc.fill_null(condition, False), name, split)
    return split.combine_chunks() if isinstance(split, pa.ChunkedArray) else split


def check_no_leakage(clips: pa.Table) -> None:
    """Raise :class:`LeakageError` if a novel object or target is in train, or a clip id appears twice."""
    novel = pa.array(vocabulary().names_in("novel"), pa.string())
    in_train = pc.equal(clips["split"], "train")
    for column in ("object", "target"):
        leaked = clips.filter(pc.and_(in_train, pc.is_in(clips[column], value_set=novel)))
        if leaked.num_rows:
            examples = ", ".join(f"{c} ({o})" for c, o in zip(leaked["clip_id"][:5].to_pylist(),
                                                              leaked[column][:5].to_pylist(), strict=True))
            raise LeakageError(f"{leaked.num_rows} train clips have a novel {column}: {examples}")
    if pc.count_distinct(clips["clip_id"]).as_py() == clips.num_rows:
        return
    counts = pc.value_counts(clips["clip_id"])
    duplicated = counts.filter(pc.greater(counts.field("counts"), 1))
    if len(duplicated):
        raise LeakageError(f"clip ids listed more than once: {duplicated.field('values')[:5].to_pylist()}")
