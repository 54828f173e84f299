"""``v2c learn``: the closed loop. Reviewed decisions train a namer and an action model, which predict every clip.

What it reads: the journal's effective decisions (:meth:`v2c_data.review.store.ReviewStore.latest`, the one rule,
which the export uses too) whose status is ground truth (accepted, corrected, adjudicated); the crops and tracks of
a **base run** (``--base``, default the newest run that is not a learned one: ``v2c predict`` makes it); the clips'
videos. What it writes: a prediction run like any other (``WS/predictions/RUN.parquet``, default run ``learned``,
through :mod:`v2c_data.pipeline.runs`), whose ``RUN.json`` is the **model card** (journal revision, decisions used,
per-class counts, cross-validated accuracy on the reviewed set, training time), and the models in ``WS/learn/RUN/``
(``namer.npz``: ``v2c predict --namer learned`` uses it).

**Namer** (object and target): every crop is embedded by an offline pretrained image model
(:mod:`v2c_data.pipeline.embed`: EfficientNet-Lite0's ImageNet features where installed, else MobileNetV2;
:func:`~v2c_data.pipeline.embed.default_embedder`) and joined with a hue-saturation histogram.
Every reviewed crop is an example of its canonical name (a name the reviewers confirmed as new is a class from the
next training on); a name's similarity to a crop pools the cosines of its examples near the best match
(:func:`_pooled`), so a name seen in several looks (carried and as a target) keeps them all. A target crop of a
clip whose reviewed command has no target is an example of :data:`NO_TARGET`, so a target is proposed only where
it is more likely than none. The score of a class is a softmax over ``similarity / T`` plus an "unknown" logit
``b / T``; ``T`` and ``b`` are fit by leave-one-out on the reviewed crops (a crop whose name no other crop has must
come out "unknown"), so the score is calibrated: a crop unlike every class scores low. The loop starts from the base
run's zero-shot names (``v2c predict``'s ImageNet namer, a detector's class: ``name_source`` imagenet, coco,
openimages): such a name stays until the learned namer scores a name of its own higher (:func:`_zero_shot_first`).

**Action model** (the stated choice: on CPU, a head on frozen pretrained features, not a fine-tuned TSM):
:mod:`v2c_data.action.head`: where the frozen network's feature map changes between :data:`NUM_FRAMES` frames
of the clip, and the base run's object track (its path, box shape and a few numbers about it), into a
class-balanced logistic regression whose L2 strength is picked by cross-validation; its probabilities are
temperature-scaled on the cross-validated predictions. The **trajectory prior**
(:func:`v2c_data.action.head.trajectory_prior`, the method's object branch: no movement -> touch, lifted and
kept up -> pick, carried -> put or move, turned over on the way -> pour, fallen -> drop, slid -> push or pull)
is multiplied in, the head's factor flattened where it does not cover the clip (a clip unlike every reviewed
one), the two exponents picked on the cross-validated predictions (``action_prior=False``: no prior; then the
confidence is the top probability times the coverage). So the first proposals already name actions nobody has
reviewed, and the head decides what the path cannot (put or move, push or pull). ``action_score`` (the
confidence that the action is right) is the top probability of the product. Trains in seconds once the
features are cached (``WS/learn/cache/``); the first run embeds every clip. ``action_model="tsm"`` fine-tunes
the TSM instead (:func:`v2c_data.action.head.tsm_topk`: :mod:`v2c_data.action.train` on the reviewed clips,
class-balanced by repeating the rarer classes, then ``v2c test-action``'s model stage over every clip on the run
executor: a GPU, or Ray's model actors at SSv2 scale). ``action_model="label"`` copies the label primitive (no
action learning).

Deterministic for a seed: the folds, the solver and the feature order depend on nothing else.

The light readers (:func:`latest_learned_run`, :func:`model_card`, :func:`proposal_info`) import no torch;
the review queue uses them.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from v2c_data import commands, schema
from v2c_data.action.head import (
    FRAME_SIZE,
    MOTION_DIM,
    MOTION_GRID,
    NUM_FRAMES,
    ActionHead,
    frame_motion,
    sample_frames,
    track_features,
    trajectory_prior,
    trajectory_summary,
)
from v2c_data.errors import V2CError
from v2c_data.pipeline.embed import FeatureCache, LazyEmbedder
from v2c_data.pipeline.runs import RunInfo, RunPaths, list_runs, load_predictions, load_run_settings, run_info
from v2c_data.workspace import Workspace, write_json_atomic

LEARNED_KIND = "learned"
"""``RUN.json`` ``kind`` of a run written by :func:`learn`."""
DEFAULT_RUN = "learned"
TEMPERATURES = (0.02, 0.03, 0.05, 0.08, 0.12)
UNKNOWN_BIASES = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95)  # cosine similarity below which "unknown" wins
MIN_DECISIONS = 2  # reviewed clips needed before anything is learned
NO_TARGET = "(no target)"
"""The namer's class for a target crop of a clip whose reviewed command has no target (a target is proposed only
where this class does not win; its probability is the confidence that the command has no target)."""


class LearnError(V2CError, RuntimeError):
    """The loop cannot train (no base run, too few reviewed clips, a run name taken by another kind)."""


@dataclass(frozen=True)
class LearnSettings:
    """What :func:`learn` does; stored in the model card."""

    run: str = DEFAULT_RUN
    base: str | None = None  # the run whose crops and tracks are used; None: the newest run that is not learned
    embedder: str | None = None  # v2c_data.pipeline.embed spec; None: embed.default_embedder()
    action_model: str = "head"  # head | tsm | label
    action_prior: bool = True  # head only: mix in the trajectory prior (action.head.trajectory_prior)
    seed: int = 0
    folds: int = 5
    device: str | None = None
    tsm_epochs: int = 10  # action_model="tsm" only
    tsm_pretrained: str | None = None  # a torchvision resnet50 state dict for the TSM backbone
    tsm_segments: int = 8
    tsm_crop: int = 224
    executor: str = "local"
    ray_address: str | None = None


# ---- light readers (no torch) ------------------------------------------------------------------------
def is_learned(workspace: str | os.PathLike | Workspace, run: str) -> bool:
    settings = load_run_settings(workspace, run)
    return bool(settings) and settings.get("kind") == LEARNED_KIND


def latest_learned_run(workspace: str | os.PathLike | Workspace) -> RunInfo | None:
    """The newest run written by :func:`learn` (finished: its table exists), or None."""
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    learned = [info for info in list_runs(ws) if info.merged and is_learned(ws, info.name)]
    return learned[-1] if learned else None


def model_card(workspace: str | os.PathLike | Workspace, run: str) -> dict | None:
    """The model card of a learned run (its ``RUN.json``), or None for any other run."""
    settings = load_run_settings(workspace, run)
    return settings if settings and settings.get("kind") == LEARNED_KIND else None


def proposal_info(card: dict | None, prediction: dict | None, head_revision: int) -> dict | None:
    """What the review page says about who proposed a clip: the model, its scores, whether it is stale.

    >>> card = {"kind": "learned", "run": "learned", "journal_revision": 5, "decisions_used": 4}
    >>> info = proposal_info(card, {"action_score": 0.9, "object_selection": {"score": 0.5}}, 7)
    >>> info["stale"], info["label"]
    (True, 'learned model (run learned, trained on 4 decisions at journal revision 5; 2 revisions older than now)')
    """
    if card is None or prediction is None:
        return None
    revision = int(card.get("journal_revision") or 0)
    behind = max(0, head_revision - revision)
    label = (f"learned model (run {card.get('run')}, trained on {card.get('decisions_used')} decisions at journal "
             f"revision {revision}")  # fmt: skip
    label += f"; {behind} revision{'s' if behind != 1 else ''} older than now)" if behind else "; up to date)"

    def score(selection: dict | None) -> float | None:
        value = (selection or {}).get("score")
        return None if value is None or (isinstance(value, float) and math.isnan(value)) else round(float(value), 3)

    action_score = prediction.get("action_score")
    return {
        "kind": LEARNED_KIND,
        "run": card.get("run"),
        "journal_revision": revision,
        "head_revision": head_revision,
        "stale": behind > 0,
        "label": label,
        "action_score": None if action_score is None else round(float(action_score), 3),
        "object_score": score(prediction.get("object_selection")),
        "target_score": score(prediction.get("target_selection")),
        "action_model": (card.get("action_model") or {}).get("kind"),
        "embedder": (card.get("namer") or {}).get("embedder"),
    }


def proposal_confidence(action_score, object_score, target_score, has_command=None, target_used=None) -> np.ndarray:
    """The confidence of a whole proposed command: the product of the scores it has (NaN: none); 0 where the
    proposal has no command at all (it needs a correction for sure, so the uncertainty order shows it first).

    Vectorised over numpy arrays (NaN where a part has no score; a missing name score counts as 1). The target's
    name score counts only where the command names the target (``target_used``; the grammar drops a target the
    action takes none of, and an ``unknown`` target is no part of the command); None: wherever it has a score.

    >>> proposal_confidence(np.array([0.5, np.nan, 0.9]), np.array([0.5, 0.9, np.nan]), np.full(3, np.nan),
    ...                     np.array([True, True, False])).tolist()
    [0.25, nan, 0.0]
    >>> proposal_confidence(np.array([0.5, 0.5]), np.array([0.8, 0.8]), np.array([0.5, 0.5]),
    ...                     target_used=np.array([True, False])).tolist()
    [0.2, 0.4]
    """
    action = np.asarray(action_score, float)
    names = np.ones_like(action)
    target = np.asarray(target_score, float)
    if target_used is not None:
        target = np.where(np.asarray(target_used, bool), target, np.nan)
    for part in (np.asarray(object_score, float), target):
        names = names * np.where(np.isnan(part), 1.0, part)
    confidence = action * names
    if has_command is not None:
        confidence = np.where(np.asarray(has_command, bool) | np.isnan(action), confidence, 0.0)
    return confidence


def summary_lines(card: dict) -> list[str]:
    """What ``v2c learn`` prints about a model card."""
    namer, action = card.get("namer") or {}, card.get("action_model") or {}

    def pct(value) -> str:
        return "n/a" if value is None else f"{100 * value:.0f}%"

    return [
        f"run {card['run']}: {card['clips']} clips predicted from {card['decisions_used']} reviewed clips "
        f"(journal revision {card['journal_revision']}, base run {card['base_run']}) in "
        f"{card['training_seconds']:.1f} s",
        f"namer: {len(namer.get('classes') or {})} names from {namer.get('crops', 0)} crops ({namer.get('embedder')}); "
        f"leave-one-out accuracy {pct(namer.get('loo_accuracy'))}",
        f"action model: {action.get('kind')}, {len(action.get('classes') or {})} actions; cross-validated accuracy "
        f"{pct(action.get('cv_accuracy'))}",
        f"whole command, cross-validated: {pct(card.get('command_cv_accuracy'))}",
    ]


# ---- the reviewed set ----------------------------------------------------------------------------------
@dataclass
class Reviewed:
    """The ground-truth decisions used for training, and the journal revision they were read at."""

    revision: int
    decisions: dict[str, dict]  # clip_id -> {action, object, preposition, target, command, status}
    by_status: dict[str, int]


def reviewed_decisions(ws: Workspace) -> Reviewed:
    """Effective ground-truth decisions of the journal (:meth:`ReviewStore.latest`, the one effective-decision
    rule: an adjudication wins), as of the head revision read first (later rows are left for the next training)."""
    from v2c_data.review.store import GROUND_TRUTH_STATUSES, ReviewStore

    if not ws.review_db_path.exists():
        return Reviewed(0, {}, {})
    with ReviewStore(ws.review_db_path) as store:
        revision = store.head_revision()
        latest = store.latest().to_pylist()
    decisions = {}
    for row in latest:
        if row["revision"] <= revision and row["status"] in GROUND_TRUTH_STATUSES and row["action"] and row["object"]:
            decisions[row["clip_id"]] = {k: row[k] for k in ("action", "object", "preposition", "target", "command",
                                                              "status", "revision")}  # fmt: skip
    return Reviewed(revision, decisions, dict(Counter(d["status"] for d in decisions.values())))


def base_run(ws: Workspace, name: str | None) -> str:
    """The run whose crops and tracks :func:`learn` uses (``name``, or the newest run not written by learn)."""
    if name is not None:
        if run_info(ws, name) is None:
            raise LearnError(f"--base {name}: no such run in {ws.predictions_dir}")
        return name
    candidates = [info.name for info in list_runs(ws) if not is_learned(ws, info.name)]
    if not candidates:
        raise LearnError(f"{ws.root}: no prediction run to take crops from: run `v2c predict {ws.root}` first")
    return candidates[-1]


# ---- features (cached) -----------------------------------------------------------------------------------
def _read_rgb(path: Path) -> np.ndarray | None:
    import cv2

    image = cv2.imread(str(path))
    return None if image is None else np.ascontiguousarray(image[..., ::-1])


HUE_BINS, SATURATION_BINS = 18, 4


def colour_histogram(image_rgb: np.ndarray) -> np.ndarray:
    """Hue x saturation histogram of an RGB crop, square-rooted and L2-normalised (:data:`HUE_BINS` x
    :data:`SATURATION_BINS`): the colour an ImageNet embedding is built to ignore, and a namer needs."""
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1], None, [HUE_BINS, SATURATION_BINS], [0, 180, 0, 256]).flatten()
    hist = np.sqrt(hist / max(float(hist.sum()), 1.0))
    return (hist / max(float(np.linalg.norm(hist)), 1e-12)).astype(np.float32)


def namer_vectors(embeddings: np.ndarray, histograms: np.ndarray) -> np.ndarray:
    """The namer's unit vectors: the embedding and the colour histogram, each unit length, with equal weight."""
    x = np.concatenate([embeddings, histograms], axis=1) / np.sqrt(2.0)
    return x.astype(np.float32)


