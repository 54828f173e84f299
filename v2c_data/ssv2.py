"""Something-Something V2 (SSv2): the official files -> ten-primitive clips with commands and splits.

SSv2 (Goyal et al., 2017; https://developer.qualcomm.com/software/ai-datasets/something-something) ships
174 template classes and four JSON files (UTF-8, CRLF line ends as published):

- ``something-something-v2-labels.json``: class name (plain ``something``) -> id string, e.g.
  ``{"Approaching something with your camera": "0", ...}``
- ``something-something-v2-train.json`` / ``-validation.json``: a list of entries like
  ``{"id":"74225","label":"spinning cube that quickly stops spinning",
  "template":"Spinning [something] that quickly stops spinning","placeholders":["cube"]}``
- ``something-something-v2-test.json``: ids only, ``[{"id":"1420"}, ...]``
- videos ``<id>.webm`` (VP9, 12 fps, 240 px high), not needed for the build.

The template's slots are bracketed (``[something]``, ``[Something]``, ``[part]``, ``[number of]`` ...);
stripping the brackets gives the class name. Which slot is the object, which the target and which
preposition joins them is data, per template, in ``annotations/ssv2_templates.csv``.

Every input entry lands in exactly one place: a split, ``excluded`` (template not mapped) or
``rejected.parquet`` (bad entry, with entry id, field and reason), and the build report says so.
"""

from __future__ import annotations

import contextlib
import csv
import gc
import hashlib
import re
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pa_json
from rapidfuzz import process

from v2c_data import schema
from v2c_data.commands import PREPOSITIONS, render_command
from v2c_data.errors import V2CError
from v2c_data.objects import clip_object_set, normalize
from v2c_data.splits import assign_splits, check_no_leakage
from v2c_data.workspace import Workspace, relative_or_absolute

ANNOTATIONS = Path(str(resources.files("v2c_data") / "annotations"))
PROFILES = {"strict": ANNOTATIONS / "ssv2_templates.csv", "broad": ANNOTATIONS / "ssv2_templates_broad.csv"}
TEMPLATE_COLUMNS = ("template_id", "class_name", "template", "primitive", "object_slot", "target_slot",
                    "preposition", "excluded_reason")  # fmt: skip
PAPER_FIGURES = {"train": 118_562, "test": 12_480}
"""Videos after mapping SSv2 to the ten primitives, as the method's paper reports them."""

_SLOT = re.compile(r"\[([^\]]*)\]")
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


class BuildError(V2CError):
    """The SSv2 files or the template mapping cannot be used as given."""


@dataclass(frozen=True)
class TemplateRule:
    """One row of the template mapping: how a template's slots become a command."""

    template_id: int
    class_name: str
    template: str
    num_slots: int
    primitive: str | None
    object_slot: int | None  # 1-based slot index
    target_slot: int | None
    preposition: str | None
    excluded_reason: str | None


def class_name_of(template: str) -> str:
    """``Putting [something] into [something]`` -> ``Putting something into something``."""
    return template.replace("[", "").replace("]", "")


