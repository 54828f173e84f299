"""The learned action model of the closed loop (``v2c learn``): a class-balanced head on frozen pretrained features.

On CPU at the sample's size this replaces fine-tuning the TSM (the stated choice of :mod:`v2c_data.learn`): per
clip, :data:`NUM_FRAMES` frames go through a frozen pretrained network (:mod:`v2c_data.pipeline.embed`, ImageNet
EfficientNet-Lite0 or MobileNetV2: ``default_embedder``) and the features say **where** its feature map changes
between consecutive frames (a :data:`MOTION_GRID` x :data:`MOTION_GRID` grid per step, in time order, normalised to
sum 1); the base run's selected object track adds its path, box shape and :func:`trajectory_summary`.
:class:`ActionHead` is a multinomial logistic regression on them, standardised, class-balanced
(``class_weight="balanced"``: every class weighs the same in the loss, the convex equivalent of class-balanced
sampling), its L2 strength picked by k-fold cross-validation; :func:`trajectory_prior` (what the object's path says,
from the method's object branch) is multiplied in, so the first proposals already name actions nobody has reviewed
yet, and the head takes over as examples come in. The TSM path (fine-tuning :mod:`.train`, scoring with
:mod:`.test`, GPU or Ray model actors) is :func:`tsm_topk`.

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


def frame_motion(embedder_module, frames_rgb: np.ndarray, device: str, mean=(0.485, 0.456, 0.406),
                 std=(0.229, 0.224, 0.225)) -> np.ndarray:  # fmt: skip
    """Motion of a clip's sampled frames: where the frozen feature map changes between consecutive frames (a
    grid per step, normalised to sum 1, so it says where, not how much); ``mean``/``std``: the network's input
    normalisation (ImageNet's by default), per channel in 0-1 units."""
    import torch

    size = FRAME_SIZE
    mean = np.asarray(mean, np.float32) * 255
    std = np.asarray(std, np.float32) * 255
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


def _selected_track(prediction: dict | None) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The base run's selected object track of a prediction row: its frame indices, its boxes (x1, y1, x2, y2) and
    the frame height; None when no object was selected or its track is missing or empty."""
    selection = (prediction or {}).get("object_selection")
    if not selection:
        return None
    tracks = (prediction or {}).get("tracks") or []
    track = next((t for t in tracks if t.get("track_id") == selection.get("track_id")), None)
    if track is None or not track.get("frame_index"):
        return None
    height = float((prediction or {}).get("height") or 240)
    return np.asarray(track["frame_index"], float), np.asarray(track["xyxy"], float), height


def track_features(prediction: dict | None) -> np.ndarray:
    """The selected object's path (centre relative to its start, in frame heights) and box shape over time,
    at :data:`TRACK_POINTS` times; zeros and a 0 flag when the base run selected no object."""
    out = np.zeros(4 * TRACK_POINTS + 2, np.float32)
    selected = _selected_track(prediction)
    if selected is None:
        return out
    frames, boxes, height = selected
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


SUMMARY_POINTS = 16  # times at which the selected track is read for the summary and the prior
SUMMARY_NAMES = ("reach", "dx", "dy", "lift", "fall", "arc", "tilt")


def trajectory_summary(prediction: dict | None) -> np.ndarray:
    """A few numbers about the selected object's path, in frame heights (zeros without a track):

    ``reach`` (the farthest it got from where it started), ``dx`` and ``dy`` (where it ended, ``dy`` positive
    downwards), ``lift`` (how far above its start it got), ``fall`` (how far below its start), ``arc`` (how far above
    both its start and its end: carried over something), ``tilt`` (how much narrower its box got than at the start, a
    log ratio: a box turned on its side, as in pouring). These are what :func:`trajectory_prior` reads, and the action
    head gets them as features too.
    """
    out = np.zeros(len(SUMMARY_NAMES), np.float32)
    selected = _selected_track(prediction)
    if selected is None:
        return out
    frames, boxes, height = selected
    times = np.linspace(frames.min(), frames.max(), SUMMARY_POINTS)
    x = (np.interp(times, frames, (boxes[:, 0] + boxes[:, 2]) / 2) - (boxes[0, 0] + boxes[0, 2]) / 2) / height
    y = (np.interp(times, frames, (boxes[:, 1] + boxes[:, 3]) / 2) - (boxes[0, 1] + boxes[0, 3]) / 2) / height
    w = np.maximum(np.interp(times, frames, boxes[:, 2] - boxes[:, 0]), 1.0)
    narrower = np.log(w / w[0])
    out[:] = (float(np.hypot(x, y).max()), x[-1], y[-1], max(0.0, -y.min()), max(0.0, y.max()),
              max(0.0, min(0.0, y[-1]) - y.min()), max(0.0, -narrower.min()))  # fmt: skip
    return out


def _ramp(value: float, at: float, width: float) -> float:
    """A soft threshold: 0 well below ``at``, 1 well above it, 0.5 at it."""
    return float(1.0 / (1.0 + np.exp(-(value - at) / width)))


def trajectory_prior(prediction: dict | None) -> np.ndarray:
    """What the object's path alone says about the action: a distribution over :data:`v2c_data.schema.PRIMITIVES`.

    The object branch of the method (motion trajectories of the selected object): no movement -> touch (or open,
    close: a lid moves, not the object); lifted and put down elsewhere (carried: an arc) -> put or move, and pour
    when the box turns over on the way; lifted and kept up -> pick; falling -> drop; slid along the table without
    a lift -> push or pull (which one the path does not say: that is left to the learned head). Soft thresholds
    on :func:`trajectory_summary` (fractions of the frame height), so nothing here is learned; the head corrects
    it as reviewed examples come in (:meth:`ActionHead.fit` weighs the two by cross-validation).
    """
    from v2c_data.schema import PRIMITIVES

    reach, dx, _dy, lift, fall, arc, tilt = (float(v) for v in trajectory_summary(prediction))
    moved = _ramp(reach, 0.08, 0.02)
    across = _ramp(abs(dx), 0.15, 0.03)
    groups = {
        "drop": _ramp(fall, 0.15, 0.03) * (1 - across),
        "pick": _ramp(lift, 0.15, 0.03) * (1 - across) * (1 - _ramp(fall, 0.1, 0.03)),
        "carry": across * _ramp(arc, 0.05, 0.02),
        "slide": across * (1 - _ramp(lift, 0.06, 0.02)),
    }
    total = sum(groups.values())
    if total < 1e-3:  # moved, but like nothing above: spread evenly over the moving kinds
        groups, total = {k: 1.0 for k in groups}, float(len(groups))
    poured = _ramp(tilt, 0.1, 0.03)
    p = dict.fromkeys(PRIMITIVES, 0.0)
    p["touch"], p["open"], p["close"] = 0.6 * (1 - moved), 0.2 * (1 - moved), 0.2 * (1 - moved)
    share = {k: moved * v / total for k, v in groups.items()}
    p["drop"] += share["drop"]
    p["pick"] += share["pick"]
    p["pour"] += share["carry"] * (0.1 + 0.7 * poured)
    p["put"] += share["carry"] * (0.45 - 0.35 * poured)
    p["move"] += share["carry"] * (0.45 - 0.35 * poured) + share["slide"] * 0.1
    p["push"] += share["slide"] * 0.45
    p["pull"] += share["slide"] * 0.45
    out = np.asarray([p[a] for a in PRIMITIVES]) + PRIOR_FLOOR
    return out / out.sum()


PRIOR_FLOOR = 0.01  # every action keeps a little prior probability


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


HEAD_POWERS = (0.5, 1.0, 2.0)  # the head's exponent in the product with the trajectory prior, tried on the CV
PRIOR_POWERS = (0.0, 0.5, 1.0, 2.0)  # the prior's exponent (0: the prior is not used)
HEAD_FLOOR = 1e-3  # the head's smallest probability in the product (an action it has never seen)


class ActionHead:
    """Class-balanced logistic regression on the action features (see the module docstring), with a calibrated
    confidence, and optionally a trajectory prior (:func:`trajectory_prior`) that it overrides as reviewed
    examples come in.

    The probabilities are temperature-scaled (the temperature that minimises the log-loss of the cross-validated
    predictions), and :meth:`coverage` says how near a clip's features are to a reviewed clip,
    ``exp(-max(0, d / d_ref - 1))`` with ``d`` the distance to the nearest reviewed clip (the features standardised
    as the model sees them) and ``d_ref`` the median of that distance among the reviewed clips themselves (each
    left out). A clip unlike every reviewed one (an action nobody has reviewed yet) gets a low coverage.

    Without a prior, the confidence is the top probability times the coverage. With a prior, the action's
    distribution is the product ``(c * head + (1 - c) * uniform) ** a * prior ** b``, normalised, with ``c`` the
    coverage (the head's probabilities, at least :data:`HEAD_FLOOR`, over every primitive: 0 for an action nobody
    has reviewed yet). Where the head has seen nothing like the clip, its factor is flat and the path's prior speaks
    (it knows every action, including ones nobody has reviewed yet); where the prior cannot tell actions apart
    (put and move, push and pull) the head decides; an action the path rules out (an "open" for an object that
    slid across the table) loses whatever the head says. ``a`` and ``b`` are picked by the Brier score of the
    cross-validated predictions (each fold's head and coverage from its own training clips; ``b = 0`` is among
    them), so a prior that does not fit the data is turned off. The confidence is the product's top probability.
    """

    def __init__(self, model, classes: list[str], temperature: float = 1.0, reference: np.ndarray | None = None,
                 reference_distance: float | None = None, centre: np.ndarray | None = None,
                 scale: np.ndarray | None = None, head_power: float | None = None, prior_power: float = 1.0,
                 reviewed: int = 0):  # fmt: skip
        self.model = model
        self.classes = classes
        self.temperature = temperature
        self.reference = reference  # standardised features of the reviewed clips
        self.reference_distance = reference_distance
        self.centre, self.scale = centre, scale  # the standardisation (the model's scaler's, also without a model)
        self.head_power = head_power  # a; None: fit without a prior
        self.prior_power = prior_power  # b
        self.reviewed = reviewed

    def _standardise(self, x: np.ndarray) -> np.ndarray | None:
        if self.centre is None:
            return None
        return np.clip((x - self.centre) / self.scale, -Z_CLIP, Z_CLIP)

    @staticmethod
    def _reference(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float | None]:
        """Standardisation of ``x`` (as sklearn's StandardScaler), its rows standardised, their median nearest
        distance (each left out; None with one row)."""
        centre = x.mean(0)
        scale = x.std(0)
        scale = np.where(scale > 0, scale, 1.0)
        z = np.clip((x - centre) / scale, -Z_CLIP, Z_CLIP)
        if len(x) < 2:
            return centre, scale, z, None
        d = np.linalg.norm(z[:, None, :] - z[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        return centre, scale, z, float(np.median(d.min(1)))

    @staticmethod
    def _coverage(z: np.ndarray, reference: np.ndarray, reference_distance: float | None) -> np.ndarray:
        if not reference_distance:
            return np.ones(len(z))
        d = np.linalg.norm(z[:, None, :] - reference[None, :, :], axis=2).min(1)
        return np.exp(-np.maximum(0.0, d / reference_distance - 1.0))

    @staticmethod
    def _mix(head_p: np.ndarray, coverage: np.ndarray, prior: np.ndarray, head_power: float,
             prior_power: float) -> np.ndarray:  # fmt: skip
        """``(coverage * head + (1 - coverage) * uniform) ** a * prior ** b``, normalised per row."""
        covered = coverage[:, None] * head_p + (1 - coverage[:, None]) / head_p.shape[1]
        logits = head_power * np.log(np.maximum(covered, HEAD_FLOOR)) + prior_power * np.log(prior)
        logits -= logits.max(1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(1, keepdims=True)

    @classmethod
    def fit(cls, x: np.ndarray, actions: list[str], folds: int, seed: int,
            prior: np.ndarray | None = None) -> tuple[ActionHead | None, dict]:  # fmt: skip
        """Fit on the reviewed clips' features ``x`` and ``actions``; ``prior``: their :func:`trajectory_prior`
        rows (over :data:`v2c_data.schema.PRIMITIVES`), or None for no prior."""
        from v2c_data.schema import PRIMITIVES

        classes = sorted(set(actions))
        if prior is not None and not set(classes) <= set(PRIMITIVES):
            prior = None
        y = np.array([classes.index(a) for a in actions])
        report: dict = {"classes": dict(sorted(Counter(actions).items()))}
        centre, scale, z, reference_distance = cls._reference(x)
        splits = _folds(len(y), folds, seed)
        proba = np.tile(np.eye(len(classes))[0], (len(y), 1))
        c, temperature, accuracy = None, 1.0, None
        model = None
        if len(classes) > 1:
            best = None
            for c_try in ACTION_C_GRID:
                cv = np.full((len(y), len(classes)), 1.0 / len(classes))
                for test in splits:
                    train = np.setdiff1d(np.arange(len(y)), test)
                    if len(set(y[train])) < 2:
                        if len(train):
                            cv[test] = np.eye(len(classes))[int(np.bincount(y[train]).argmax())]
                        continue
                    cv[test] = _proba(_fit_head(x[train], y[train], c_try, seed), x[test], len(classes))
                acc = float(np.mean(cv.argmax(1) == y))
                loss = float(-np.log(np.maximum(cv[np.arange(len(y)), y], 1e-12)).mean())
                if best is None or acc > best[0] + 1e-9 or (abs(acc - best[0]) <= 1e-9 and loss < best[1]):
                    best = (acc, loss, c_try, cv)
            accuracy, _, c, proba = best
            losses = [-np.log(np.maximum(_tempered(proba, t)[np.arange(len(y)), y], 1e-12)).mean()
                      for t in TEMPERATURES]  # fmt: skip
            temperature = TEMPERATURES[int(np.argmin(losses))]
            proba = _tempered(proba, temperature)
            model = _fit_head(x, y, c, seed)
        head = cls(model, classes, temperature, z, reference_distance, centre, scale, reviewed=len(y))
        cv_predictions = [classes[k] for k in proba.argmax(1)]
        if prior is not None:
            # the cross-validated mixture: each fold's head (``proba``) and coverage from its own training clips
            index = [PRIMITIVES.index(a) for a in classes]
            head_all = np.zeros((len(y), len(PRIMITIVES)))
            head_all[:, index] = proba
            coverage = np.ones(len(y))
            sizes = np.full(len(y), len(y))
            for test in splits:
                train = np.setdiff1d(np.arange(len(y)), test)
                sizes[test] = len(train)
                if len(train) == 0:
                    head_all[test] = 0.0
                    coverage[test] = 0.0
                    continue
                f_centre, f_scale, f_z, f_ref = cls._reference(x[train])
                coverage[test] = cls._coverage(np.clip((x[test] - f_centre) / f_scale, -Z_CLIP, Z_CLIP), f_z, f_ref)
                if len(set(y[train])) < 2:  # the fold's head knows one class: it says that class
                    head_all[test] = 0.0
                    head_all[test, index[int(y[train][0])]] = 1.0
            truth = np.array([PRIMITIVES.index(a) for a in actions])
            best_prior = None
            for a in HEAD_POWERS:
                for b in PRIOR_POWERS:
                    mixed = cls._mix(head_all, coverage, prior, a, b)
                    loss = float(((mixed - np.eye(len(PRIMITIVES))[truth]) ** 2).sum(1).mean())  # Brier
                    if best_prior is None or loss < best_prior[0] - 1e-12:
                        best_prior = (loss, a, b, mixed)
            _, head.head_power, head.prior_power, mixed = best_prior
            accuracy = float(np.mean(mixed.argmax(1) == truth))
            cv_predictions = [PRIMITIVES[k] for k in mixed.argmax(1)]
            prior_accuracy = float(np.mean(prior.argmax(1) == truth))
            report |= {"prior": "trajectory_prior (the object's path): product (coverage * head + (1 - coverage) "
                                "* uniform) ** a * prior ** b, a and b by the Brier score of the CV predictions",
                       "head_power": head.head_power, "prior_power": head.prior_power,
                       "prior_accuracy": round(prior_accuracy, 4), "cv_brier": round(best_prior[0], 4)}
        report |= {"cv_accuracy": None if accuracy is None else round(accuracy, 4), "C": c,
                   "cv_predictions": cv_predictions, "folds": len(splits), "temperature": round(temperature, 4),
                   "coverage_reference_distance": None if reference_distance is None else round(reference_distance, 4),
                   "confidence": "the top probability of the mixture with the trajectory prior" if prior is not None
                   else "top-1 probability (temperature fit on the CV predictions) times the coverage"}  # fmt: skip
        return head, report

    def _head_proba(self, x: np.ndarray) -> np.ndarray:
        if self.model is None:
            return np.tile(np.eye(len(self.classes))[0], (len(x), 1))
        return _tempered(_proba(self.model, x, len(self.classes)), self.temperature)

    def _mixed(self, x: np.ndarray, prior: np.ndarray) -> np.ndarray:
        from v2c_data.schema import PRIMITIVES

        head_all = np.zeros((len(x), len(PRIMITIVES)))
        head_all[:, [PRIMITIVES.index(a) for a in self.classes]] = self._head_proba(x)
        return self._mix(head_all, self.coverage(x), prior, self.head_power, self.prior_power)

    def confidence(self, x: np.ndarray, prior: np.ndarray | None = None) -> np.ndarray:
        """Per row, the confidence that the top action is right: with a prior, the mixture's top probability;
        without, the temperature-scaled top probability times :meth:`coverage` (1 with one class known)."""
        if prior is not None and self.head_power is not None:
            return self._mixed(x, prior).max(1)
        if self.model is None:
            return np.ones(len(x))
        return self._head_proba(x).max(1) * self.coverage(x)

    def coverage(self, x: np.ndarray) -> np.ndarray:
        """Per row, ``exp(-max(0, d / d_ref - 1))`` (see the class docstring); 1 without a reference."""
        if self.reference is None or not self.reference_distance:
            return np.ones(len(x))
        return self._coverage(self._standardise(x), self.reference, self.reference_distance)

    def predict(self, x: np.ndarray, prior: np.ndarray | None = None) -> list[list[tuple[str, float]]]:
        """Per row, every action with its probability, best first: the mixture with ``prior`` over every
        primitive when the head was fit with one, else the known actions' (temperature-scaled) probabilities."""
        if prior is not None and self.head_power is not None:
            from v2c_data.schema import PRIMITIVES

            p, names = self._mixed(x, prior), list(PRIMITIVES)
        else:
            p, names = self._head_proba(x), self.classes
        out = []
        for row in p:
            order = np.argsort(-row, kind="stable")
            out.append([(names[k], float(row[k])) for k in order])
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