def crop_features(ws: Workspace, embedder: LazyEmbedder, crop_paths: list[str | None]) -> np.ndarray:
    """:func:`namer_vectors` of crops (paths relative to WS/media), embeddings cached; NaN rows where a crop
    is missing or unreadable."""
    cache = FeatureCache(ws.root / "learn" / "cache", "crops", embedder.key)
    embeddings: list[np.ndarray | None] = [None] * len(crop_paths)
    histograms = np.full((len(crop_paths), HUE_BINS * SATURATION_BINS), np.nan, np.float32)
    todo: list[tuple[int, str, np.ndarray]] = []
    for i, rel in enumerate(crop_paths):
        path = ws.media_dir / rel if rel else None
        if path is None or not path.is_file():
            continue
        image = _read_rgb(path)
        if image is None or min(image.shape[:2]) < 2:
            continue
        histograms[i] = colour_histogram(image)
        key = FeatureCache.key(path, ws.root)
        found = cache.get(key)
        if found is not None:
            embeddings[i] = found
        else:
            todo.append((i, key, image))
    if todo:
        vectors = embedder.get().embed([image for _, _, image in todo])
        for (i, key, _), vector in zip(todo, vectors, strict=True):
            embeddings[i] = vector
            cache.put(key, vector)
        cache.save()
    dim = next((len(e) for e in embeddings if e is not None), None)
    if dim is None:
        return np.full((len(crop_paths), 1 + HUE_BINS * SATURATION_BINS), np.nan, np.float32)
    stacked = np.stack([e if e is not None else np.full(dim, np.nan, np.float32) for e in embeddings])
    return namer_vectors(stacked, histograms)