def load_templates(path: str | Path) -> dict[str, TemplateRule]:
    """Read a template mapping CSV; return rules keyed by class name. Errors name the line and field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise BuildError(f"{path}: cannot read the template mapping ({err})") from err
    reader = csv.DictReader(text.splitlines())
    if tuple(reader.fieldnames or ()) != TEMPLATE_COLUMNS:
        raise BuildError(f"{path}: header must be {','.join(TEMPLATE_COLUMNS)}, found {reader.fieldnames}")
    rules: dict[str, TemplateRule] = {}
    for line, row in enumerate(reader, start=2):
        rule = _rule_from_row(row, f"{path}:{line}")
        if rule.class_name in rules:
            raise BuildError(f"{path}:{line}: template {rule.class_name!r} is listed twice")
        rules[rule.class_name] = rule
    return rules


def _rule_from_row(row: dict[str, str], where: str) -> TemplateRule:
    def slot(field: str) -> int | None:
        value = row[field].strip()
        if not value:
            return None
        if not value.isdigit() or not 1 <= int(value) <= num_slots:
            raise BuildError(f"{where}: {field} must be a slot number 1..{num_slots}, found {value!r}")
        return int(value)

    template = row["template"].strip()
    num_slots = len(_SLOT.findall(template))
    if not row["template_id"].strip().isdigit():
        raise BuildError(f"{where}: template_id must be an integer, found {row['template_id']!r}")
    if class_name_of(template) != row["class_name"].strip():
        raise BuildError(f"{where}: class_name {row['class_name']!r} is not the template without brackets")
    primitive = row["primitive"].strip() or None
    reason = row["excluded_reason"].strip() or None
    preposition = row["preposition"].strip() or None
    if primitive is not None and primitive not in schema.PRIMITIVES:
        raise BuildError(f"{where}: primitive {primitive!r} is not one of {', '.join(schema.PRIMITIVES)}")
    if (primitive is None) == (reason is None):
        raise BuildError(f"{where}: give exactly one of primitive and excluded_reason")
    if preposition is not None and preposition not in PREPOSITIONS:
        raise BuildError(f"{where}: preposition {preposition!r} is not one of {', '.join(PREPOSITIONS)}")
    object_slot, target_slot = slot("object_slot"), slot("target_slot")
    if primitive is not None and object_slot is None:
        raise BuildError(f"{where}: a mapped template needs an object_slot")
    if target_slot is not None and (primitive not in schema.TRANSFER_PRIMITIVES or preposition is None):
        raise BuildError(f"{where}: a target_slot needs a transfer primitive (move, put, pour) and a preposition")
    return TemplateRule(
        template_id=int(row["template_id"]), class_name=class_name_of(template), template=template,
        num_slots=num_slots, primitive=primitive, object_slot=object_slot, target_slot=target_slot,
        preposition=preposition if target_slot else None, excluded_reason=reason,
    )  # fmt: skip


def _load_json(path: Path) -> object:
    try:
        data = path.read_bytes()
    except OSError as err:
        raise BuildError(f"{path}: cannot read ({err})") from err
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError as err:
        raise BuildError(f"{path}: not valid JSON ({err})") from err


def _check_labels(labels: object, path: Path, rules: dict[str, TemplateRule]) -> None:
    if not isinstance(labels, dict):
        raise BuildError(f"{path}: expected an object of class name -> id, found {type(labels).__name__}")
    for name, label_id in labels.items():
        rule = rules.get(name)
        if rule is None:
            near = process.extractOne(name, rules.keys())
            raise BuildError(f"{path}: class {name!r} is not in the template mapping; did you mean {near[0]!r}?")
        if str(label_id) != str(rule.template_id):
            raise BuildError(f"{path}: class {name!r} has id {label_id!r}, the mapping says {rule.template_id}")


class _Rejection(Exception):
    def __init__(self, field: str, reason: str, detail: str):
        super().__init__(detail)
        self.field, self.reason, self.detail = field, reason, detail


ENTRY_SCHEMA = pa.schema([("id", pa.string()), ("label", pa.string()), ("template", pa.string()),
                          ("placeholders", pa.list_(pa.string()))])  # fmt: skip
"""An entry of the train / validation files, as columns."""
TEST_ENTRY_SCHEMA = pa.schema([("id", pa.string())])
"""An entry of the ids-only test list."""
ROW_SCHEMA = pa.schema([("video_id", pa.string()), ("source_split", pa.string()), ("template_key", pa.int32()),
                        ("label", pa.string()), ("placeholders", pa.list_(pa.string())), ("object_text", pa.string()),
                        ("target_text", pa.string()), ("derived_key", pa.int32())])  # fmt: skip
"""A row read, before the template and derived columns are expanded (see :meth:`_EntryReader.to_table`)."""
_DERIVED = ("primitive", "excluded_reason", "object", "target", "preposition", "command", "object_set")
_UNLABELLED = (None, None, None, None, None, None, "other")
_BAD = object()  # cache value of a placeholder that makes its entry a rejection


class _EntryReader:
    """Turns entries into clip rows or rejections.

    Each entry costs a few dict look-ups on the fast path: rules are cached per template string, checks
    and names per placeholder string, and the derived columns (command, object set ...) per (template,
    object, target). Anything unusual drops to :meth:`_read_checked`, which names what is wrong.
    A row is ``(video_id, source_split, template_key, label, placeholders, object_text, target_text,
    derived_key)``; the template and derived columns are expanded with ``take`` in :meth:`to_table`.
    """

    def __init__(self, rules: dict[str, TemplateRule], videos: Path | None, videos_prefix: str | None = None):
        self.rules = rules
        self.videos = videos
        self.videos_prefix = videos_prefix  # how clips.parquet names the videos folder (Workspace.stored_path)
        self.seen_ids: set[str] = set()
        self.rows: list[tuple] = []  # rows of the entry-by-entry path, moved into ``blocks`` per file
        self.blocks: list[pa.Table] = []  # rows as columns (ROW_SCHEMA), in input order
        self._unseen: list[pa.ChunkedArray] = []  # ids of blocks not yet in seen_ids (added when needed)
        self._templates: dict[str, tuple[int, TemplateRule]] = {}  # template string -> (key, rule)
        self._placeholders: dict[str, str | None] = {}  # text -> canonical name (None: names nothing), or _BAD
        self._derived: dict[tuple, int] = {(None, None, None): 0}
        self._derived_rows: list[tuple] = [_UNLABELLED]

    def read(self, entries: list, source_split: str, on_bad) -> None:
        """Read ``entries`` of one file; ``on_bad(index, entry, rejection)`` gets every bad one."""
        self._sync_seen()
        templates, placeholders_cache, derived, seen = self._templates, self._placeholders, self._derived, self.seen_ids
        append, control = self.rows.append, _CONTROL.search
        for index, entry in enumerate(entries):
            try:
                video_id = entry["id"]
                key, rule = templates[entry["template"]]
                placeholders, label = entry["placeholders"], entry["label"]
                names = [placeholders_cache[text] for text in placeholders]
                object_slot, target_slot = rule.object_slot, rule.target_slot
                fast = (
                    type(video_id) is str and video_id.isascii() and video_id.isdigit() and video_id not in seen
                    and type(placeholders) is list and len(placeholders) == rule.num_slots
                    and type(label) is str and not control(label) and _BAD not in names
                    and (object_slot is None or names[object_slot - 1] is not None)
                    and (target_slot is None or names[target_slot - 1] is not None)
                )  # fmt: skip
            except (KeyError, TypeError):
                fast = False
            if not fast:
                try:
                    self._read_checked(entry, source_split)
                except _Rejection as bad:
                    on_bad(index, entry, bad)
                continue
            object_name = names[object_slot - 1] if object_slot else None
            target_name = names[target_slot - 1] if target_slot else None
            derived_key = derived.get((key, object_name, target_name))
            if derived_key is None:
                derived_key = self._derive(key, rule, object_name, target_name)
            seen.add(video_id)
            append((video_id, source_split, key, label, placeholders,
                    placeholders[object_slot - 1] if object_slot else None,
                    placeholders[target_slot - 1] if target_slot else None, derived_key))  # fmt: skip

    def end_file(self, order: list[int] | None = None, fast: pa.Table | None = None) -> None:
        """Move the rows read entry by entry into a block; with ``fast`` rows (and the input positions of
        both in ``order`` / ``fast["_order"]``), merge them back into input order."""
        columns = list(zip(*self.rows, strict=True)) if self.rows else [()] * len(ROW_SCHEMA)
        block = pa.table([pa.array(c, f.type) for c, f in zip(columns, ROW_SCHEMA, strict=True)], schema=ROW_SCHEMA)
        self.rows = []
        if fast is not None:
            block = block.append_column("_order", pa.array(order or [], pa.int64()))
            block = pa.concat_tables([fast, block]).sort_by("_order").drop_columns(["_order"])
        self.blocks.append(block)

    def read_columns(self, table: pa.Table, source_split: str, entry_at, on_bad) -> None:
        """Read the entries of one file given as columns (``ENTRY_SCHEMA``): every check of :meth:`read`'s
        fast path, vectorised; entries that fail one go through :meth:`_read_checked` (``entry_at(i)`` gives
        entry ``i`` as parsed JSON), so rows, rejections and their order are those of :meth:`read`."""
        n = table.num_rows
        ids, templates, labels = (table[c].combine_chunks() for c in ("id", "template", "label"))
        lists = table["placeholders"].combine_chunks()
        ok = pc.fill_null(pc.match_substring_regex(ids, "^[0-9]+$"), False).to_numpy(zero_copy_only=False)
        id_codes = pc.fill_null(ids.dictionary_encode().indices, -1).to_numpy(zero_copy_only=False)
        first = np.zeros(n, bool)
        first[np.unique(id_codes, return_index=True)[1]] = True
        ok &= first  # a repeated id: the entry-by-entry path says which one is the duplicate
        seen = [block["video_id"].combine_chunks() for block in self.blocks]
        if seen:
            ok &= ~pc.fill_null(pc.is_in(ids, value_set=pa.concat_arrays(seen)), False).to_numpy(zero_copy_only=False)
        ok &= ~pc.fill_null(pc.match_substring_regex(labels, _CONTROL.pattern), True).to_numpy(zero_copy_only=False)
        # templates: rule columns per unique template string
        encoded = templates.dictionary_encode()
        rules = []
        for text in encoded.dictionary.to_pylist():
            try:
                key, rule = self._template(text)
                rules.append((key, rule.num_slots, rule.object_slot or 0, rule.target_slot or 0))
            except _Rejection:
                rules.append((-1, -1, 0, 0))
        rules_np = np.array(rules + [(-1, -1, 0, 0)], dtype=np.int64).reshape(-1, 4)
        t_codes = pc.fill_null(encoded.indices, len(rules)).to_numpy(zero_copy_only=False)
        key, num_slots, object_slot, target_slot = rules_np[t_codes].T
        ok &= key >= 0
        # placeholders: checks and names per unique string
        lengths = pc.fill_null(pc.list_value_length(lists), -1).to_numpy(zero_copy_only=False)
        ok &= lengths == num_slots
        values = lists.flatten()
        texts = values.dictionary_encode()
        cache, names, bad = self._placeholders, [], []
        for text in texts.dictionary.to_pylist():
            if text not in cache:
                self._placeholder(text)
            bad.append(cache[text] is _BAD)
            names.append(None if bad[-1] else cache[text])
        p_codes = pc.fill_null(texts.indices, len(names)).to_numpy(zero_copy_only=False)
        p_bad = np.array(bad + [True], bool)[p_codes]
        starts = np.concatenate([[0], np.cumsum(np.maximum(lengths, 0))])[:-1]
        row_of_value = np.repeat(np.arange(n), np.maximum(lengths, 0))
        ok &= ~np.bincount(row_of_value, weights=p_bad, minlength=n).astype(bool)
        named = np.array([name is not None for name in names] + [False], bool)
        slots = {}
        for role, slot in (("object", object_slot), ("target", target_slot)):
            at = np.where(ok & (slot > 0), starts + slot - 1, -1)
            code = np.where(at >= 0, p_codes[np.maximum(at, 0)] if len(p_codes) else -1, len(names))
            ok &= (slot == 0) | named[code]
            slots[role] = (at, code)
        # derived columns per unique (template, object, target), as in read()
        combos = (key * (len(names) + 1) + slots["object"][1]) * (len(names) + 1) + slots["target"][1]
        unique, inverse = np.unique(np.where(ok, combos, -1), return_inverse=True)
        derived = np.zeros(len(unique), np.int64)
        rule_of_key = {k: r for k, r in self._templates.values()}
        for u, combo in enumerate(unique.tolist()):
            if combo < 0:
                continue
            rest, t = divmod(combo, len(names) + 1)
            k, o = divmod(rest, len(names) + 1)
            object_name = names[o] if o < len(names) else None
            target_name = names[t] if t < len(names) else None
            found = self._derived.get((k, object_name, target_name))
            derived[u] = found if found is not None else self._derive(k, rule_of_key[k], object_name, target_name)
        keep = np.flatnonzero(ok)
        taken = {role: pc.take(values, pa.array(at[keep], mask=at[keep] < 0)) for role, (at, _) in slots.items()}
        fast = pa.table([ids.take(keep), pa.array([source_split], pa.string()).take(np.zeros(len(keep), np.int64)),
                         pa.array(key[keep], pa.int32()), labels.take(keep), lists.take(keep), taken["object"],
                         taken["target"], pa.array(derived[inverse[keep]], pa.int32())], schema=ROW_SCHEMA)  # fmt: skip
        slow = np.flatnonzero(~ok).tolist()
        self._unseen.append(fast["video_id"])
        if slow:  # the entry-by-entry checks need every id accepted so far
            self._sync_seen()
        order = []
        for index in slow:
            entry = entry_at(index)
            before = len(self.rows)
            try:
                self._read_checked(entry, source_split)
            except _Rejection as bad_entry:
                on_bad(index, entry, bad_entry)
            if len(self.rows) > before:
                order.append(index)
        self.end_file(order, fast.append_column("_order", pa.array(keep, pa.int64())))

    def read_unlabelled_columns(self, table: pa.Table, entry_at, on_bad) -> None:
        """:meth:`read_unlabelled` over the ids-only test list given as columns (``TEST_ENTRY_SCHEMA``)."""
        ids = table["id"].combine_chunks()
        ok = pc.fill_null(pc.match_substring_regex(ids, "^[0-9]+$"), False).to_numpy(zero_copy_only=False)
        codes = pc.fill_null(ids.dictionary_encode().indices, -1).to_numpy(zero_copy_only=False)
        first = np.zeros(len(ids), bool)
        first[np.unique(codes, return_index=True)[1]] = True
        ok &= first
        seen = [block["video_id"].combine_chunks() for block in self.blocks]
        if seen:
            ok &= ~pc.fill_null(pc.is_in(ids, value_set=pa.concat_arrays(seen)), False).to_numpy(zero_copy_only=False)
        keep = np.flatnonzero(ok)
        n = len(keep)
        fast = pa.table([ids.take(keep), pa.array(["test"], pa.string()).take(np.zeros(n, np.int64)),
                         pa.nulls(n, pa.int32()), pa.nulls(n, pa.string()), pa.nulls(n, pa.list_(pa.string())),
                         pa.nulls(n, pa.string()), pa.nulls(n, pa.string()), pa.array(np.zeros(n, np.int32))],
                        schema=ROW_SCHEMA)  # fmt: skip
        self._unseen.append(fast["video_id"])
        order = np.flatnonzero(~ok).tolist()
        if order:
            self._sync_seen()
            accepted = []
            for index in order:
                before = len(self.rows)
                self.read_unlabelled([entry_at(index)], lambda _, entry, bad, index=index: on_bad(index, entry, bad))
                if len(self.rows) > before:
                    accepted.append(index)
            order = accepted
        self.end_file(order, fast.append_column("_order", pa.array(keep, pa.int64())))

    def _sync_seen(self) -> None:
        """Add the ids of column-read blocks to ``seen_ids`` (kept as columns until a check needs them)."""
        for ids in self._unseen:
            self.seen_ids.update(ids.to_pylist())
        self._unseen.clear()

    def read_unlabelled(self, entries: list, on_bad) -> None:
        """Read the ids-only test list."""
        self._sync_seen()
        for index, entry in enumerate(entries):
            try:
                video_id = self._checked_id(entry)
            except _Rejection as bad:
                on_bad(index, entry, bad)
                continue
            self.seen_ids.add(video_id)
            self.rows.append((video_id, "test", None, None, None, None, None, 0))

    def _derive(self, key: int, rule: TemplateRule, object_name: str | None, target_name: str | None) -> int:
        if rule.primitive is None:
            values = (None, rule.excluded_reason, None, None, None, None, "other")
        else:
            values = (rule.primitive, None, object_name, target_name, rule.preposition if target_name else None,
                      render_command(rule.primitive, object_name, rule.preposition, target_name),
                      clip_object_set(object_name, target_name))  # fmt: skip
        self._derived[(key, object_name, target_name)] = len(self._derived_rows)
        self._derived_rows.append(values)
        return len(self._derived_rows) - 1

    def _template(self, template: str) -> tuple[int, TemplateRule]:
        if template not in self._templates:
            rule = self.rules.get(class_name_of(template))
            if rule is None:
                near = process.extractOne(class_name_of(template), self.rules.keys())
                detail = f"{template!r} is not an SSv2 template; the nearest is {near[0]!r}"
                raise _Rejection("template", "unknown_template", detail)
            self._templates[template] = (len(self._templates), rule)
        return self._templates[template]

    def _placeholder(self, text: str) -> tuple[str | None, str | None]:
        """(problem, canonical name) of one placeholder; names are cached per unique string."""
        if _CONTROL.search(text):
            problem, name = "control_characters", None
        elif not text.strip() or text.strip().lower() == "something":
            problem, name = "empty_placeholder", None
        else:
            problem, name = None, normalize(text).name
        self._placeholders[text] = _BAD if problem else name
        return problem, name

    def _checked_id(self, entry: object) -> str:
        if not isinstance(entry, dict):
            raise _Rejection("entry", "wrong_type", f"expected an object, found {type(entry).__name__}")
        if "id" not in entry:
            raise _Rejection("id", "missing_field", "entry has no 'id'")
        raw = entry["id"]
        text = str(raw).strip()
        if isinstance(raw, bool) or not isinstance(raw, str | int) or not (text.isascii() and text.isdigit()):
            raise _Rejection("id", "wrong_type", f"id must be a string of digits, found {raw!r}")
        video_id = text
        if video_id in self.seen_ids:
            raise _Rejection("id", "duplicate_id", f"id {video_id} appears more than once")
        return video_id

    def _read_checked(self, entry: object, source_split: str) -> None:
        """The slow path: check every field, fill the caches, append the row or raise :class:`_Rejection`."""
        video_id = self._checked_id(entry)
        for field in ("template", "placeholders", "label"):
            if field not in entry:
                raise _Rejection(field, "missing_field", f"entry has no {field!r}")
        template, placeholders, label = entry["template"], entry["placeholders"], entry["label"]
        if not isinstance(template, str):
            raise _Rejection("template", "wrong_type", f"template must be a string, found {template!r}")
        if not isinstance(label, str):
            raise _Rejection("label", "wrong_type", f"label must be a string, found {label!r}")
        if not isinstance(placeholders, list) or not all(isinstance(p, str) for p in placeholders):
            found = f"found {placeholders!r}"
            raise _Rejection("placeholders", "wrong_type", f"placeholders must be a list of strings, {found}")
        key, rule = self._template(template)
        if len(placeholders) != rule.num_slots:
            detail = f"{len(placeholders)} placeholders for {rule.num_slots} slots of {template!r}"
            raise _Rejection("placeholders", "placeholder_count", detail)
        names = []
        for i, text in enumerate(placeholders):
            problem, name = self._placeholder(text)
            if problem is None and name is None and i + 1 in (rule.object_slot, rule.target_slot):
                problem = "empty_placeholder"
            if problem is not None:
                what = "control character in" if problem == "control_characters" else "no object named by"
                raise _Rejection(f"placeholders[{i}]", problem, f"{what} placeholder {text!r}")
            names.append(name)
        if _CONTROL.search(label):
            raise _Rejection("label", "control_characters", f"control character in {label!r}")
        object_name = names[rule.object_slot - 1] if rule.object_slot else None
        target_name = names[rule.target_slot - 1] if rule.target_slot else None
        derived_key = self._derived.get((key, object_name, target_name))
        if derived_key is None:
            derived_key = self._derive(key, rule, object_name, target_name)
        self.seen_ids.add(video_id)
        self.rows.append((video_id, source_split, key, label, placeholders,
                          placeholders[rule.object_slot - 1] if rule.object_slot else None,
                          placeholders[rule.target_slot - 1] if rule.target_slot else None, derived_key))  # fmt: skip

    def to_table(self) -> pa.Table:
        """The clips table (``schema.CLIPS``) of every row read."""
        if self.rows:
            self.end_file()
        rows = pa.concat_tables(self.blocks) if self.blocks else ROW_SCHEMA.empty_table()
        n = rows.num_rows
        by_key = sorted(self._templates.items(), key=lambda item: item[1][0])
        templates = pa.table({"template_id": pa.array([rule.template_id for _, (_, rule) in by_key], pa.int32()),
                              "template": pa.array([text for text, _ in by_key], pa.string())})  # fmt: skip
        templates = templates.take(rows["template_key"])
        derived_columns = zip(*self._derived_rows, strict=True)
        derived = pa.table(
            {name: pa.array(values, pa.string()) for name, values in zip(_DERIVED, derived_columns, strict=True)}
        ).take(rows["derived_key"])
        ids = rows["video_id"]
        arrays = {
            "clip_id": pc.binary_join_element_wise("ssv2:", ids, ""),
            "source": pa.array(["ssv2"] * n, pa.string()),
            "source_split": rows["source_split"],
            "template_id": templates["template_id"], "template": templates["template"],
            "label": rows["label"], "placeholders": rows["placeholders"],
            "object_text": rows["object_text"], "target_text": rows["target_text"],
            **{name: derived[name] for name in _DERIVED},
        }  # fmt: skip
        if self.videos is not None:
            names = pc.binary_join_element_wise(ids, ".webm", "")
            arrays["video_path"] = pc.binary_join_element_wise(self.videos_prefix + "/", names, "")
            present = pc.is_in(names, value_set=pa.array(sorted(p.name for p in self.videos.iterdir()), pa.string()))
            arrays["video_status"] = pc.if_else(present, "ok", "missing")
        table = pa.table({f.name: arrays.get(f.name, pa.nulls(n, f.type)) for f in schema.CLIPS})
        return schema.validate(table, schema.CLIPS, "ssv2 clips")


@contextlib.contextmanager
def _gc_paused():
    """Pause the cyclic garbage collector: parsed JSON makes no cycles, and collecting while millions of
    small objects are alive costs a third of the build."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _load_columns(path: Path, entry_schema: pa.Schema = ENTRY_SCHEMA) -> tuple[pa.Table, bytes] | None:
    """A file laid out as published (``[``, one entry per line, ``]``) read as columns (``entry_schema``) by
    Arrow's JSON reader, with its entries as JSON lines; None when the file is laid out or typed otherwise
    (the caller then parses it entry by entry)."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise BuildError(f"{path}: cannot read ({err})") from err
    start, end = data.find(b"["), data.rfind(b"]")
    if start < 0 or end <= start or data[:start].strip(b" \t\r\n\xef\xbb\xbf") or data[end + 1 :].strip():
        return None
    lines = data[start + 1 : end].strip().replace(b"},\r\n{", b"}\n{")
    if b"},\n{" in lines:
        lines = lines.replace(b"},\n{", b"}\n{")
    # Arrow's reader is only given lines that are each one object ({...}): other top-level values crash it.
    if lines[:1] != b"{" or lines[-1:] != b"}" or lines.count(b"\n") != lines.count(b"}\n{"):
        return None
    try:
        table = pa_json.read_json(
            pa.py_buffer(lines),
            read_options=pa_json.ReadOptions(block_size=1 << 26),
            parse_options=pa_json.ParseOptions(explicit_schema=entry_schema, unexpected_field_behavior="error"),
        )
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return None
    return (table, lines) if table.num_rows == lines.count(b"\n") + 1 else None


def _line_reader(text: bytes):
    """``entry_at(i)``: entry ``i`` of JSON lines ``text``, parsed (the lines are split on first use)."""
    lines: list[bytes] = []

    def entry_at(index: int) -> object:
        if not lines:
            lines.extend(text.split(b"\n"))
        return orjson.loads(lines[index])

    return entry_at


def _read_inputs(
    reader: _EntryReader, train: Path, validation: Path, test: Path | None, strict_entries: bool
) -> tuple[pa.Table, list[dict]]:
    """Read the train, validation and (optional) test files into a clips table and a list of rejections."""
    rejections: list[dict] = []
    inputs = [(train, "train"), (validation, "validation")] + ([(test, "test")] if test else [])
    for path, source_split in inputs:
        columns = _load_columns(path, TEST_ENTRY_SCHEMA if source_split == "test" else ENTRY_SCHEMA)
        entries = _load_json(path) if columns is None else None
        if columns is None and not isinstance(entries, list):
            raise BuildError(f"{path}: expected a list of entries, found {type(entries).__name__}")

        def on_bad(index: int, entry: object, bad: _Rejection, path: Path = path) -> None:
            entry_id = str(entry.get("id")) if isinstance(entry, dict) and "id" in entry else None
            if strict_entries:
                raise BuildError(f"{path}: entry {index} (id {entry_id}): field {bad.field}: {bad.detail}")
            rejections.append({"source": "ssv2", "source_file": str(path), "entry_index": index,
                               "entry_id": entry_id, "field": bad.field, "reason": bad.reason,
                               "detail": bad.detail})  # fmt: skip

        if columns is not None:
            table, text = columns
            entry_at = _line_reader(text)
            if source_split == "test":
                reader.read_unlabelled_columns(table, entry_at, on_bad)
            else:
                reader.read_columns(table, source_split, entry_at, on_bad)
        elif source_split == "test":
            reader.read_unlabelled(entries, on_bad)
            reader.end_file()
        else:
            reader.read(entries, source_split, on_bad)
            reader.end_file()
    return reader.to_table(), rejections


def build_ssv2(
    *,
    labels: str | Path,
    train: str | Path,
    validation: str | Path,
    workspace: str | Path,
    test: str | Path | None = None,
    videos: str | Path | None = None,
    templates: str | Path | None = None,
    profile: str = "strict",
    strict_entries: bool = False,
) -> dict:
    """Build the SSv2 clips of ``workspace`` from the official files; return the build report.

    Writes ``clips.parquet`` (SSv2 rows replaced, self-recorded rows kept), ``rejected.parquet`` (SSv2
    rejections replaced) and ``reports/build.json``. With ``strict_entries`` the first bad entry raises
    :class:`BuildError` naming file, entry index, id and field instead of being rejected.
    """
    if templates is None and profile not in PROFILES:
        raise BuildError(f"unknown mapping profile {profile!r}; choose one of {', '.join(PROFILES)}")
    templates_path = Path(templates) if templates is not None else PROFILES[profile]
    rules = load_templates(templates_path)
    _check_labels(_load_json(Path(labels)), Path(labels), rules)
    prefix = relative_or_absolute(videos, Path(workspace)) if videos is not None else None
    reader = _EntryReader(rules, Path(videos) if videos is not None else None, prefix)
    with _gc_paused():
        clips, rejections = _read_inputs(reader, Path(train), Path(validation), test and Path(test), strict_entries)
        del reader
    clips = clips.set_column(clips.schema.get_field_index("split"), "split", assign_splits(clips))
    check_no_leakage(clips)
    report = _report(clips, rejections, num_inputs=clips.num_rows + len(rejections),
                     profile=profile if templates is None else str(templates_path))  # fmt: skip
    ws = Workspace.create(workspace)
    with ws.lock("ssv2 build"):
        ws.replace_clips(clips, drop_source="ssv2")
        ws.replace_rejected("ssv2", schema.from_rows(rejections, schema.REJECTED, "ssv2 rejections"))
        ws.update_meta(mapping={"profile": report["mapping"]["profile"], "templates": str(templates_path),
                                "sha256": hashlib.sha256(templates_path.read_bytes()).hexdigest()})  # fmt: skip
        ws.write_report("build", report)
    return report


def _counts(table: pa.Table, *keys: str) -> dict:
    """``{value: n}`` (or ``{(v1, v2): n}``) of the non-null ``keys`` of ``table``, sorted."""
    grouped = table.select(list(keys)).drop_null().group_by(list(keys)).aggregate([([], "count_all")])
    columns = [grouped[k].to_pylist() for k in keys]
    values = zip(*columns, strict=True) if len(keys) > 1 else columns[0]
    return dict(sorted(zip(values, grouped["count_all"].to_pylist(), strict=True)))


def _report(clips: pa.Table, rejections: list[dict], num_inputs: int, profile: str) -> dict:
    per_primitive: dict[str, dict[str, int]] = {p: {} for p in schema.PRIMITIVES}
    for (primitive, split), n in _counts(clips, "primitive", "split").items():
        per_primitive[primitive][split] = n
    report = {
        "input_entries": num_inputs,
        "splits": {split: n for split, n in _counts(clips, "split").items() if split != "excluded"},
        "excluded": _counts(clips, "excluded_reason"),
        "rejected": dict(sorted(Counter(r["reason"] for r in rejections).items())),
        "per_primitive": per_primitive,
        "object_sets": _counts(clips.filter(pc.is_valid(clips["primitive"])), "object_set"),
        "videos": {"checked": clips["video_status"].null_count != clips.num_rows,
                   "missing": _counts(clips, "video_status").get("missing", 0)},  # fmt: skip
        "paper": PAPER_FIGURES,
        "mapping": {"profile": profile},
    }
    accounted = sum(report["splits"].values()) + sum(report["excluded"].values()) + sum(report["rejected"].values())
    if accounted != num_inputs:
        raise BuildError(f"internal accounting error: {accounted} entries placed, {num_inputs} read")
    return report


def print_report(report: dict) -> None:
    """Print a build report as tables: where every entry went, per-primitive counts beside the paper's."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    places = Table(title=f"SSv2 build: {report['input_entries']:,} input entries")
    places.add_column("place")
    places.add_column("entries", justify="right")
    for split, n in report["splits"].items():
        places.add_row(f"split {split}", f"{n:,}")
    for reason, n in report["excluded"].items():
        places.add_row(f"excluded: {reason}", f"{n:,}")
    for reason, n in report["rejected"].items():
        places.add_row(f"rejected: {reason}", f"{n:,}")
    console.print(places)
    prims = Table(title=f"Per primitive ({report['mapping']['profile']} mapping)")
    columns = ("train", "test", "test_novel")
    for column in ("primitive", *columns):
        prims.add_column(column, justify="right")
    for primitive, counts in report["per_primitive"].items():
        prims.add_row(primitive, *(f"{counts.get(s, 0):,}" for s in columns))
    prims.add_row("all", *(f"{report['splits'].get(s, 0):,}" for s in columns))
    prims.add_row("paper", f"{PAPER_FIGURES['train']:,}", f"{PAPER_FIGURES['test']:,}", "")
    console.print(prims)
    if report["videos"]["checked"]:
        console.print(f"videos missing: {report['videos']['missing']:,}")
