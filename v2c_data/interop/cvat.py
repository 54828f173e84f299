"""CVAT (cvat.ai): its video tasks as a place to review v2c's proposals, in "CVAT for video 1.1" XML.

The writer, :func:`write_cvat`, makes one XML file per clip (a CVAT task is one video), named after the clip
(``ssv2_101929.xml`` for ``ssv2:101929``: :func:`file_stem`). Create the task from the clip's video, then
upload the file as annotations ("CVAT for video 1.1"). Each file holds the labels' spec in ``<meta>`` and one
``<track>`` per object, target and hand track of the newest run, a box per frame the tracker saw, which
contains lines like::

    <track id="1" label="object" source="auto">
      <box frame="5" keyframe="1" outside="0" occluded="0" xtl="104.00" ytl="76.00" xbr="140.00" ybr="104.00"
           z_order="0">
        <attribute name="action">put</attribute>
        <attribute name="name">cup</attribute>
        <attribute name="review">unreviewed</attribute>
        <attribute name="note"></attribute>
      </box>
      ...

The labels (:data:`LABELS`): ``object`` carries the clip's decision (``action``, its ``name``, ``review``:
unreviewed | accepted | rejected | flagged, and a ``note``), ``target`` its ``name`` and ``preposition``,
``hand`` nothing. A clip with no predicted object box gets no track: draw the object's box in CVAT and fill its
attributes.

The reader, :func:`read_cvat`, takes CVAT's export of such a task ("CVAT for video 1.1", or Datumaro's CVAT
export of it) and gives one decision per file whose object track says ``review`` accepted, rejected or flagged
(``unreviewed``: nothing). The clip is the task's name (the clip id, or its file stem, which Datumaro's
exporter writes); ``accepted`` becomes ``corrected`` when the fields give another command than the clip
proposes. The decision id is ``cvat:<clip>:<digest of the decision>``: importing the same file twice stores
nothing the second time, an edited decision is a new one. Boxes are not stored: the journal keeps commands.

>>> spec = "".join(line.strip() for line in labels_xml().splitlines())
>>> spec.count("<label>"), "<name>review</name>" in spec
(3, True)
"""

from __future__ import annotations

import hashlib
import os
import xml.etree.ElementTree as ET  # writing only; files are read with defusedxml
from pathlib import Path

from v2c_data.commands import PREPOSITIONS
from v2c_data.interop.base import (
    COLOURS,
    ClipRecord,
    ImportedDecision,
    ImportReport,
    InteropError,
    load_clip_records,
    store_decisions,
)
from v2c_data.schema import PRIMITIVES
from v2c_data.workspace import Workspace, write_bytes_atomic

REVIEW = ("unreviewed", "accepted", "rejected", "flagged")
"""Values of the object track's ``review`` attribute; the first is no decision."""

LABELS: dict[str, list[tuple[str, str, tuple[str, ...]]]] = {
    "object": [("action", "select", PRIMITIVES), ("name", "text", ()), ("review", "select", REVIEW),
               ("note", "text", ())],
    "target": [("name", "text", ()), ("preposition", "select", ("", *PREPOSITIONS))],
    "hand": [],
}  # fmt: skip
"""The labels' spec: label -> (attribute, CVAT input type, values); declared once, written into every file."""
DECISION_PREFIX = "cvat:"


def file_stem(clip_id: str) -> str:
    """The clip's file name without suffix: ``ssv2:101929`` -> ``ssv2_101929`` (no ``:`` in file names)."""
    return clip_id.replace(":", "_", 1)


def _labels_element() -> ET.Element:
    labels = ET.Element("labels")
    for name, attributes in LABELS.items():
        label = ET.SubElement(labels, "label")
        ET.SubElement(label, "name").text = name
        ET.SubElement(label, "color").text = COLOURS[name]
        ET.SubElement(label, "type").text = "rectangle"
        attrs = ET.SubElement(label, "attributes")
        for attr_name, input_type, values in attributes:
            attr = ET.SubElement(attrs, "attribute")
            ET.SubElement(attr, "name").text = attr_name
            ET.SubElement(attr, "mutable").text = "False"
            ET.SubElement(attr, "input_type").text = input_type
            ET.SubElement(attr, "default_value").text = values[0] if values else ""
            ET.SubElement(attr, "values").text = "\n".join(values)
    return labels


def labels_xml() -> str:
    """The ``<labels>`` spec as XML text (CVAT's task constructor takes the same labels)."""
    element = _labels_element()
    ET.indent(element)
    return ET.tostring(element, encoding="unicode")