def clip_features(ws: Workspace, embedder: LazyEmbedder, videos: list[Path | None]) -> np.ndarray:
    """Frozen-network motion features of each clip's video (:data:`MOTION_DIM`; NaN rows where the video cannot
    be read), cached per video file."""
    key_extra = f":{NUM_FRAMES}:{FRAME_SIZE}:{MOTION_GRID}:motion"
    cache = FeatureCache(ws.root / "learn" / "cache", "clips", embedder.key + key_extra)
    out = np.full((len(videos), MOTION_DIM), np.nan, np.float32)
    for i, path in enumerate(videos):
        if path is None or not path.is_file():
            continue
        key = FeatureCache.key(path, ws.root)
        found = cache.get(key)
        if found is None:
            frames = sample_frames(path, NUM_FRAMES)
            if frames is None:
                continue
            model = embedder.get()
            features_module = getattr(getattr(model, "module", None), "features", None)
            if features_module is None:
                raise LearnError(f"embedder {model.name}: the action head needs a convolutional feature map "
                                 "(the default mobilenetv2 or a torchvision backbone)")  # fmt: skip
            found = frame_motion(features_module, frames, model.device, model.mean, model.std)
            cache.put(key, found)
        out[i] = found
    cache.save()
    return out


# ---- the namer ---------------------------------------------------------------------------------------------
KERNEL = 0.05  # the namer's pooling temperature over a name's crops (small: near the best-matching crop)


