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

import csv
import hashlib
import re
from collections import Counter
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import orjson
import pyarrow as pa
import pyarrow.compute as pc
from rapidfuzz import process

from v2c_data import schema
from v2c_data.commands import PREPOSITIONS, render_command
from v2c_data.errors import V2CError
from v2c_data.objects import clip_object_set, normalize
from v2c_data.splits import assign_splits, check_no_leakage
from v2c_data.workspace import Workspace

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


class _EntryReader:
    """Turns entries into clip rows or rejections; caches per unique template and placeholder."""

    def __init__(self, rules: dict[str, TemplateRule], videos: Path | None):
        self.rules = rules
        self.videos = videos
        self.video_names = {p.name for p in videos.iterdir()} if videos else set()
        self.seen_ids: set[str] = set()
        self.names: dict[str, tuple[str | None, str]] = {}

    def _name(self, text: str) -> str | None:
        if text not in self.names:
            result = normalize(text)
            self.names[text] = (result.name, result.set)
        return self.names[text][0]

    def _id(self, entry: object) -> str:
        if not isinstance(entry, dict):
            raise _Rejection("entry", "wrong_type", f"expected an object, found {type(entry).__name__}")
        if "id" not in entry:
            raise _Rejection("id", "missing_field", "entry has no 'id'")
        raw = entry["id"]
        if isinstance(raw, bool) or not isinstance(raw, str | int) or not str(raw).strip().isdigit():
            raise _Rejection("id", "wrong_type", f"id must be a string of digits, found {raw!r}")
        clip_id = str(raw).strip()
        if clip_id in self.seen_ids:
            raise _Rejection("id", "duplicate_id", f"id {clip_id} appears more than once")
        return clip_id

    def _video(self, video_id: str) -> tuple[str | None, str | None]:
        if self.videos is None:
            return None, None
        name = f"{video_id}.webm"
        return str(self.videos / name), "ok" if name in self.video_names else "missing"

    def read_unlabelled(self, entry: object) -> dict:
        video_id = self._id(entry)
        self.seen_ids.add(video_id)
        video_path, status = self._video(video_id)
        return {"clip_id": f"ssv2:{video_id}", "source": "ssv2", "source_split": "test",
                "video_path": video_path, "video_status": status, "object_set": "other"}  # fmt: skip

    def read_labelled(self, entry: object, source_split: str) -> dict:
        video_id = self._id(entry)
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
        rule = self.rules.get(class_name_of(template))
        if rule is None:
            near = process.extractOne(class_name_of(template), self.rules.keys())
            detail = f"{template!r} is not an SSv2 template; the nearest is {near[0]!r}"
            raise _Rejection("template", "unknown_template", detail)
        if len(placeholders) != rule.num_slots:
            raise _Rejection("placeholders", "placeholder_count",
                             f"{len(placeholders)} placeholders for {rule.num_slots} slots of {template!r}")
        for i, text in enumerate(placeholders):
            if _CONTROL.search(text):
                raise _Rejection(f"placeholders[{i}]", "control_characters", f"control character in {text!r}")
            named_slot = i + 1 in (rule.object_slot, rule.target_slot)
            if not text.strip() or text.strip().lower() == "something" or (named_slot and self._name(text) is None):
                raise _Rejection(f"placeholders[{i}]", "empty_placeholder", f"placeholder {text!r} names no object")
        if _CONTROL.search(label):
            raise _Rejection("label", "control_characters", f"control character in {label!r}")
        self.seen_ids.add(video_id)
        return self._row(video_id, source_split, template, label, placeholders, rule)

    def _row(self, video_id: str, source_split: str, template: str, label: str, placeholders: list[str],
             rule: TemplateRule) -> dict:  # fmt: skip
        video_path, status = self._video(video_id)
        row = {"clip_id": f"ssv2:{video_id}", "source": "ssv2", "source_split": source_split,
               "video_path": video_path, "video_status": status, "template_id": rule.template_id,
               "template": template, "label": label, "placeholders": placeholders,
               "excluded_reason": rule.excluded_reason}  # fmt: skip
        if rule.primitive is None:
            row["object_set"] = "other"
            return row
        object_text = placeholders[rule.object_slot - 1]
        target_text = placeholders[rule.target_slot - 1] if rule.target_slot else None
        object_name = self._name(object_text)
        target_name = self._name(target_text) if target_text is not None else None
        row.update(
            primitive=rule.primitive, object_text=object_text, object=object_name, target_text=target_text,
            target=target_name, preposition=rule.preposition if target_name else None,
            command=render_command(rule.primitive, object_name, rule.preposition, target_name),
            object_set=clip_object_set(object_name, target_name),
        )  # fmt: skip
        return row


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
    reader = _EntryReader(rules, Path(videos) if videos is not None else None)
    rows: list[dict] = []
    rejections: list[dict] = []
    inputs = [(Path(train), "train"), (Path(validation), "validation")] + ([(Path(test), "test")] if test else [])
    for path, source_split in inputs:
        entries = _load_json(path)
        if not isinstance(entries, list):
            raise BuildError(f"{path}: expected a list of entries, found {type(entries).__name__}")
        for index, entry in enumerate(entries):
            try:
                if source_split == "test":
                    rows.append(reader.read_unlabelled(entry))
                else:
                    rows.append(reader.read_labelled(entry, source_split))
            except _Rejection as bad:
                entry_id = str(entry.get("id")) if isinstance(entry, dict) and "id" in entry else None
                if strict_entries:
                    where = f"{path}: entry {index} (id {entry_id}): field {bad.field}"
                    raise BuildError(f"{where}: {bad.detail}") from None
                rejections.append({"source": "ssv2", "source_file": str(path), "entry_index": index,
                                   "entry_id": entry_id, "field": bad.field, "reason": bad.reason,
                                   "detail": bad.detail})  # fmt: skip
    clips = schema.from_rows(rows, schema.CLIPS, "ssv2 clips")
    clips = clips.set_column(clips.schema.get_field_index("split"), "split", assign_splits(clips))
    check_no_leakage(clips)
    report = _report(clips, rejections, num_inputs=len(rows) + len(rejections),
                     profile=profile if templates is None else str(templates_path))  # fmt: skip
    ws = Workspace.create(workspace)
    with ws.lock("ssv2 build"):
        current = ws.load_clips()
        ws.replace_clips(clips, drop=pc.equal(current["source"], "ssv2"))
        ws.replace_rejected("ssv2", schema.from_rows(rejections, schema.REJECTED, "ssv2 rejections"))
        ws.update_meta(mapping={"profile": report["mapping"]["profile"], "templates": str(templates_path),
                                "sha256": hashlib.sha256(templates_path.read_bytes()).hexdigest()})  # fmt: skip
        ws.write_report("build", report)
    return report


