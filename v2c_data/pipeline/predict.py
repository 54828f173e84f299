"""``v2c predict``: pre-annotate every clip of a workspace with the object-centric pipeline.

Per clip: decode the video, pick keyframes (or uniform frames with ``keyframes=False``), detect hands and
objects, link them into tracks, select the object (P1) and the target (P2) with their crops, name the
crops (the offline ImageNet namer, a VLM, CLIP or the learned namer; a name under the namer's threshold is
``unknown``; where the namer leaves a crop unnamed, the detector's class through the COCO / Open Images tables), take
the action (the ``--action`` predictions; else the trajectory prior of the selected object's path, which proposes
the action of an unlabelled clip and scores the label's of a labelled one; else the clip's label primitive), and
compose the command. Each name records its ``name_source`` and each action its ``action_source``.

With ``dense_tracking`` (the default) detection and tracking run on every decoded frame, so an object keeps one
trajectory while it moves fast or is briefly hidden (keyframes can be many frames apart, and a carried object split
at release would otherwise come back as its own target); D(o) and V(o) use the whole trajectory and the chosen
instances (crops, B, hand IoU) are still keyframe boxes.
``dense_tracking=False`` detects on the keyframes only, as the paper describes. One row per clip lands in
``WS/predictions/RUN.parquet`` (:data:`schema.PREDICTIONS`) whatever happens, with
``status``/``reason``/``detail`` saying what it has and why.

Work is resumable: rows are written in part files (``predictions/.RUN.parts/``) every ``flush_every``
clips and merged atomically into ``RUN.parquet`` at the end with the last rows, which need no part of their
own (:mod:`v2c_data.pipeline.runs` owns these files); a rerun skips clips already in either. The biggest
videos are analysed first, so the run ends on small clips. Clip analysis runs on the run's executor
(:mod:`v2c_data.run`: ``jobs`` local processes, or Ray Data tasks), each clip under ``timeout_s``; naming is
the executor's model stage (in the main process locally, an actor on Ray), batched over ``batch_size`` clips'
crops.
The run's settings are kept in ``RUN.json`` and in the Parquet metadata (``b"v2c.run"``); resuming a run
with other settings is an error.

The preposition of a transfer command is the clip's template preposition when the predicted action is the
clip's own primitive, else :data:`v2c_data.commands.DEFAULT_PREPOSITIONS` (the one policy of
:func:`v2c_data.commands.from_fields`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from v2c_data import schema
from v2c_data.errors import V2CError
from v2c_data.pipeline.analyse import (  # noqa: F401 - stage 1 (the workers' module), re-exported here
    SPEED_KNOBS,
    ClipAnalysis,
    ClipTask,
    Decoded,
    PredictSettings,
    analyse_clip,
)
from v2c_data.pipeline.detect import load_detector
from v2c_data.pipeline.runs import (
    RunPaths,
    RunSettingsError,
    finish_run,
    load_predictions,
    run_lock,
    start_run,
    write_part,
)
from v2c_data.workspace import Workspace, WorkspaceError, read_parquet


class PredictError(V2CError, RuntimeError):
    """A run cannot start or resume."""


class NameStage:
    """The namer as a model stage of the executor: loaded once (per actor on Ray), names batches of analyses."""

    def __init__(self, spec: str):
        from v2c_data.pipeline.vlm import load_namer

        self.namer = load_namer(spec)

    def __call__(self, analyses: list[ClipAnalysis]) -> list[ClipAnalysis]:
        name_analyses(analyses, self.namer)
        return analyses


def _failed_analysis(task: ClipTask, err: BaseException) -> ClipAnalysis:
    """The analysis of a clip whose worker timed out, crashed or hit bad input (``run.is_bad_input``)."""
    return ClipAnalysis(clip_id=task.clip_id, reason=getattr(err, "reason", "unreadable_video"), detail=[str(err)])


# ---- stage 2: names, action, command, in the main process ------------------------------------------
@dataclass(frozen=True)
class ClipContext:
    """What the clips table says about a clip: its label primitive and template preposition."""

    primitive: str | None
    preposition: str | None


PRIOR_SOURCE = "prior"
"""``action_source`` of an action proposed by the trajectory prior (no ``--action``, no label)."""
LABEL_PRIOR_SOURCE = "label_prior"
"""``action_source`` of a labelled clip's action scored by the trajectory prior: the action is the label's, its
``action_score`` the prior's probability of it (a label the object's path contradicts scores low)."""


def _prior_row(analysis: ClipAnalysis) -> dict | None:
    """What :func:`v2c_data.action.head.trajectory_prior` reads of an analysis; None without a selected track."""
    selection = analysis.selections.get("object")
    if selection is None or not any(t.get("track_id") == selection.get("track_id") and t.get("frame_index")
                                    for t in analysis.tracks):  # fmt: skip
        return None
    return {"object_selection": selection, "target_selection": analysis.selections.get("target"),
            "tracks": analysis.tracks, "height": analysis.height, "num_frames": analysis.num_frames}  # fmt: skip


def action_base_rates(primitives: list[str | None]) -> np.ndarray:
    """How often each primitive is the label among the workspace's labelled clips (add-one smoothed; uniform without
    labels): the base rate the trajectory prior is multiplied by, so that what the path cannot tell apart (put or
    move, push or pull) goes to the more frequent action, not to the first in :data:`schema.PRIMITIVES`.

    >>> action_base_rates(["put", "put", None]).round(3).tolist()[:4]
    [0.083, 0.083, 0.083, 0.25]
    """
    counts = np.ones(len(schema.PRIMITIVES))
    for primitive in primitives:
        if primitive in schema.PRIMITIVES:
            counts[schema.PRIMITIVES.index(primitive)] += 1
    return counts / counts.sum()


def _action_of(analysis: ClipAnalysis, context: ClipContext, actions: dict[str, dict] | None,
               base_rates: np.ndarray | None = None) -> dict:  # fmt: skip
    """The action proposal: ``--action``'s (source ``model``); else, where an object was selected, the trajectory
    prior's times the workspace's ``base_rates`` (:func:`action_base_rates`), normalised (source ``prior``, the
    distribution as top-k) or, for a labelled clip, the label's action scored by that distribution (source
    ``label_prior``); else the label's (source ``label``, score 1: no evidence) or none."""
    if actions is not None:
        found = actions.get(analysis.clip_id)
        if found is not None:
            return {**found, "action_source": "model"}
        return {"action": None, "action_score": None, "action_topk": None, "action_source": "none"}
    row = _prior_row(analysis)
    if row is not None:
        from v2c_data.action.head import trajectory_prior

        p = trajectory_prior(row) * (1.0 if base_rates is None else base_rates)
        p = p / p.sum()
        order = np.argsort(-p, kind="stable")
        topk = [{"action": schema.PRIMITIVES[k], "score": float(p[k])} for k in order]
        if context.primitive:
            score = float(p[schema.PRIMITIVES.index(context.primitive)])
            return {"action": context.primitive, "action_score": score, "action_topk": topk,
                    "action_source": LABEL_PRIOR_SOURCE}  # fmt: skip
        return {"action": topk[0]["action"], "action_score": topk[0]["score"], "action_topk": topk,
                "action_source": PRIOR_SOURCE}  # fmt: skip
    if context.primitive:
        topk = [{"action": context.primitive, "score": 1.0}]
        return {"action": context.primitive, "action_score": 1.0, "action_topk": topk, "action_source": "label"}
    return {"action": None, "action_score": None, "action_topk": None, "action_source": "none"}