def _pooled(sims: np.ndarray, members: np.ndarray) -> np.ndarray:
    """Per row and class, ``KERNEL * log mean_i exp(cos_i / KERNEL)`` over the class's crops (``members``: a
    (N, C) 0/1 matrix; -inf where a class has none). Cosines are at most 1, so ``exp`` is shifted by 1."""
    weights = np.exp((sims - 1.0) / KERNEL) @ members
    counts = members.sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        pooled = 1.0 + KERNEL * np.log(weights / counts)
    return np.where(counts > 0, pooled, -np.inf)


@dataclass
class PrototypeNamer:
    """Every reviewed crop is an example of its canonical name; a name's similarity to a crop pools the cosines of
    its examples (:func:`_pooled`, near the best match, so a name with several looks keeps them all), then a
    softmax with an "unknown" logit (see the module docstring)."""

    names: list[str]
    prototypes: np.ndarray  # (N, D) unit rows: the examples
    temperature: float
    unknown_bias: float
    counts: dict[str, int] = field(default_factory=dict)
    example_class: np.ndarray | None = None  # (N,) index into names of each example

    def _members(self) -> np.ndarray:
        classes = np.arange(len(self.prototypes)) if self.example_class is None else self.example_class
        return (np.asarray(classes)[:, None] == np.arange(len(self.names))[None, :]).astype(np.float64)

    @classmethod
    def fit(cls, x: np.ndarray, labels: list[str]) -> tuple[PrototypeNamer, dict]:
        """Fit on unit rows ``x`` with ``labels``; return the namer and its leave-one-out report."""
        names = sorted(set(labels))
        counts = Counter(labels)
        y = np.array([names.index(label) for label in labels])
        members = (y[:, None] == np.arange(len(names))[None, :]).astype(np.float64)
        gram = (x @ x.T).astype(np.float64)
        np.fill_diagonal(gram, -np.inf)  # leave-one-out: a crop is never its own example
        weights = np.exp((gram - 1.0) / KERNEL) @ members
        loo_counts = members.sum(0)[None, :] - members
        with np.errstate(divide="ignore", invalid="ignore"):
            sims = np.where(loo_counts > 0, 1.0 + KERNEL * np.log(weights / loo_counts), -np.inf)
        alone = np.array([counts[label] == 1 for label in labels])
        best = (np.inf, TEMPERATURES[0], UNKNOWN_BIASES[0])
        for temperature in TEMPERATURES:
            for bias in UNKNOWN_BIASES:
                logits = np.concatenate([sims, np.full((len(x), 1), bias)], axis=1) / temperature
                logits -= logits.max(1, keepdims=True)
                logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
                target = np.where(alone, len(names), y)
                nll = -float(logp[np.arange(len(x)), target].mean())
                if nll < best[0] - 1e-12:
                    best = (nll, temperature, bias)
        _, temperature, bias = best
        namer = cls(names, x.astype(np.float32), float(temperature), float(bias), dict(sorted(counts.items())),
                    y.astype(np.int32))  # fmt: skip
        loo_pred = np.argmax(sims, axis=1)
        correct = (loo_pred == y) & ~alone
        report = {"loo_accuracy": round(float(correct.mean()), 4) if len(x) else None,
                  "loo_accuracy_seen": round(float(correct[~alone].mean()), 4) if (~alone).any() else None,
                  "loo_predictions": [names[p] if np.isfinite(sims[i, p]) else None for i, p in enumerate(loo_pred)],
                  "temperature": float(temperature), "unknown_bias": float(bias), "kernel": KERNEL,
                  "loo_nll": round(best[0], 4)}  # fmt: skip
        return namer, report

    def scores(self, x: np.ndarray) -> np.ndarray:
        """``(N, C + 1)`` probabilities of every name and of "unknown" (last column)."""
        sims = _pooled((x @ self.prototypes.T).astype(np.float64), self._members())
        logits = np.concatenate([sims, np.full((len(x), 1), self.unknown_bias)], axis=1) / self.temperature
        logits -= logits.max(1, keepdims=True)
        p = np.exp(logits)
        return p / p.sum(1, keepdims=True)

    def predict(self, x: np.ndarray, exclude: tuple[str, ...] = ()) -> tuple[list[str | None], np.ndarray]:
        """The best name per row (None for NaN rows; never one of ``exclude``) and its calibrated probability
        (NaN for NaN rows)."""
        names: list[str | None] = [None] * len(x)
        score = np.full(len(x), np.nan)
        ok = ~np.isnan(x).any(1)
        allowed = np.array([n not in exclude for n in self.names], bool)
        if ok.any() and allowed.any():
            p = self.scores(x[ok])
            best = np.where(allowed, p[:, :-1], -1.0).argmax(1)
            for j, i in enumerate(np.flatnonzero(ok)):
                names[i] = self.names[best[j]]
                score[i] = float(p[j, best[j]])
        return names, score

    def save(self, path: Path, embedder_spec: str | None) -> None:
        from v2c_data.workspace import atomic_path

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, names=np.asarray(self.names), prototypes=self.prototypes,
                     example_class=np.asarray(self._members().argmax(1), np.int32),
                     temperature=self.temperature, unknown_bias=self.unknown_bias,
                     embedder=np.asarray(embedder_spec or ""))  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> tuple[PrototypeNamer, str | None]:
        try:
            with np.load(path, allow_pickle=False) as data:
                namer = cls([str(n) for n in data["names"]], data["prototypes"], float(data["temperature"]),
                            float(data["unknown_bias"]), example_class=data["example_class"])  # fmt: skip
                spec = str(data["embedder"]) or None
        except (OSError, ValueError, KeyError) as err:
            raise LearnError(f"{path}: not a learned namer ({err})") from err
        return namer, spec


