"""Reading what is evaluated: predictions (runs, test-action output, files) and ground truth (exports, files)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from v2c_data.evaluation import EvaluationError
from v2c_data.evaluation.text import sanitize
from v2c_data.export_format import load_export
from v2c_data.pipeline.runs import load_run_file, run_of_file
from v2c_data.schema import EXPORT_SPLITS, PRIMITIVES

# ---- reading predictions and ground truth -------------------------------------------------------------
GROUND_TRUTH_SPLITS: tuple[str, ...] = ("test", "test_novel", "self")
"""Export splits evaluated by default: every split but train."""

BY_CHOICES: tuple[str, ...] = ("object_set", "split", "none")
"""How clips are grouped into sets besides ``overall``: the paper's standard / novel, the split, or not."""


def read_table(path: str | os.PathLike, columns: Sequence[str] | None = None) -> pd.DataFrame:
    """Read a Parquet, JSONL (one object per line) or CSV file into a DataFrame, by its suffix.

    Args:
        path: the file.
        columns: columns to read where present (others are skipped); all when None.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise EvaluationError(f"{path}: no such file")
    try:
        if suffix == ".parquet":
            names = pq.read_schema(path).names
            keep = None if columns is None else [c for c in columns if c in names]
            return pq.read_table(path, columns=keep).to_pandas()
        if suffix in (".jsonl", ".ndjson"):
            return _read_jsonl(path)
        if suffix == ".csv":
            return pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    except (OSError, ValueError) as err:
        raise EvaluationError(f"{path}: cannot read it as {suffix[1:]}: {err}") from err
    raise EvaluationError(f"{path}: unknown format {suffix!r}; expected .parquet, .jsonl or .csv")


def _read_jsonl(path: Path) -> pd.DataFrame:
    import orjson

    rows = []
    with path.open("rb") as fh:
        for number, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                row = orjson.loads(line)
            except orjson.JSONDecodeError as err:
                raise EvaluationError(f"{path}:{number}: not a JSON object ({err})") from err
            if not isinstance(row, dict):
                raise EvaluationError(f"{path}:{number}: expected a JSON object, found {type(row).__name__}")
            rows.append(row)
    return pd.DataFrame(rows)


def _check_ids(frame: pd.DataFrame, where: str) -> pd.DataFrame:
    if "clip_id" not in frame.columns:
        raise EvaluationError(f"{where}: missing column 'clip_id' (found {list(frame.columns)})")
    frame = frame[frame["clip_id"].notna()].copy() if frame["clip_id"].isna().any() else frame
    frame["clip_id"] = frame["clip_id"].astype(str)
    duplicated = frame["clip_id"][frame["clip_id"].duplicated()].unique().tolist()
    if duplicated:
        raise EvaluationError(f"{where}: {len(duplicated)} clip ids appear more than once: {duplicated[:5]}")
    return frame.reset_index(drop=True)


def load_ground_truth(path: str | os.PathLike, splits: Sequence[str] | None = None) -> pd.DataFrame:
    """Ground truth as ``clip_id, command[, action, object_set, split]`` rows.

    Args:
        path: an export folder (``WS/exports/NAME/``, reading ``{split}.parquet``) or one
            Parquet/JSONL/CSV file with ``clip_id`` and ``command``.
        splits: export splits to read (default :data:`GROUND_TRUTH_SPLITS`); for a file, rows whose
            ``split`` column is in ``splits`` (all rows when None).
    """

    path = Path(path)
    wanted = ["clip_id", "command", "action", "object_set", "split"]
    if path.is_dir():
        names = tuple(splits) if splits else GROUND_TRUTH_SPLITS
        frames = []
        for split in names:
            if split not in EXPORT_SPLITS:
                raise EvaluationError(f"split {split!r} is not an export split ({', '.join(EXPORT_SPLITS)})")
            table = load_export(path, split)
            frames.append(table.select([c for c in wanted if c in table.column_names]).to_pandas().assign(split=split))
        frame = pd.concat(frames, ignore_index=True)
    else:
        frame = read_table(path, wanted)
        if splits and "split" in frame.columns:
            frame = frame[frame["split"].isin(list(splits))]
    frame = _check_ids(frame, str(path))
    if "command" not in frame.columns:
        raise EvaluationError(f"{path}: missing column 'command' (found {list(frame.columns)})")
    empty = frame["clip_id"][frame["command"].map(sanitize) == ""].tolist()
    if empty:
        raise EvaluationError(f"{path}: {len(empty)} clips have no ground-truth command: {empty[:5]}")
    if "action" in frame.columns:
        _check_actions(frame["action"], frame["clip_id"], f"{path}: field 'action'")
    return frame[[c for c in wanted if c in frame.columns]]


def _check_actions(actions: pd.Series, clip_ids: pd.Series, where: str) -> None:
    bad = actions.notna() & ~actions.isin(PRIMITIVES)
    if bad.any():
        first = int(np.flatnonzero(bad.to_numpy())[0])
        raise EvaluationError(
            f"{where}: clip {clip_ids.iloc[first]}: {actions.iloc[first]!r} is not one of the ten primitives "
            f"({', '.join(PRIMITIVES)}); {int(bad.sum())} such rows"
        )


def _topk_names(value: object, where: str) -> list[str]:
    """Action names, best first, from a topk cell: list of {action, score}, list of names, or JSON text."""
    import orjson

    if value is None or (isinstance(value, float) and math.isnan(value)):
        return []
    if isinstance(value, str):
        if not value.strip():
            return []
        try:
            value = orjson.loads(value)
        except orjson.JSONDecodeError as err:
            raise EvaluationError(f"{where}: not a JSON list ({err})") from err
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, list):
        raise EvaluationError(f"{where}: expected a list of {{action, score}} or of names, found {value!r}")
    names = [item.get("action") if isinstance(item, dict) else item for item in value]
    if bad := [n for n in names if n not in PRIMITIVES]:
        raise EvaluationError(f"{where}: {bad[0]!r} is not one of the ten primitives ({', '.join(PRIMITIVES)})")
    return names


def load_predictions(path: str | os.PathLike) -> pd.DataFrame:
    """Predictions as ``clip_id[, command][, topk]`` rows (``topk``: action names, best first).

    Reads a workspace run (``WS/predictions/RUN.parquet``), ``v2c test-action`` output (no command: action
    metrics only) or any Parquet/JSONL/CSV with ``clip_id`` and ``command`` and/or ``action_topk``/``action``.
    A row whose ``action_source`` is ``label`` or ``label_prior`` (the pipeline copied the clip's label primitive;
    the prior only scored it) has ``topk`` None: it is not a model's prediction and must not count as one.
    """
    path = Path(path)
    wanted = ["clip_id", "command", "action", "action_topk", "action_source"]
    if run_of_file(path) is not None:  # a workspace run: read (and checked) by its owner
        table, info = load_run_file(path)
        if info is not None and info.in_progress:
            raise EvaluationError(f"{path}: run {info.name!r} is in progress or interrupted ({table.num_rows} clips "
                                  f"so far, {info.num_parts} parts); let `v2c predict` finish it")  # fmt: skip
        frame = _check_ids(table.select(wanted).to_pandas(), str(path))
    else:
        frame = _check_ids(read_table(path, wanted), str(path))
    if "command" not in frame.columns and "action_topk" not in frame.columns and "action" not in frame.columns:
        raise EvaluationError(f"{path}: needs a 'command' or 'action_topk' column (found {list(frame.columns)})")
    out = frame[["clip_id"]].copy()
    if "command" in frame.columns:
        out["command"] = frame["command"]
    if "action_topk" in frame.columns:
        out["topk"] = [_topk_names(v, f"{path}: clip {c}: field 'action_topk'")
                       for c, v in zip(frame["clip_id"], frame["action_topk"], strict=True)]  # fmt: skip
        if "action" in frame.columns:  # a row may have a top-1 action but no list
            top1 = frame["action"].tolist()
            out["topk"] = [t or ([a] if isinstance(a, str) else []) for t, a in zip(out["topk"], top1, strict=True)]
    elif "action" in frame.columns:
        out["topk"] = [[a] if isinstance(a, str) and a else [] for a in frame["action"]]
    if "topk" in out.columns:
        _check_actions(out["topk"].map(lambda t: t[0] if t else None), out["clip_id"], f"{path}: field 'action'")
        if "action_source" in frame.columns:
            from_label = frame["action_source"].isin(["label", "label_prior"]).to_numpy()  # the label's action
            out["topk"] = [None if label else t for t, label in zip(out["topk"], from_label, strict=True)]
    return out