def _report(clips: pa.Table, rejections: list[dict], num_inputs: int, profile: str) -> dict:
    split_counts = Counter(clips["split"].to_pylist())
    kept = clips.filter(pc.is_valid(clips["primitive"]))
    per_primitive: dict[str, dict[str, int]] = {}
    for split, primitive in zip(kept["split"].to_pylist(), kept["primitive"].to_pylist(), strict=True):
        per_primitive.setdefault(primitive, Counter())[split] += 1
    missing = pc.sum(pc.equal(clips["video_status"], "missing")).as_py() or 0
    report = {
        "input_entries": num_inputs,
        "splits": dict(sorted(split_counts.items())),
        "excluded": dict(sorted(Counter(r for r in clips["excluded_reason"].to_pylist() if r).items())),
        "rejected": dict(sorted(Counter(r["reason"] for r in rejections).items())),
        "per_primitive": {p: dict(sorted(per_primitive.get(p, {}).items())) for p in schema.PRIMITIVES},
        "object_sets": dict(sorted(Counter(kept["object_set"].to_pylist()).items())),
        "videos": {"checked": clips["video_status"].null_count != clips.num_rows, "missing": missing},
        "paper": PAPER_FIGURES,
        "mapping": {"profile": profile},
    }
    accounted = sum(report["splits"].values()) - report["splits"].get("excluded", 0)
    accounted += sum(report["excluded"].values()) + sum(report["rejected"].values())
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
        if split != "excluded":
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