class LearnedNamer:
    """A :class:`~v2c_data.pipeline.vlm.Namer` from a learned ``namer.npz`` (``v2c predict --namer learned``)."""

    def __init__(self, path: str | os.PathLike, device: str | None = None):
        self.path = Path(path)
        self.namer, self.embedder_spec = PrototypeNamer.load(self.path)
        self.device = device
        self._embedder = None

    def settings(self) -> dict:
        return {"kind": "learned", "model": str(self.path), "embedder": self.embedder_spec,
                "classes": len(self.namer.names)}  # fmt: skip

    def propose(self, crops_bgr: list[np.ndarray]) -> list:
        """A :class:`~v2c_data.pipeline.names.Proposal` per crop: the best name and its calibrated probability (no
        name where the best is :data:`NO_TARGET`)."""
        from v2c_data.pipeline.embed import load_embedder
        from v2c_data.pipeline.names import UNKNOWN, Proposal

        if not crops_bgr:
            return []
        if self._embedder is None:
            self._embedder = load_embedder(self.embedder_spec, self.device)
        images = [np.ascontiguousarray(c[..., ::-1]) for c in crops_bgr]
        x = namer_vectors(self._embedder.embed(images), np.stack([colour_histogram(i) for i in images]))
        names, scores = self.namer.predict(x)
        return [Proposal(UNKNOWN if n is None else "", None, None if n is None else float(s), "learned")
                if n in (None, NO_TARGET) else Proposal(n, n, float(s), "learned")
                for n, s in zip(names, scores, strict=True)]  # fmt: skip

    def name_crops(self, crops_bgr: list[np.ndarray]) -> list[str]:
        return ["" if p.name is None else p.name for p in self.propose(crops_bgr)]


def learned_namer_path(workspace: str | os.PathLike | Workspace, run: str | None = None) -> Path:
    """``WS/learn/RUN/namer.npz`` of ``run`` or of the newest learned run; :class:`LearnError` when none."""
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    if run is None:
        newest = latest_learned_run(ws)
        if newest is None:
            raise LearnError(f"{ws.root}: no learned model yet: run `v2c learn {ws.root}` after reviewing some clips")
        run = newest.name
    path = ws.root / "learn" / run / "namer.npz"
    if not path.is_file():
        raise LearnError(f"{path}: the learned run {run!r} has no namer file")
    return path


# ---- learn ------------------------------------------------------------------------------------------------
def _clean(x: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(x), 0.0, x)


def _compose(action: str | None, object_name: str | None, target_name: str | None, primitive: str | None,
             template_preposition: str | None) -> commands.Command | None:  # fmt: skip
    """The grammar's command, with predict's preposition policy (the template's when the action is the label's)."""
    if not action or not object_name:
        return None
    preposition = template_preposition if action == primitive else None
    try:
        return commands.from_fields(action, object_name, preposition, target_name)
    except commands.CommandError:
        return commands.from_fields(action, object_name)