def _attributes(record: ClipRecord, role: str) -> dict[str, str]:
    """The attribute values a track of ``role`` starts with: the clip's effective decision, else its proposal."""
    decision = record.decision or {}
    source = decision if decision.get("status") in ("accepted", "corrected", "adjudicated") else record.proposal
    if role == "object":
        review = {"accepted": "accepted", "corrected": "accepted", "adjudicated": "accepted",
                  "rejected": "rejected", "flagged": "flagged"}.get(decision.get("status"), "unreviewed")  # fmt: skip
        return {"action": source.get("action") or PRIMITIVES[0], "name": source.get("object") or "",
                "review": review, "note": decision.get("note") or ""}  # fmt: skip
    if role == "target":
        return {"name": source.get("target") or "", "preposition": source.get("preposition") or ""}
    return {}


def clip_to_xml(record: ClipRecord, dumped: str = "") -> bytes:
    """One clip as a "CVAT for video 1.1" annotations file (pure, no disk)."""
    size = int(record.num_frames or 0)
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    meta = ET.SubElement(root, "meta")
    task = ET.SubElement(meta, "task")
    for key, value in (("id", "0"), ("name", record.clip_id), ("size", str(size)), ("mode", "interpolation"),
                       ("overlap", "0"), ("bugtracker", ""), ("flipped", "False"), ("start_frame", "0"),
                       ("stop_frame", str(max(size - 1, 0))), ("frame_filter", "")):  # fmt: skip
        ET.SubElement(task, key).text = value
    task.append(_labels_element())
    original = ET.SubElement(task, "original_size")
    ET.SubElement(original, "width").text = str(record.width or 0)
    ET.SubElement(original, "height").text = str(record.height or 0)
    ET.SubElement(task, "source").text = record.video.name
    ET.SubElement(meta, "dumped").text = dumped
    for number, track in enumerate(record.tracks):
        element = ET.SubElement(root, "track", {"id": str(number), "label": track.role, "source": "auto"})
        values = _attributes(record, track.role)
        frames = list(zip(track.frame_index, track.xyxy, strict=True))
        for i, (frame, (x0, y0, x1, y1)) in enumerate(frames):
            ended = i == len(frames) - 1 and frame + 1 < size
            for at, outside in ((frame, "0"), (frame + 1, "1")) if ended else ((frame, "0"),):
                box = ET.SubElement(element, "box", {
                    "frame": str(at), "keyframe": "1", "outside": outside, "occluded": "0", "xtl": f"{x0:.2f}",
                    "ytl": f"{y0:.2f}", "xbr": f"{x1:.2f}", "ybr": f"{y1:.2f}", "z_order": "0"})  # fmt: skip
                for name, value in values.items():
                    ET.SubElement(box, "attribute", {"name": name}).text = value
    ET.indent(root)
    return b'<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="utf-8", xml_declaration=False)


def write_cvat(workspace: str | os.PathLike | Workspace, out: str | os.PathLike) -> dict:
    """Write one "CVAT for video 1.1" file per reviewable clip with a video into ``out``; return
    ``{"path", "files", "tracks"}``."""
    import datetime as dt

    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dumped = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    records = load_clip_records(ws)
    for record in records:
        write_bytes_atomic(out / f"{file_stem(record.clip_id)}.xml", clip_to_xml(record, dumped))
    return {"path": out, "files": len(records), "tracks": sum(len(r.tracks) for r in records)}


# ---- reading -------------------------------------------------------------------------------------------------
def _parse(path: Path):
    from defusedxml import ElementTree as SafeET
    from defusedxml.common import DefusedXmlException

    try:
        return SafeET.parse(path).getroot()
    except (SafeET.ParseError, DefusedXmlException) as err:
        raise InteropError(f"{path}: not a readable CVAT XML file ({err})") from err


def _shape_values(boxes: list, label: str, where: str) -> dict[str, str]:
    """The attribute values of one track's boxes (or of a label's boxes in an images file): the first box's
    (immutable attributes are the same on every box)."""
    values: dict[str, str] = {}
    for box in boxes:
        for attribute in box.iter("attribute"):
            values.setdefault(attribute.get("name", ""), " ".join((attribute.text or "").split()))
    declared = {name for name, _, _ in LABELS[label]}
    unknown = sorted(set(values) - declared)
    if unknown:
        raise InteropError(f"{where}: attribute {unknown[0]!r} is not one of {label}'s "
                           f"({', '.join(sorted(declared)) or 'none'})")  # fmt: skip
    return values


def _label_of(element, where: str) -> str:
    label = element.get("label")
    if label not in LABELS:
        raise InteropError(f"{where}: label {label!r} is not one of {', '.join(LABELS)}")
    return label


