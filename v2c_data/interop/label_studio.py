"""Label Studio (labelstud.io): its video labelling projects as a place to review v2c's proposals.

The writer, :func:`write_label_studio`, makes a folder of two files::

    label_config.xml   the project's labelling interface (paste it in Settings > Labeling Interface)
    tasks.json         one task per clip, the newest run's proposal as its ``predictions`` (import it)

The interface (:func:`label_config`): the clip's video; its object, target and hand tracks as
``VideoRectangle`` sequences (one box per frame the tracker saw, in percent of the frame, frames 1-based as
Label Studio counts them); the action as ``Choices`` over the ten primitives; object and target names as text;
the preposition as ``Choices``; the proposed command and the label's as text; ``reject`` / ``flag`` with a
note. A task's prediction carries ``model_version`` (the run's name) and ``score`` (the proposal's confidence,
when an action model gave one).

The reader, :func:`read_label_studio`, takes Label Studio's JSON export (Export > JSON: a list of tasks with
their ``annotations``), which contains lines like::

    {"id": 7, "data": {"clip_id": "ssv2:101929", "video": "/data/local-files/?d=sources/ssv2/videos/101929.webm",
     "command": "put cup onto plate", ...},
     "annotations": [{"id": 12, "completed_by": {"id": 1, "email": "ana@example.com"}, "was_cancelled": false,
       "updated_at": "2026-12-24T12:30:01.5Z", "result": [
         {"from_name": "action", "to_name": "video", "type": "choices", "value": {"choices": ["put"]}},
         {"from_name": "object", "to_name": "video", "type": "textarea", "value": {"text": ["cup"]}}]}]}

Each annotation is one decision (:func:`task_to_decisions`): submitted fields are ``accepted`` (stored as
``corrected`` when they give another command than the one shown), ``reject`` is ``rejected``, ``flag`` is
``flagged`` (its note required), a cancelled (skipped) annotation is ``skipped``. The annotator (the email
Label Studio exports, else ``label-studio:<user id>``) is the reviewer; ``label-studio:<annotation id>@<updated
at>`` is the decision id, so importing the same export twice stores nothing the second time and an annotation
edited in Label Studio comes back as a new decision. Boxes drawn in Label Studio are not stored: the journal
keeps commands. :func:`import_label_studio` checks the whole file before storing anything
(:func:`v2c_data.interop.base.store_decisions`).

>>> task = {"id": 3, "data": {"clip_id": "ssv2:1", "command": "pick cup"}, "annotations": [
...     {"id": 9, "completed_by": {"email": "ana@example.com"}, "updated_at": "t1", "result": [
...      {"from_name": "action", "type": "choices", "value": {"choices": ["pick"]}},
...      {"from_name": "object", "type": "textarea", "value": {"text": ["spoon"]}}]},
...     {"id": 10, "completed_by": 2, "was_cancelled": True, "result": []}]}
>>> [(d.status, d.action, d.object, d.reviewer, d.decision_id) for d in task_to_decisions(task)]
[('accepted', 'pick', 'spoon', 'ana@example.com', 'label-studio:9@t1'), ('skipped', None, None, 'label-studio:2', \
'label-studio:10@')]
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

from v2c_data.commands import PREPOSITIONS
from v2c_data.interop.base import (
    COLOURS,
    ROLES,
    ClipRecord,
    ImportedDecision,
    ImportReport,
    InteropError,
    load_clip_records,
    store_decisions,
)
from v2c_data.schema import PRIMITIVES
from v2c_data.workspace import Workspace, relative_or_absolute, write_bytes_atomic

CONFIG_NAME = "label_config.xml"
TASKS_NAME = "tasks.json"
MEDIA_URL = "/data/local-files/?d="
"""Default prefix of a task's video URL: Label Studio's local-files serving, the path relative to the workspace
(start Label Studio with ``LABEL_STUDIO_LOCAL_FILES_SERVING_ENABLED=true`` and
``LABEL_STUDIO_LOCAL_FILES_DOCUMENT_ROOT=WS``, and add a Local Files storage of ``WS``)."""

# Names of the interface's controls: the one place they are spelled (writer, reader and the docs' table).
VIDEO, BOX, BOX_LABEL, ACTION, OBJECT, PREPOSITION, TARGET, VERDICT, NOTE = (
    "video", "box", "box_label", "action", "object", "preposition", "target", "verdict", "note")  # fmt: skip
VERDICTS = {"reject": "rejected", "flag": "flagged"}
"""``verdict`` choices -> journal status (no verdict: the fields are the decision)."""
_CONTROLS = {BOX: "videorectangle", BOX_LABEL: "labels", ACTION: "choices", OBJECT: "textarea", PREPOSITION: "choices",
             TARGET: "textarea", VERDICT: "choices", NOTE: "textarea"}  # fmt: skip
DECISION_PREFIX = "label-studio:"


def label_config() -> str:
    """The labelling interface of every v2c project (Label Studio's XML config).

    >>> "<Choice value=\\"pour\\"/>" in label_config(), label_config().count("<Label ")
    (True, 3)
    """
    labels = "\n".join(f'    <Label value="{role}" background="{COLOURS[role]}"/>' for role in ROLES)
    actions = "\n".join(f'    <Choice value="{a}"/>' for a in PRIMITIVES)
    prepositions = "\n".join(f"    <Choice value={quoteattr(p)}/>" for p in PREPOSITIONS)
    verdicts = "\n".join(f'    <Choice value="{v}"/>' for v in VERDICTS)
    return f"""<View>
  <Header value="$clip_id"/>
  <Video name="{VIDEO}" value="$video" framerate="$fps"/>
  <Labels name="{BOX_LABEL}" toName="{VIDEO}" allowEmpty="true">
{labels}
  </Labels>
  <VideoRectangle name="{BOX}" toName="{VIDEO}"/>
  <Header value="Proposed command"/>
  <Text name="proposed" value="$command"/>
  <Header value="Action"/>
  <Choices name="{ACTION}" toName="{VIDEO}" choice="single-radio" showInline="true">
{actions}
  </Choices>
  <Header value="Object"/>
  <TextArea name="{OBJECT}" toName="{VIDEO}" maxSubmissions="1" editable="true" rows="1"/>
  <Header value="Preposition (move, put, pour with a target)"/>
  <Choices name="{PREPOSITION}" toName="{VIDEO}" choice="single" showInline="true">
{prepositions}
  </Choices>
  <Header value="Target"/>
  <TextArea name="{TARGET}" toName="{VIDEO}" maxSubmissions="1" editable="true" rows="1"/>
  <Header value="Reject the clip, or flag it for a second look (say why in the note)"/>
  <Choices name="{VERDICT}" toName="{VIDEO}" choice="single" showInline="true">
{verdicts}
  </Choices>
  <TextArea name="{NOTE}" toName="{VIDEO}" maxSubmissions="1" editable="true" rows="2"/>
</View>
"""


def _box_result(record: ClipRecord, track, number: int) -> dict:
    """One track as a ``videorectangle`` result: percent of the frame, Label Studio's 1-based frames."""
    width, height, fps = record.width, record.height, record.fps or 25.0
    sequence = [{"frame": int(f) + 1, "enabled": True, "rotation": 0, "time": round(f / fps, 4),
                 "x": 100.0 * x0 / width, "y": 100.0 * y0 / height,
                 "width": 100.0 * (x1 - x0) / width, "height": 100.0 * (y1 - y0) / height}
                for f, (x0, y0, x1, y1) in zip(track.frame_index, track.xyxy, strict=True)]  # fmt: skip
    if sequence:
        sequence[-1]["enabled"] = False  # the track ends at its last box (Label Studio interpolates otherwise)
    result = {"id": f"{track.role}-{track.track_id}-{number}", "from_name": BOX, "to_name": VIDEO,
              "type": "videorectangle", "origin": "prediction",
              "value": {"framesCount": record.num_frames, "duration": round((record.num_frames or 0) / fps, 4),
                        "sequence": sequence, "labels": [track.role]}}  # fmt: skip
    if track.score:
        result["score"] = float(sum(track.score) / len(track.score))
    return result


def _field(name: str, kind: str, value: str) -> dict:
    key = "choices" if kind == "choices" else "text"
    return {"id": name, "from_name": name, "to_name": VIDEO, "type": kind, "origin": "prediction",
            "value": {key: [value]}}  # fmt: skip


def clip_to_task(record: ClipRecord, video_url: str) -> dict:
    """One Label Studio task of a clip: its data and the proposal as a prediction (pure, no disk)."""
    proposal = record.proposal
    data = {"clip_id": record.clip_id, "video": video_url, "fps": record.fps, "split": record.split,
            "command": proposal.get("command") or "(none)", "label_command": record.label_command,
            "base_revision": (record.decision or {}).get("revision")}  # fmt: skip
    result = [_box_result(record, track, i) for i, track in enumerate(record.tracks) if record.width and record.height]
    for name in (ACTION, OBJECT, PREPOSITION, TARGET):
        value = proposal.get(name)
        if value:
            result.append(_field(name, _CONTROLS[name], value))
    task: dict = {"data": data}
    if result:
        prediction: dict = {"model_version": record.run or f"{proposal.get('source', 'none')} proposal",
                            "result": result}  # fmt: skip
        if record.score is not None:
            prediction["score"] = record.score
        task["predictions"] = [prediction]
    return task


def write_label_studio(workspace: str | os.PathLike | Workspace, out: str | os.PathLike,
                       media_url: str = MEDIA_URL) -> dict:  # fmt: skip
    """Write ``label_config.xml`` and ``tasks.json`` (every reviewable clip with a video) into ``out``; return
    ``{"path", "tasks", "predicted"}``. Video URLs are ``media_url`` + the video's path relative to the
    workspace (absolute when outside it)."""
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records = load_clip_records(ws)
    tasks = [clip_to_task(r, media_url + relative_or_absolute(r.video, ws.root)) for r in records]
    write_bytes_atomic(out / CONFIG_NAME, label_config().encode())
    write_bytes_atomic(out / TASKS_NAME, json.dumps(tasks, indent=1).encode())
    return {"path": out, "tasks": len(tasks), "predicted": sum(1 for t in tasks if "predictions" in t)}


# ---- reading -------------------------------------------------------------------------------------------------
def _reviewer(annotation: dict, reviewers: dict[str, str]) -> str:
    """Who made ``annotation``: ``reviewers[user id]`` when given, else the email Label Studio exported, else
    ``label-studio:<user id>`` (its JSON export gives only the id)."""
    who = annotation.get("completed_by")
    user_id = str(who.get("id") if isinstance(who, dict) else who)
    if user_id in reviewers:
        return reviewers[user_id]
    if isinstance(who, dict) and (who.get("email") or who.get("username")):
        return str(who.get("email") or who.get("username"))
    return f"{DECISION_PREFIX}{user_id}"


def _values(result: list, where: str) -> dict[str, str]:
    """The annotation's answers by control name (one text or choice each); boxes are left out."""
    values: dict[str, str] = {}
    if not isinstance(result, list):
        raise InteropError(f"{where}: field result must be a list of regions, got {type(result).__name__}")
    for i, region in enumerate(result):
        name = region.get("from_name") if isinstance(region, dict) else None
        if name not in _CONTROLS:
            known = ", ".join(_CONTROLS)
            raise InteropError(f"{where}: result[{i}].from_name {name!r} is not a control of v2c's labelling "
                               f"config ({known}): an export of another project?")  # fmt: skip
        if name in (BOX, BOX_LABEL):  # boxes: the journal keeps commands
            continue
        value = region.get("value") or {}
        items = value.get("choices" if _CONTROLS[name] == "choices" else "text")
        if not isinstance(items, list) or not all(isinstance(v, str) for v in items):
            raise InteropError(f"{where}: result[{i}] ({name}).value must hold a list of texts, got {value!r:.80}")
        text = " ".join(" ".join(items).split())
        if text:
            values[name] = text
    return values


def task_to_decisions(task: dict, where: str | None = None, reviewers: dict[str, str] | None = None
                      ) -> list[ImportedDecision]:  # fmt: skip
    """The decisions of one exported task, one per annotation (pure: no workspace); ``reviewers`` maps Label
    Studio user ids to reviewer names. Raises :class:`InteropError` naming the task and field when the task is
    not one v2c wrote."""
    if not isinstance(task, dict):
        raise InteropError(f"{where or 'task'}: expected a task object, got {type(task).__name__}")
    where = where or f"task {task.get('id')}"
    data = task.get("data")
    clip_id = data.get("clip_id") if isinstance(data, dict) else None
    if not isinstance(clip_id, str):
        raise InteropError(f"{where}: data.clip_id missing: not a task written by `v2c export --format label-studio` "
                           "(an export of another project?)")  # fmt: skip
    annotations = task.get("annotations") or []
    if not isinstance(annotations, list):
        raise InteropError(f"{where}: field annotations must be a list, got {type(annotations).__name__}")
    shown = data.get("command")
    proposed = shown if isinstance(shown, str) and shown != "(none)" else None
    base = data.get("base_revision")
    out = []
    for annotation in annotations:
        if not isinstance(annotation, dict) or "id" not in annotation:
            raise InteropError(f"{where}: an annotation without an id (field annotations[].id)")
        here = f"{where} annotation {annotation['id']}"
        decision_id = f"{DECISION_PREFIX}{annotation['id']}@{annotation.get('updated_at') or ''}"
        common = {"where": here, "clip_id": clip_id, "reviewer": _reviewer(annotation, reviewers or {}),
                  "decision_id": decision_id, "proposed": proposed,
                  "base_revision": base if isinstance(base, int) else None}  # fmt: skip
        if annotation.get("was_cancelled"):
            out.append(ImportedDecision(status="skipped", **common))
            continue
        values = _values(annotation.get("result"), here)
        verdict = values.get(VERDICT)
        if verdict is not None and verdict not in VERDICTS:
            raise InteropError(f"{here}: {VERDICT} {verdict!r} is not one of {', '.join(VERDICTS)}")
        out.append(ImportedDecision(
            status=VERDICTS.get(verdict, "accepted"), action=values.get(ACTION), object=values.get(OBJECT),
            preposition=values.get(PREPOSITION), target=values.get(TARGET), note=values.get(NOTE), **common,
        ))  # fmt: skip
    return out


def read_label_studio(path: str | os.PathLike, reviewers: dict[str, str] | None = None) -> list[ImportedDecision]:
    """Every decision of a Label Studio JSON export, checked as a whole (:class:`InteropError` on the first
    entry that is not v2c's: the file, task and field)."""
    path = Path(path)
    try:
        tasks = json.loads(path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InteropError(f"{path}: not a Label Studio JSON export ({err}); export the project as JSON") from err
    if isinstance(tasks, dict) and "data" in tasks:
        tasks = [tasks]
    if not isinstance(tasks, list):
        raise InteropError(f"{path}: expected a list of tasks (Label Studio's JSON export), got a "
                           f"{type(tasks).__name__}")  # fmt: skip
    decisions: list[ImportedDecision] = []
    for i, task in enumerate(tasks):
        try:
            decisions += task_to_decisions(task, f"task {task.get('id', i)}" if isinstance(task, dict) else None,
                                        reviewers)
        except InteropError as err:
            raise InteropError(f"{path}: {err}") from err
    return decisions


def import_label_studio(workspace: str | os.PathLike | Workspace, path: str | os.PathLike, *,
                        reviewers: dict[str, str] | None = None,
                        confirm_new: bool = False) -> ImportReport:  # fmt: skip
    """Store the decisions of a Label Studio JSON export in the workspace's journal: all, or none when any is
    refused (each refused one listed with its reason)."""
    decisions = read_label_studio(path, reviewers)
    return store_decisions(workspace, decisions, source=str(path), confirm_new=confirm_new)