def learn(workspace: str | os.PathLike | Workspace, settings: LearnSettings = LearnSettings(),
          progress: bool = False) -> dict:  # fmt: skip
    """Train the namer and the action model on the reviewed clips, predict every clip, write the run.

    Returns the model card (also ``RUN.json``). :class:`LearnError` when there is nothing to learn from.
    """
    started = time.perf_counter()
    ws = workspace if isinstance(workspace, Workspace) else Workspace.open(workspace)
    paths = RunPaths.of(ws, settings.run)
    existing = load_run_settings(ws, settings.run)
    if existing is not None and existing.get("kind") != LEARNED_KIND:
        raise LearnError(f"run {settings.run!r} exists and was not written by v2c learn: pick another --run")
    if settings.action_model not in ("head", "tsm", "label"):
        raise LearnError(f"action model {settings.action_model!r}: expected head, tsm or label")
    reviewed = reviewed_decisions(ws)
    if len(reviewed.decisions) < MIN_DECISIONS:
        raise LearnError(f"{ws.review_db_path}: {len(reviewed.decisions)} reviewed clips (accepted, corrected or "
                         f"adjudicated); at least {MIN_DECISIONS} are needed to learn")  # fmt: skip
    base = base_run(ws, settings.base)
    clips = ws.load_clips().sort_by("clip_id").to_pylist()
    base_rows = {row["clip_id"]: row for row in load_predictions(ws, base).to_pylist()}
    ids = [c["clip_id"] for c in clips]
    from v2c_data.pipeline.embed import default_embedder

    embedder = LazyEmbedder(settings.embedder or default_embedder(), settings.device)

    # namer: object and target crops of every clip, labelled where reviewed
    def crop(clip_id: str, role: str) -> str | None:
        selection = (base_rows.get(clip_id) or {}).get(f"{role}_selection")
        return (selection or {}).get("crop_path")

    object_x = crop_features(ws, embedder, [crop(c, "object") for c in ids])
    target_x = crop_features(ws, embedder, [crop(c, "target") for c in ids])
    rows_x, labels, where = [], [], []
    for i, clip_id in enumerate(ids):
        decision = reviewed.decisions.get(clip_id)
        if decision is None:
            continue
        if not np.isnan(object_x[i]).any():
            rows_x.append(object_x[i]), labels.append(decision["object"]), where.append((clip_id, "object"))
        if not np.isnan(target_x[i]).any():  # a target crop of a command without a target teaches NO_TARGET
            rows_x.append(target_x[i]), labels.append(decision.get("target") or NO_TARGET)
            where.append((clip_id, "target"))
    namer = namer_report = None
    if labels:
        namer, namer_report = PrototypeNamer.fit(np.stack(rows_x), labels)
    loo_names = dict(zip(where, (namer_report or {}).get("loo_predictions", []), strict=False))

    # action model
    reviewed_rows = [i for i, c in enumerate(ids) if c in reviewed.decisions]
    actions = [reviewed.decisions[ids[i]]["action"] for i in reviewed_rows]
    action_report: dict = {"kind": settings.action_model}
    topk_of: dict[str, list[tuple[str, float]]] = {}
    confidence_of: dict[str, float] = {}  # the head's confidence that a clip's top action is right
    cv_action: dict[str, str] = {}
    if settings.action_model == "head":
        video_paths = []
        for c in clips:
            resolved = ws.resolve_video(c) if c.get("video_path") else None
            video_paths.append(resolved)
        motion_x = clip_features(ws, embedder, video_paths)
        track_x = np.stack([np.concatenate([track_features(base_rows.get(c)), trajectory_summary(base_rows.get(c))])
                            for c in ids])  # fmt: skip
        x = np.concatenate([_clean(motion_x), track_x], axis=1)
        prior = np.stack([trajectory_prior(base_rows.get(c)) for c in ids]) if settings.action_prior else None
        head, report = ActionHead.fit(x[reviewed_rows], actions, settings.folds, settings.seed,
                                      prior=None if prior is None else prior[reviewed_rows])  # fmt: skip
        cv_action = dict(zip([ids[i] for i in reviewed_rows], report.pop("cv_predictions"), strict=True))
        backbone = embedder.spec or "mobilenetv2"
        action_report |= report | {"features": f"{backbone} frozen, {NUM_FRAMES} frames at {FRAME_SIZE}px: where "
                                   f"the feature map changes, a {MOTION_GRID}x{MOTION_GRID} grid per step; the base "
                                   "run's object track (path, box shape and trajectory_summary)",
                                   "balanced": "class_weight=balanced",
                                   "dims": int(x.shape[1])}
        for clip_id, ranked, confidence in zip(ids, head.predict(x, prior), head.confidence(x, prior), strict=True):
            topk_of[clip_id] = ranked
            confidence_of[clip_id] = float(confidence)
    elif settings.action_model == "tsm":
        topk_of, report = _tsm_actions(ws, settings, reviewed, ids)
        action_report |= report
    else:
        action_report["classes"] = dict(sorted(Counter(actions).items()))

    # predictions
    names_obj, score_obj = (namer.predict(object_x, exclude=(NO_TARGET,)) if namer
                            else ([None] * len(ids), np.full(len(ids), np.nan)))  # fmt: skip
    names_tgt, score_tgt = namer.predict(target_x) if namer else ([None] * len(ids), np.full(len(ids), np.nan))
    rows = []
    for i, clip in enumerate(clips):
        clip_id = clip["clip_id"]
        base_row = dict(base_rows.get(clip_id) or {"clip_id": clip_id, "tracks": [], "candidates": [],
                                                     "keyframes": []})  # fmt: skip
        rows.append(_learned_row(base_row, clip, settings, topk_of.get(clip_id), names_obj[i], score_obj[i],
                                 names_tgt[i], score_tgt[i], confidence_of.get(clip_id)))  # fmt: skip

    # cross-validated command accuracy on the reviewed set (held-out action and names)
    command_hits = []
    for clip_id, decision in reviewed.decisions.items():
        clip = next((c for c in clips if c["clip_id"] == clip_id), None)
        if clip is None:
            continue
        action = cv_action.get(clip_id) or (clip.get("primitive") if settings.action_model == "label" else None)
        if settings.action_model == "tsm":  # trained on every reviewed clip: no held-out action to score
            command_hits = []
            break
        loo_target = loo_names.get((clip_id, "target"))
        composed = _compose(action, loo_names.get((clip_id, "object")), None if loo_target == NO_TARGET else loo_target,
                            clip.get("primitive"), clip.get("preposition"))  # fmt: skip
        command_hits.append(composed is not None and composed.text == decision["command"])

    elapsed = time.perf_counter() - started
    from v2c_data import __version__

    card = {
        "kind": LEARNED_KIND,
        "run": settings.run,
        "base_run": base,
        "journal_revision": reviewed.revision,
        "decisions_used": len(reviewed.decisions),
        "decisions_by_status": reviewed.by_status,
        "namer": {
            "embedder": embedder.spec or "mobilenetv2",
            "embedder_key": embedder.key,
            "method": "every reviewed crop an example of its name (target crops of commands without a target: "
                      f"{NO_TARGET!r}), over the embedding and a hue-saturation histogram; pooled cosines, softmax "
                      "with an unknown logit, temperature and bias fit by leave-one-out",
            "crops": len(labels),
            "classes": namer.counts if namer else {},
            "zero_shot_kept": sum((r.get(f"{role}_selection") or {}).get("name_source") in ZERO_SHOT_SOURCES
                                  for r in rows for role in ("object", "target")),  # fmt: skip
            **{k: v for k, v in (namer_report or {}).items() if k != "loo_predictions"},
        },
        "action_model": action_report,
        "command_cv_accuracy": round(float(np.mean(command_hits)), 4) if command_hits else None,
        "training_seconds": round(elapsed, 2),
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "settings": asdict(settings),
        "clips": len(rows),
        "v2c_version": __version__,
        "schema_version": schema.SCHEMA_VERSION,
    }
    if namer is not None:
        namer.save(ws.root / "learn" / settings.run / "namer.npz", embedder.spec)  # the one it was trained on
    _write_run(ws, paths, rows, card)
    return card