def xml_to_decision(root, clip_ids: dict[str, str], reviewer: str | None, where: str) -> ImportedDecision | None:
    """The decision of one parsed CVAT file (``clip_ids``: clip id and file stem -> clip id), or None when its
    object boxes say ``unreviewed``. Reads "CVAT for video" (``<track>`` elements) and "CVAT for images"
    (``<image>`` elements, which Datumaro's CVAT exporter writes). Raises :class:`InteropError` naming the file
    and field."""
    if root.tag != "annotations":
        raise InteropError(f"{where}: root element <{root.tag}>, expected <annotations> (CVAT XML)")
    name = (root.findtext("meta/task/name") or "").strip()
    clip_id = clip_ids.get(name)
    if clip_id is None:
        raise InteropError(f"{where}: meta/task/name {name!r} is not a clip of this workspace (v2c names the task "
                           "after the clip: ssv2:ID, or its file stem ssv2_ID)")  # fmt: skip
    tracks: dict[str, list[dict[str, str]]] = {"object": [], "target": []}
    for i, track in enumerate(root.iter("track")):
        here = f"{where}: track {track.get('id', i)}"
        label = _label_of(track, here)
        if label in tracks:
            tracks[label].append(_shape_values(track.findall("box"), label, here))
    by_label: dict[str, list] = {}
    for image in root.iter("image"):
        for box in image.iter("box"):
            by_label.setdefault(_label_of(box, f"{where}: image {image.get('id')}"), []).append(box)
    for label, boxes in by_label.items():
        if label in tracks and not tracks[label]:
            tracks[label].append(_shape_values(boxes, label, f"{where}: {label} boxes"))
    for label, found in tracks.items():
        if len(found) > 1:
            raise InteropError(f"{where}: {len(found)} {label} tracks, expected at most one (one clip, one {label})")
    obj = tracks["object"][0] if tracks["object"] else {}
    review = obj.get("review", "unreviewed") if obj else "unreviewed"
    if review not in REVIEW:
        raise InteropError(f"{where}: object track: review {review!r} is not one of {', '.join(REVIEW)}")
    if review == "unreviewed":
        return None
    who = reviewer or (root.findtext("meta/task/assignee/username") or root.findtext("meta/task/owner/username")
                       or "").strip()  # fmt: skip
    if not who:
        raise InteropError(f"{where}: meta/task/owner/username is empty: say who reviewed (--reviewer NAME)")
    target = tracks["target"][0] if tracks["target"] else {}
    fields = {"status": review, "action": obj.get("action") or None, "object": obj.get("name") or None,
              "preposition": target.get("preposition") or None, "target": target.get("name") or None,
              "note": obj.get("note") or None}  # fmt: skip
    digest = hashlib.sha256(repr(sorted({**fields, "reviewer": who}.items())).encode()).hexdigest()[:16]
    return ImportedDecision(where=where, clip_id=clip_id, reviewer=who,
                            decision_id=f"{DECISION_PREFIX}{clip_id}:{digest}", **fields)  # fmt: skip


def _xml_files(paths: list[Path]) -> list[Path]:
    files = []
    for path in paths:
        files += sorted(path.glob("*.xml")) if path.is_dir() else [path]
    if not files:
        raise InteropError(f"{', '.join(map(str, paths))}: no CVAT XML files")
    return files


def read_cvat(workspace: str | os.PathLike | Workspace, paths: list[str | os.PathLike],
              reviewer: str | None = None) -> list[ImportedDecision]:  # fmt: skip
    """The decisions of CVAT export files (or folders of them), checked as a whole; the proposal each clip
    shows now is what an ``accepted`` decision is compared with."""
    from v2c_data.review.queue import suggestion

    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    clips = {c["clip_id"]: c for c in ws.load_clips().to_pylist()}
    names = {**{file_stem(c): c for c in clips}, **{c: c for c in clips}}
    decisions = [d for f in _xml_files([Path(p) for p in paths])
                 if (d := xml_to_decision(_parse(f), names, reviewer, str(f))) is not None]  # fmt: skip
    if not decisions:
        return []
    from v2c_data.interop.base import newest_run
    from v2c_data.pipeline.runs import load_predictions

    info = newest_run(ws)
    wanted = {d.clip_id for d in decisions}
    predictions = {}
    if info is not None:
        table = load_predictions(ws, info.name, columns=["action", "object", "preposition", "target", "command"])
        predictions = {r["clip_id"]: r for r in table.to_pylist() if r["clip_id"] in wanted}
    from dataclasses import replace

    return [replace(d, proposed=suggestion(clips[d.clip_id], predictions.get(d.clip_id))["command"]) for d in decisions]


def import_cvat(workspace: str | os.PathLike | Workspace, paths: list[str | os.PathLike], *,
                reviewer: str | None = None, confirm_new: bool = False) -> ImportReport:  # fmt: skip
    """Store the decisions of CVAT export files in the workspace's journal: all, or none when any is refused."""
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    decisions = read_cvat(ws, paths, reviewer)
    return store_decisions(ws, decisions, source=", ".join(map(str, paths)), confirm_new=confirm_new)