def compose_row(analysis: ClipAnalysis, context: ClipContext, actions: dict | None, run: str, named: bool,
                base_rates: np.ndarray | None = None) -> dict:  # fmt: skip
    """The PREDICTIONS row of one analysed (and named) clip (``base_rates``: :func:`action_base_rates`)."""
    reason, detail = analysis.reason, list(analysis.detail)
    action = _action_of(analysis, context, actions, base_rates)
    object_sel, target_sel = analysis.selections.get("object"), analysis.selections.get("target")
    named = named or bool((object_sel or {}).get("name_source"))  # a detector's class name names it too
    if object_sel is not None and not named and reason is None:
        reason = "no_namer" if analysis.crops else "no_video"
        detail.append("no namer given (--vlm or --namer)" if analysis.crops else "no crop to name")
    object_name = object_sel.get("name") if object_sel else None
    if object_sel is not None and named and object_name is None and reason is None:
        reason = "unnamed"
        detail.append(f"the namer's answer {object_sel.get('answer')!r} names no object")
        if object_sel.get("name_detail"):
            detail.append(object_sel["name_detail"])
    for selection in (object_sel, target_sel, *analysis.candidates):
        if selection is not None:
            selection.pop("name_detail", None)
    if action["action"] is None and reason is None:
        reason = "no_action"
        detail.append("no action: give --action, or the clip has no label primitive")
    command = preposition = target = None
    if action["action"] and object_name:
        target_name = target_sel.get("name") if target_sel else None
        same = action["action"] == context.primitive
        from v2c_data import commands  # the label grammar: only when a namer named objects

        composed = commands.from_fields(action["action"], object_name, context.preposition if same else None,
                                        target_name)  # fmt: skip
        command, preposition, target = composed.text, composed.preposition, composed.target
    if command is not None:
        status = "ok" if reason is None else "partial"
    else:
        status = "partial" if object_sel is not None else "failed"
    return {
        "clip_id": analysis.clip_id,
        "run": run,
        "status": status,
        "reason": reason,
        "detail": "; ".join(detail) or None,
        "num_frames": analysis.num_frames,
        "width": analysis.width,
        "height": analysis.height,
        "keyframes": analysis.keyframes,
        "tracks": analysis.tracks,
        "object_selection": object_sel,
        "target_selection": target_sel,
        "candidates": analysis.candidates,
        **action,
        "object": object_name,
        "preposition": preposition,
        "target": target,
        "command": command,
    }