def _learned_row(base_row: dict, clip: dict, settings: LearnSettings, ranked, object_name, object_score,
                 target_name, target_score, confidence: float | None = None) -> dict:  # fmt: skip
    """The learned run's row of a clip. ``action_score`` is the confidence that the action is right
    (:meth:`ActionHead.confidence`; the top action's probability where there is none); ``action_topk`` keeps the
    probabilities."""
    row = {**base_row, "run": settings.run}
    if settings.action_model == "label" or ranked is None:
        primitive = clip.get("primitive")
        topk = [{"action": primitive, "score": 1.0}] if primitive else None
        row |= {"action": primitive, "action_score": 1.0 if primitive else None, "action_topk": topk,
                "action_source": "label" if primitive else "none"}  # fmt: skip
    else:
        row |= {"action": ranked[0][0], "action_score": ranked[0][1] if confidence is None else confidence,
                "action_topk": [{"action": a, "score": s} for a, s in ranked[:5]], "action_source": "model"}
    for role, name, score in (("object", object_name, object_score), ("target", target_name, target_score)):
        selection = row.get(f"{role}_selection")
        if selection is None:
            continue
        if _zero_shot_first(selection, name, score):  # the base run's zero-shot name scores higher: it stays
            continue
        scored = name is not None  # NO_TARGET: no name, scored (the confidence that there is no target)
        if name == NO_TARGET:
            name = None
        known = name is not None
        row[f"{role}_selection"] = {**selection, "answer": name, "name": name,
                                    "name_set": _name_set(name) if known else None,
                                    "score": float(score) if scored else None,
                                    "name_source": "learned" if scored else None}  # fmt: skip
    object_sel, target_sel = row.get("object_selection"), row.get("target_selection")
    composed = _compose(row["action"], (object_sel or {}).get("name"), (target_sel or {}).get("name"),
                        clip.get("primitive"), clip.get("preposition"))  # fmt: skip
    row["command"] = composed.text if composed else None
    row["object"] = composed.object if composed else (object_sel or {}).get("name")
    row["preposition"] = composed.preposition if composed else None
    row["target"] = composed.target if composed else None
    if composed is not None:
        row["status"], row["reason"] = "ok", None
        row["detail"] = None
    else:
        row["status"] = "partial" if object_sel is not None else "failed"
        if row.get("reason") in (None, "no_namer", "unnamed", "no_action"):
            row["reason"] = "no_action" if not row["action"] else ("unnamed" if object_sel else row.get("reason"))
    return row


ZERO_SHOT_SOURCES = ("imagenet", "coco", "openimages")
"""Name sources of the base run that the loop starts from (``v2c predict``'s namers that need no review)."""


def _zero_shot_first(selection: dict, learned: str | None, score) -> bool:
    """Whether the base run's zero-shot name (ImageNet, a detector's class) stays instead of the learned one: where
    the learned namer has no name for the crop, or scores its own lower than the zero-shot name's calibrated score.
    So the first proposals are the zero-shot ones, and the learned namer takes over as its names come to score
    higher (an object nobody has reviewed yet keeps the name that needed no review)."""
    if selection.get("name_source") not in ZERO_SHOT_SOURCES or not selection.get("name"):
        return False
    base = selection.get("score")
    if learned is None or score is None or np.isnan(score):
        return True
    return base is not None and float(base) > float(score)


def _name_set(name: str) -> str:
    from v2c_data.objects import object_set_of

    return object_set_of(name)


def _write_run(ws: Workspace, paths: RunPaths, rows: list[dict], card: dict) -> None:
    """The learned run, whole: ``RUN.json`` (the card), then ``RUN.parquet`` replaced atomically (the previous
    model's rows are replaced, not merged with). Under the run's lock, as ``v2c predict`` writes."""
    import filelock
    import pyarrow.parquet as pq

    from v2c_data.pipeline.runs import SETTINGS_KEY
    from v2c_data.workspace import atomic_path

    paths.table.parent.mkdir(parents=True, exist_ok=True)
    table = schema.from_rows(rows, schema.PREDICTIONS, str(paths.table)).sort_by("clip_id")
    table = table.replace_schema_metadata({SETTINGS_KEY: json.dumps(card, sort_keys=True).encode()})
    try:
        with filelock.FileLock(str(paths.lock), timeout=60):
            for part in paths.part_files():
                part.unlink()
            if paths.parts.exists():
                paths.parts.rmdir()
            write_json_atomic(paths.settings, card)
            with atomic_path(paths.table) as tmp:
                pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)
    except filelock.Timeout as err:
        raise LearnError(f"{paths.table}: another process holds the run's lock") from err


