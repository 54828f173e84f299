"""The learned action model of the closed loop (``v2c learn``): a class-balanced head on frozen pretrained features.

On CPU at the sample's size this replaces fine-tuning the TSM (the stated choice of :mod:`v2c_data.learn`): per
clip, :data:`NUM_FRAMES` frames go through a frozen pretrained network (:mod:`v2c_data.pipeline.embed`, ImageNet
MobileNetV2 by default) and the features say **where** its feature map changes between consecutive frames (a
:data:`MOTION_GRID` x :data:`MOTION_GRID` grid per step, in time order, normalised to sum 1); the base run's
selected object track adds its path and box shape. :class:`ActionHead` is a multinomial logistic regression on
them, standardised, class-balanced (``class_weight="balanced"``: every class weighs the same in the loss, the
convex equivalent of class-balanced sampling), its L2 strength picked by k-fold cross-validation. The TSM path
(fine-tuning :mod:`.train`, scoring with :mod:`.test`, GPU or Ray model actors) is :func:`tsm_topk`.

Torch is imported only when features are computed (:func:`frame_motion`); :func:`v2c_data.learn.clip_features`
caches them per video. Like the rest of the package it imports no stage above it (the pipeline, learn).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from v2c_data.workspace import Workspace

NUM_FRAMES = 8  # frames per clip for the action features
FRAME_SIZE = 160  # px: the frozen network's input for action frames (a 5 x 5 feature map)
MOTION_GRID = 3  # the feature-change map of a step is pooled to MOTION_GRID x MOTION_GRID
ACTION_C_GRID = (0.01, 0.1, 1.0)  # L2 strengths tried (inverse), picked by cross-validation


def frame_motion(embedder_module, frames_rgb: np.ndarray, device: str) -> np.ndarray:
    """Motion of a clip's sampled frames: where the frozen feature map changes between consecutive frames (a
    grid per step, normalised to sum 1, so it says where, not how much)."""
    import torch

    size = FRAME_SIZE
    mean = np.asarray((0.485, 0.456, 0.406), np.float32) * 255
    std = np.asarray((0.229, 0.224, 0.225), np.float32) * 255
    import cv2

    batch = np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames_rgb])
    batch = ((batch.astype(np.float32) - mean) / std).transpose(0, 3, 1, 2)
    with torch.no_grad():
        tensor = torch.from_numpy(np.ascontiguousarray(batch)).to(device)
        maps = embedder_module(tensor.contiguous(memory_format=torch.channels_last)).float()  # (T, C, h, w)
        change = (maps[1:] - maps[:-1]).pow(2).mean(1, keepdim=True).sqrt()  # (T-1, 1, h, w)
        grid = torch.nn.functional.adaptive_avg_pool2d(change, MOTION_GRID).flatten(1)  # (T-1, g*g)
        grid = grid / grid.sum(1, keepdim=True).clamp_min(1e-6)  # where it changed, not how much
    return grid.flatten().cpu().numpy().astype(np.float32)


def sample_frames(path: Path, num: int) -> np.ndarray | None:
    from v2c_data.video import read_frames

    try:
        frames = read_frames(path)
    except OSError:
        return None
    if not len(frames):
        return None
    index = np.linspace(0, len(frames) - 1, num).round().astype(int)
    return np.ascontiguousarray(frames[index][..., ::-1])


MOTION_DIM = (NUM_FRAMES - 1) * MOTION_GRID * MOTION_GRID


TRACK_POINTS = NUM_FRAMES


def track_features(prediction: dict | None) -> np.ndarray:
    """The selected object's path (centre relative to its start, in frame heights) and box shape over time,
    at :data:`TRACK_POINTS` times; zeros and a 0 flag when the base run selected no object."""
    dim = 4 * TRACK_POINTS + 2
    out = np.zeros(dim, np.float32)
    selection = (prediction or {}).get("object_selection")
    tracks = (prediction or {}).get("tracks") or []
    if not selection:
        return out
    track = next((t for t in tracks if t.get("track_id") == selection.get("track_id")), None)
    if track is None or not track.get("frame_index"):
        return out
    frames = np.asarray(track["frame_index"], float)
    boxes = np.asarray(track["xyxy"], float)
    height = float((prediction or {}).get("height") or 240)
    total = float((prediction or {}).get("num_frames") or frames.max() + 1)
    times = np.linspace(0, total - 1, TRACK_POINTS)
    cx = np.interp(times, frames, (boxes[:, 0] + boxes[:, 2]) / 2)
    cy = np.interp(times, frames, (boxes[:, 1] + boxes[:, 3]) / 2)
    w = np.interp(times, frames, boxes[:, 2] - boxes[:, 0])
    h = np.interp(times, frames, boxes[:, 3] - boxes[:, 1])
    out[:TRACK_POINTS] = (cx - cx[0]) / height
    out[TRACK_POINTS : 2 * TRACK_POINTS] = (cy - cy[0]) / height
    out[2 * TRACK_POINTS : 3 * TRACK_POINTS] = np.log(np.maximum(w, 1) / max(w[0], 1))
    out[3 * TRACK_POINTS : 4 * TRACK_POINTS] = np.log(np.maximum(h, 1) / max(h[0], 1))
    out[-2] = 1.0
    out[-1] = 1.0 if (prediction or {}).get("target_selection") else 0.0
    return out


def _folds(n: int, k: int, seed: int) -> list[np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    return [order[i::k] for i in range(min(k, n))]


def _fit_head(x: np.ndarray, y: np.ndarray, c: float, seed: int):
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    model = make_pipeline(StandardScaler(), LogisticRegression(C=c, class_weight="balanced", max_iter=2000,
                                                               random_state=seed))  # fmt: skip
    model.fit(x, y)
    return model


TEMPERATURES = tuple(float(t) for t in np.geomspace(0.05, 2.0, 25))  # probability temperatures tried on the CV
Z_CLIP = 8.0  # standardised features are clipped here for the coverage distance (a near-constant feature)


def _proba(model, x: np.ndarray, num_classes: int) -> np.ndarray:
    """``predict_proba`` over all ``num_classes`` (zeros for a class the model was not trained on)."""
    out = np.zeros((len(x), num_classes))
    out[:, model.classes_.astype(int)] = model.predict_proba(x)
    return out


def _tempered(p: np.ndarray, temperature: float) -> np.ndarray:
    logits = np.log(np.maximum(p, 1e-12)) / temperature
    logits -= logits.max(1, keepdims=True)
    e = np.exp(logits)
    return e / e.sum(1, keepdims=True)


class ActionHead:
    """Class-balanced logistic regression on the action features (see the module docstring), with a calibrated
    confidence.

    The probabilities are temperature-scaled (the temperature that minimises the log-loss of the cross-validated
    predictions), and :meth:`predict` also returns each clip's **coverage**: how near its features are to a
    reviewed clip, ``exp(-max(0, d / d_ref - 1))`` with ``d`` the distance to the nearest reviewed clip (the
    features standardised as the model sees them) and ``d_ref`` the median of that distance among the reviewed
    clips themselves (each left out). A clip unlike every reviewed one (an action nobody has reviewed yet) gets a
    low coverage, so the uncertainty order shows it early, as the namer's "unknown" does for names.
    """

    def __init__(self, model, classes: list[str], temperature: float = 1.0, reference: np.ndarray | None = None,
                 reference_distance: float | None = None):  # fmt: skip
        self.model = model
        self.classes = classes
        self.temperature = temperature
        self.reference = reference  # standardised features of the reviewed clips
        self.reference_distance = reference_distance

    def _standardise(self, x: np.ndarray) -> np.ndarray | None:
        if self.model is None:
            return None
        return np.clip(self.model[0].transform(x), -Z_CLIP, Z_CLIP)

    @classmethod
    def fit(cls, x: np.ndarray, actions: list[str], folds: int, seed: int) -> tuple[ActionHead | None, dict]:
        classes = sorted(set(actions))
        y = np.array([classes.index(a) for a in actions])
        report: dict = {"classes": dict(sorted(Counter(actions).items()))}
        if len(classes) == 1:
            return cls(None, classes), {**report, "cv_accuracy": None, "cv_predictions": [classes[0]] * len(y)}
        best = None
        splits = _folds(len(y), folds, seed)
        for c in ACTION_C_GRID:
            proba = np.full((len(y), len(classes)), 1.0 / len(classes))
            for test in splits:
                train = np.setdiff1d(np.arange(len(y)), test)
                if len(set(y[train])) < 2:
                    if len(train):
                        proba[test] = np.eye(len(classes))[int(np.bincount(y[train]).argmax())]
                    continue
                proba[test] = _proba(_fit_head(x[train], y[train], c, seed), x[test], len(classes))
            accuracy = float(np.mean(proba.argmax(1) == y))
            loss = float(-np.log(np.maximum(proba[np.arange(len(y)), y], 1e-12)).mean())
            if best is None or accuracy > best[0] + 1e-9 or (abs(accuracy - best[0]) <= 1e-9 and loss < best[1]):
                best = (accuracy, loss, c, proba)
        accuracy, _, c, proba = best
        losses = [-np.log(np.maximum(_tempered(proba, t)[np.arange(len(y)), y], 1e-12)).mean() for t in TEMPERATURES]
        temperature = TEMPERATURES[int(np.argmin(losses))]
        model = _fit_head(x, y, c, seed)
        head = cls(model, classes, temperature)
        z = head._standardise(x)
        d = np.linalg.norm(z[:, None, :] - z[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        nearest = d.min(1)
        head.reference, head.reference_distance = z, float(np.median(nearest[np.isfinite(nearest)]))
        report |= {"cv_accuracy": round(accuracy, 4), "C": c, "cv_predictions": [classes[k] for k in proba.argmax(1)],
                   "folds": len(splits), "temperature": round(temperature, 4),
                   "coverage_reference_distance": round(head.reference_distance, 4),
                   "confidence": "top-1 probability (temperature fit on the CV predictions) times the coverage"}
        return head, report

    def confidence(self, x: np.ndarray) -> np.ndarray:
        """Per row, the confidence that the top action is right: its temperature-scaled probability times
        :meth:`coverage`."""
        if self.model is None:
            return np.ones(len(x))
        return _tempered(_proba(self.model, x, len(self.classes)), self.temperature).max(1) * self.coverage(x)

    def coverage(self, x: np.ndarray) -> np.ndarray:
        """Per row, ``exp(-max(0, d / d_ref - 1))`` (see the class docstring); 1 without a reference."""
        if self.reference is None or not self.reference_distance:
            return np.ones(len(x))
        z = self._standardise(x)
        d = np.linalg.norm(z[:, None, :] - self.reference[None, :, :], axis=2).min(1)
        return np.exp(-np.maximum(0.0, d / self.reference_distance - 1.0))

    def predict(self, x: np.ndarray) -> list[list[tuple[str, float]]]:
        """Per row, every known action with its (temperature-scaled) probability, best first."""
        if self.model is None:
            return [[(self.classes[0], 1.0)] for _ in range(len(x))]
        p = _tempered(_proba(self.model, x, len(self.classes)), self.temperature)
        out = []
        for row in p:
            order = np.argsort(-row, kind="stable")
            out.append([(self.classes[k], float(row[k])) for k in order])
        return out


def tsm_topk(ws: Workspace, reviewed: dict[str, str], folder: Path, *, epochs: int = 10, num_segments: int = 8,
             crop_size: int = 224, pretrained: str | None = None, device: str | None = None, seed: int = 0,
             executor: str = "local", ray_address: str | None = None) -> tuple[dict[str, list], dict]:  # fmt: skip
    """Fine-tune the TSM on the reviewed clips (``clip_id -> action``), then score every clip of the workspace.

    The reviewed clips are written as an export (``folder/export/train.parquet`` + manifest) in which the rarer
    actions are repeated up to the most frequent one's count (class-balanced sampling); :func:`.train.train_action`
    trains from scratch each time (``folder/tsm/`` is emptied first), :func:`.test.run_action_test` scores every
    split of the workspace on the run executor (``executor="ray"``: Ray Data decoding and the model in an actor
    per GPU). Returns per clip the actions with their scores, best first, and a report for the model card.
    """
    import shutil

    from v2c_data import schema
    from v2c_data.action.test import run_action_test
    from v2c_data.action.train import TrainConfig, train_action
    from v2c_data.export_format import write_manifest
    from v2c_data.workspace import write_parquet_atomic

    clips = {c["clip_id"]: c for c in ws.load_clips().to_pylist()}
    counts = Counter(reviewed.values())
    most = max(counts.values())
    rows = []
    for clip_id, action in sorted(reviewed.items()):
        clip = clips[clip_id]
        video = ws.resolve_video(clip) if clip.get("video_path") else None
        row = {"clip_id": clip_id, "video_path": str(video) if video else None, "split": "train", "action": action,
               "action_id": schema.PRIMITIVES.index(action), "object": clip.get("object"), "provenance": "reviewed"}
        rows += [row] * int(round(most / counts[action]))
    export = Path(folder) / "export"
    shutil.rmtree(export, ignore_errors=True)
    export.mkdir(parents=True)
    table = schema.from_rows(rows, schema.EXPORT, str(export / "train.parquet"))
    write_parquet_atomic(export / "train.parquet", table, schema.EXPORT)
    write_manifest(export, "learn-tsm", {"train": table.num_rows})
    run_dir = Path(folder) / "tsm"
    shutil.rmtree(run_dir, ignore_errors=True)
    config = TrainConfig(epochs=epochs, num_segments=num_segments, crop_size=crop_size, seed=seed,
                         device=device or "auto", batch_size=min(64, max(2, len(rows))), workers=0)  # fmt: skip
    trained = train_action(export, run_dir, config, pretrained=pretrained, video_root=ws.root)
    present = {c["split"] for c in clips.values()} - {"excluded"}
    splits = tuple(s for s in (*schema.EXPORT_SPLITS, "unlabelled") if s in present)
    out = Path(folder) / "tsm_actions.parquet"
    for stale in (out, *Path(folder).glob(".tsm_actions*")):
        if stale.is_dir():
            shutil.rmtree(stale, ignore_errors=True)
        else:
            stale.unlink(missing_ok=True)
    tested = run_action_test(trained.checkpoint, ws.root, out=out, splits=splits, workers=0, device=device or "auto",
                             executor=executor, ray_address=ray_address)  # fmt: skip
    from v2c_data.workspace import read_parquet

    topk = {}
    for row in read_parquet(tested.predictions_path, schema.ACTION_PREDICTIONS).to_pylist():
        topk[row["clip_id"]] = [(t["action"], float(t["score"])) for t in row["action_topk"] or []]
    report = {"classes": dict(sorted(counts.items())), "epochs": epochs, "num_segments": num_segments,
              "crop_size": crop_size, "pretrained": trained.pretrained, "checkpoint": str(trained.checkpoint),
              "balanced": "rarer actions repeated to the largest class's count", "cv_accuracy": None}  # fmt: skip
    return topk, report