NAMER_SOURCES = {"clip": "clip", "learned": "learned", "imagenet": "imagenet"}  # Namer.settings()["kind"] -> source


def _proposals(namer, crops: list) -> list:
    """The namer's :class:`~v2c_data.pipeline.names.Proposal` per crop (answers of namers without scores
    normalised, their source from their settings' kind: ``vlm`` unless it says otherwise)."""
    from v2c_data.pipeline.names import Proposal

    if hasattr(namer, "propose"):
        return namer.propose(crops)
    from v2c_data.objects import normalize

    source = NAMER_SOURCES.get(str((namer.settings() or {}).get("kind")), "vlm")
    return [Proposal(answer, normalize(answer).name, None, source) for answer in namer.name_crops(crops)]


def _name_fields(proposal) -> dict:
    from v2c_data.objects import object_set_of

    return {"answer": proposal.answer, "name": proposal.name,
            "name_set": object_set_of(proposal.name) if proposal.name else None, "score": proposal.score,
            "name_source": proposal.source, "name_detail": proposal.detail}  # fmt: skip


def name_analyses(analyses: list[ClipAnalysis], namer) -> None:
    """Fill ``answer``/``name``/``name_set``/``score``/``name_source`` of every selection with a crop, in one batched
    namer call (a name below the namer's threshold: answer ``unknown``, no name)."""
    if namer is None:
        return
    keys = [(a, key) for a in analyses for key in a.crops]
    proposals = _proposals(namer, [a.crops[key] for a, key in keys]) if keys else []
    for (analysis, key), proposal in zip(keys, proposals, strict=True):
        names = _name_fields(proposal)
        if key in ("object", "target") and analysis.selections.get(key) is not None:
            analysis.selections[key].update(names)
        elif key.startswith("c"):
            position = int(key[1:])
            analysis.candidates[position].update(names)
            selection_key = {0: "object", 1: "target"}.get(position)
            if selection_key and analysis.selections.get(selection_key) is not None:
                analysis.selections[selection_key].update(names)


def detector_names(analysis: ClipAnalysis) -> None:
    """Name the selections the namer left without a name (none given, or ``unknown``) by their track's detector class
    (``TRACK.label``) through the COCO / Open Images tables (:func:`v2c_data.pipeline.names.detector_name`); the
    score is the track's mean box confidence (the detector's, not calibrated as a name)."""
    from v2c_data.pipeline.names import Proposal, detector_name

    labels = {t.get("track_id"): t for t in analysis.tracks if t.get("label")}
    if not labels:
        return
    for selection in (analysis.selections.get("object"), analysis.selections.get("target"), *analysis.candidates):
        if selection is None or selection.get("name") or selection.get("track_id") not in labels:
            continue
        track = labels[selection["track_id"]]
        name, source = detector_name(track["label"])
        if name is None:
            continue
        scores = [float(v) for v in track.get("score") or [] if v is not None]
        before = selection.get("answer")
        fields = _name_fields(Proposal(track["label"], name, float(np.mean(scores)) if scores else None, source))
        if before:  # what the namer said stays in the detail
            fields["name_detail"] = f"{selection.get('name_source')}: {before}"
        selection.update(fields)