def _tsm_actions(ws: Workspace, settings: LearnSettings, reviewed: Reviewed, ids: list[str]):
    """Fine-tune the TSM on the reviewed clips and run it over every clip (the GPU / Ray path)."""
    from v2c_data.action.head import tsm_topk

    actions = {clip_id: d["action"] for clip_id, d in reviewed.decisions.items()}
    return tsm_topk(ws, actions, ws.root / "learn" / settings.run, epochs=settings.tsm_epochs,
                    num_segments=settings.tsm_segments, crop_size=settings.tsm_crop,
                    pretrained=settings.tsm_pretrained, device=settings.device, seed=settings.seed,
                    executor=settings.executor, ray_address=settings.ray_address)  # fmt: skip


# ---- retraining in the background (v2c review --learn-every N) -------------------------------------------------
class BackgroundLearner:
    """Retrains after every ``every`` new journal rows, in a child process (``v2c learn``), one training at a time.

    :meth:`notice` is called after a save has returned (never inside one) with the journal's head revision; it
    only compares numbers and may start a thread that runs ``python -m v2c_data.cli learn WS`` and waits for it.
    The child reads the journal on its own connection (WAL: it never blocks a save, and takes no write lock),
    so saves go on while it trains. When it ends, ``on_done(card)`` is called (the app re-ranks its queue);
    a failure is logged, kept in :meth:`status` for the page, and is not fatal: the next notice tries again.
    """

    def __init__(self, ws: Workspace, every: int, settings: LearnSettings = LearnSettings(), *, on_done=None,
                 head_revision=None, timeout_s: float | None = 1800.0):  # fmt: skip
        import logging
        import threading

        if every < 1:
            raise LearnError(f"--learn-every must be at least 1, got {every}")
        self.ws = ws
        self.every = every
        self.settings = settings
        self.on_done = on_done
        self.head_revision = head_revision  # callable: the journal's head now (to retrain again after a long one)
        self.timeout_s = timeout_s
        self.log = logging.getLogger("v2c.learn")
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        newest = model_card(ws, settings.run)
        self.trained_revision = int((newest or {}).get("journal_revision") or 0)  # revision the last start saw
        self.state = "idle"  # idle | training | failed
        self.message: str | None = None
        self.runs = 0
        self.failures = 0

    def _command(self) -> list[str]:
        import sys

        s = self.settings
        command = [sys.executable, "-m", "v2c_data.cli", "learn", str(self.ws.root), "--run", s.run,
                   "--action-model", s.action_model, "--seed", str(s.seed),
                   "--action-prior" if s.action_prior else "--no-action-prior"]  # fmt: skip
        for flag, value in (("--base", s.base), ("--embedder", s.embedder), ("--device", s.device)):
            if value:
                command += [flag, value]
        return command

    def notice(self, head_revision: int) -> bool:
        """The journal is at ``head_revision``: start a training when ``every`` rows came since the last one
        started and none is running. Returns whether one was started."""
        import threading

        with self._lock:
            if self.state == "training" or head_revision - self.trained_revision < self.every:
                return False
            self.state, self.message = "training", f"training on the journal at revision {head_revision}"
            self.trained_revision = head_revision
            self._thread = threading.Thread(target=self._train, name="v2c-learn", daemon=True)
            self._thread.start()
            return True

    def _train(self) -> None:
        import subprocess

        started = time.perf_counter()
        try:
            done = subprocess.run(self._command(), capture_output=True, text=True, timeout=self.timeout_s,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
            failed = done.returncode != 0
            why = (done.stderr or done.stdout or "").strip().splitlines()[-1:] if failed else []
        except (OSError, subprocess.SubprocessError) as err:
            failed, why = True, [f"{type(err).__name__}: {err}"]
        seconds = time.perf_counter() - started
        card = None if failed else model_card(self.ws, self.settings.run)
        with self._lock:
            self.runs += 1
            if failed or card is None:
                self.failures += 1
                self.state = "failed"
                self.message = f"retraining failed after {seconds:.0f} s: {(why or ['no model card written'])[0]}"
                self.log.warning("v2c learn (background) failed: %s", self.message)
            else:
                self.state = "idle"
                self.message = (f"model retrained on {card.get('decisions_used')} decisions (journal revision "
                                f"{card.get('journal_revision')}) in {seconds:.0f} s; queue re-ranked")  # fmt: skip
                self.log.info("v2c learn (background): %s", self.message)
        if card is not None and self.on_done is not None:
            try:
                self.on_done(card)
            except Exception as err:  # noqa: BLE001 - the loop must not take the app down
                with self._lock:
                    self.state, self.message = "failed", f"re-ranking after retraining failed: {err}"
                self.log.warning("v2c learn (background): %s", self.message)
        if self.head_revision is not None and card is not None:
            self.notice(int(self.head_revision()))  # decisions that came while it trained

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for a training in progress (tests, shutdown); True when none is running afterwards."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout)
        return self.state != "training"

    def status(self) -> dict:
        """For the page: ``state`` (idle | training | failed), ``message``, ``every``, ``trained_revision``."""
        with self._lock:
            return {"state": self.state, "message": self.message, "every": self.every, "runs": self.runs,
                    "trained_revision": self.trained_revision, "failures": self.failures}  # fmt: skip