# ---- the run ---------------------------------------------------------------------------------------
CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def _load_actions(spec: str, ws: Workspace, run: str) -> dict[str, dict]:
    """Action top-k per clip from ``--action``: a ``v2c test-action`` Parquet, or a TSM checkpoint, which is
    first run over every labelled-or-not split of the workspace into ``predictions/RUN.actions.parquet``
    (resumable, like ``v2c test-action WS``)."""
    path = Path(spec)
    if path.suffix in CHECKPOINT_SUFFIXES:
        from v2c_data.action.test import run_action_test  # torch: only when a checkpoint is given

        present = set(ws.load_clips()["split"].to_pylist()) - {"excluded"}
        path = RunPaths.of(ws, run).actions
        splits = tuple(s for s in (*schema.EXPORT_SPLITS, "unlabelled") if s in present)
        run_action_test(spec, ws.root, out=path, splits=splits, workers=min(4, os.cpu_count() or 1))
    if path.suffix == ".parquet":
        table = read_parquet(path, schema.ACTION_PREDICTIONS)
        return {
            row["clip_id"]: {k: row[k] for k in ("action", "action_score", "action_topk")} for row in table.to_pylist()
        }
    raise PredictError(
        f"--action {spec}: expected a TSM checkpoint ({', '.join(CHECKPOINT_SUFFIXES)}, `v2c train`) or the action "
        f"predictions Parquet written by `v2c test-action` (schema ACTION_PREDICTIONS)"
    )


def _tasks(ws: Workspace, clips: pa.Table, done: set[str], run: str) -> Iterator[tuple[ClipTask, ClipContext]]:
    for row in clips.select(["clip_id", "video_path", "primitive", "preposition"]).to_pylist():
        if row["clip_id"] in done:
            continue
        video = ws.resolve_video(row)
        video = str(video) if video is not None else None
        media = ws.clip_media_dir(row["clip_id"])
        task = ClipTask(row["clip_id"], video, str(ws.media_dir), f"{media.relative_to(ws.media_dir)}/crops/{run}")
        yield task, ClipContext(row["primitive"], row["preposition"])


def _longest_first(tasks: list[ClipTask]) -> list[ClipTask]:
    """``tasks`` with the biggest videos first (a clip's work grows with its file), so that the run ends on
    small clips and no worker waits long for the last one; clips without a readable video last."""

    def size(task: ClipTask) -> int:
        try:
            return os.stat(task.video_path).st_size if task.video_path else -1
        except OSError:
            return -1

    return sorted(tasks, key=size, reverse=True)


def _executor(settings: PredictSettings):
    from v2c_data.run import Executor

    return Executor(settings.executor, settings.jobs, settings.ray_address)


def work_items(tasks: list[ClipTask], settings: PredictSettings, executor) -> list[tuple[ClipTask, PredictSettings]]:
    """The executor's items for ``tasks``: FFmpeg's decoder threads only where one local worker has the machine
    (:meth:`v2c_data.run.Executor.alone`); workers that keep every core busy (and Ray's tasks) decode on one
    thread. ``benchmarks/bench_run.py`` maps the same items."""
    from dataclasses import replace

    alone = executor.alone(len(tasks))
    return [(task if alone else replace(task, decode_threads=False), settings) for task in tasks]


def _analyses(tasks: list[ClipTask], settings: PredictSettings, stats) -> Iterable[ClipAnalysis]:
    """Stage 1 of every task on the run's executor, then the namer (a model stage) on the analyses."""
    from v2c_data.run import ModelStage, map_items

    executor = _executor(settings)
    named = settings.namer is not None and settings.namer != "none"
    models = [ModelStage("name", NameStage, (settings.namer,), settings.batch_size)] if named else []
    items = work_items(tasks, settings, executor)
    for index, result in map_items(analyse_clip, items, executor, timeout_s=settings.timeout_s, models=models,
                                   stage="analyse", stats=stats):  # fmt: skip
        yield _failed_analysis(tasks[index], result) if isinstance(result, BaseException) else result


def predict(
    workspace: str | Path,
    settings: PredictSettings = PredictSettings(),  # noqa: B008 - a frozen dataclass
    clip_ids: list[str] | None = None,
    progress: bool = True,
) -> dict:
    """Run the pipeline over the workspace's clips (or ``clip_ids``); return a report dict.

    Clips already in the run are skipped. Raises :class:`PredictError` when the run exists with other
    settings or is being written by another process.
    """
    ws = Workspace.open(workspace)
    paths = RunPaths.of(ws, settings.run)
    if settings.namer == "learned":  # the closed loop's newest namer (v2c learn), by its file
        from dataclasses import replace

        from v2c_data.learn import learned_namer_path

        settings = replace(settings, namer=f"learned:{learned_namer_path(ws)}")
    if _executor(settings).kind == "ray":  # a wrong --executor / --ray-address is refused before anything is written
        from v2c_data.run import connect_ray

        connect_ray(settings.ray_address)
    with run_lock(paths, "v2c predict"):
        return _predict_locked(ws, paths, settings, clip_ids, progress)


def _run_settings(settings: PredictSettings) -> dict:
    detector = load_detector(settings.detector)
    from v2c_data import __version__

    return {
        **settings.identity(),
        "detector_settings": detector.settings(),
        "prompt": None if settings.namer in (None, "none", "imagenet")
        or settings.namer.startswith(("clip:", "learned:")) else _prompt(),
        "v2c_version": __version__,
        "schema_version": schema.SCHEMA_VERSION,
    }


def _prompt() -> str:
    from v2c_data.pipeline.vlm import PROMPT

    return PROMPT


def _predict_locked(ws, paths: RunPaths, settings: PredictSettings, clip_ids, progress: bool) -> dict:
    run_settings = _run_settings(settings)
    try:
        # the detector's own settings define the boxes too (e.g. the motion detector's detect_size)
        start_run(paths, run_settings, [*settings.identity(), "detector_settings"])
    except RunSettingsError as err:
        raise PredictError(str(err)) from err
    actions = _load_actions(settings.action, ws, settings.run) if settings.action else None
    named = settings.namer is not None and settings.namer != "none"
    labels = not settings.detector.startswith("something-else")  # its labels are the annotators' own words
    clips = ws.load_clips()
    base_rates = action_base_rates(clips["primitive"].to_pylist())  # of the whole workspace, whatever --clip says
    if clip_ids is not None:
        unknown = sorted(set(clip_ids) - set(clips["clip_id"].to_pylist()))
        if unknown:
            raise WorkspaceError(f"{ws.clips_path}: no clips {unknown[:5]}")
        import pyarrow.compute as pc  # only here: ~0.1 s to import

        clips = clips.filter(pc.is_in(clips["clip_id"], value_set=schema.to_array(list(clip_ids), pa.string())))
    resumed = paths.table.exists() or paths.part_files()  # a new run reads no table (and pyarrow imports nothing)
    done = set(load_predictions(ws, settings.run, ["clip_id"])["clip_id"].to_pylist()) if resumed else set()
    pending = list(_tasks(ws, clips, done, settings.run))
    contexts = {task.clip_id: context for task, context in pending}
    part_number = len(paths.part_files())
    batch: list[ClipAnalysis] = []
    from v2c_data.run import RunStats, progress_bar, stage_counts

    stats = RunStats()

    def flush(last: bool = False) -> list[dict]:
        """The batch's rows, written as the next part unless they are the run's ``last`` (merged from memory)."""
        nonlocal part_number
        started = time.perf_counter()
        if labels:
            for analysis in batch:
                detector_names(analysis)
        rows = [compose_row(a, contexts[a.clip_id], actions, settings.run, named, base_rates) for a in batch]
        if rows and not last:
            write_part(paths, rows, part_number)
            part_number += 1
        stats.add("write", items=len(rows), failed=sum(r["status"] == "failed" for r in rows),
                  seconds=time.perf_counter() - started)  # fmt: skip
        batch.clear()
        return rows

    with progress_bar(progress) as bar:
        job = bar.add_task(f"predict {settings.run}", total=len(pending), counts="")
        for analysis in _analyses(_longest_first([task for task, _ in pending]), settings, stats):
            batch.append(analysis)
            if len(batch) >= settings.flush_every:
                flush()
            bar.update(job, advance=1, counts=stage_counts(stats))
        last_rows = flush(last=True)
    table = finish_run(paths, run_settings, stats.run_keys(), last_rows)  # the last rows: no part written, read back
    statuses = table["status"].to_pylist()
    reasons = [r for r in table["reason"].to_pylist() if r]
    return {
        "run": settings.run,
        "path": str(paths.table),
        "clips": table.num_rows,
        "new": len(pending),
        "skipped": len(done),
        "statuses": {s: statuses.count(s) for s in schema.PREDICTION_STATUSES if s in statuses},
        "reasons": {r: reasons.count(r) for r in sorted(set(reasons))},
    }
