"""Team review statistics, computed from the journal: agreement between reviewers and per-reviewer
statistics, and the ``v2c agreement`` report (the rules they stand on, judgements, double review, blind
views and adjudication, are in :mod:`v2c_data.review.team`).

Everything here reads the journal (:meth:`ReviewStore.to_table`, one row per decision) and never writes it.

**Agreement** (:func:`agreement`): per reviewer pair and over all pairs, Cohen's kappa on those labels
(scikit-learn's ``cohen_kappa_score``) with a 95% percentile bootstrap interval over clips, the exact-match
rate of verdicts, object agreement (pairs where both gave a command) and target agreement (of those, pairs
where at least one named a target); overall also Krippendorff's alpha (nominal), which takes any number of
reviewers per clip, and a confusion matrix (earlier judgement in rows, later in columns).

**Per reviewer** (:func:`reviewer_stats`): clips per hour of active time (the gaps between a reviewer's
consecutive rows, where a gap over :data:`IDLE_GAP_S` counts as idle and is cut), median time per clip
(the gap before each judgement, idle gaps left out), and per field the share of their accepted / corrected
judgements whose value differs from what the clip proposed (the newest prediction run's, else the label).

A constructed case: ana and ben judge three clips; they agree on two commands.

>>> import datetime as _dt
>>> rows = [dict(revision=i + 1, clip_id=c, reviewer=r, status="corrected", action=a, object=o, command=f"{a} {o}",
...              conflict=False, created_at=f"2026-01-01T10:00:{i:02d}.000Z")
...         for i, (c, r, a, o) in enumerate([("ssv2:1", "ana", "pick", "cup"), ("ssv2:1", "ben", "pick", "cup"),
...             ("ssv2:2", "ana", "push", "box"), ("ssv2:2", "ben", "push", "box"),
...             ("ssv2:3", "ana", "pick", "cup"), ("ssv2:3", "ben", "push", "cup")])]
>>> from v2c_data import schema
>>> from v2c_data.review.store import DECISIONS
>>> result = agreement(schema.from_rows(rows, DECISIONS, "journal"))
>>> result.overall.clips, round(result.overall.exact_match, 3), result.overall.object_agreement
(3, 0.667, 1.0)
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Collection
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from v2c_data import schema
from v2c_data.review.store import GROUND_TRUTH_STATUSES
from v2c_data.review.team import (  # noqa: F401 - re-exported: the names agreement's callers know
    ADJUDICATED,
    BLIND_KEYS,
    JUDGEMENT_STATUSES,
    AgreementError,
    _clean,
    _frame,
    _pandas,
    _to_adjudicate,
    adjudicate_set,
    blind_view,
    double_review_sample,
    effective_decisions,
    first_deciders,
    journal_frame,
    judgements,
    leaked_fields,
    read_journal,
    second_review_ids,
)
from v2c_data.workspace import Workspace, write_bytes_atomic, write_json_atomic

IDLE_GAP_S = 300.0
"""A gap between a reviewer's consecutive rows longer than this is idle time, not work on a clip."""

BOOTSTRAP_SAMPLES = 1000
CORRECTION_FIELDS: tuple[str, ...] = ("action", "object", "preposition", "target")
REPORT_NAME = "agreement"


# ---- agreement --------------------------------------------------------------------------------------
@dataclass
class PairAgreement:
    """Agreement of one reviewer pair (or of all pairs, ``reviewers = ("all",)``) over their shared clips."""

    reviewers: tuple[str, ...]
    clips: int
    kappa: float | None
    kappa_low: float | None
    kappa_high: float | None
    exact_match: float | None
    object_agreement: float | None
    object_pairs: int
    target_agreement: float | None
    target_pairs: int


@dataclass
class AgreementResult:
    """What :func:`agreement` computes; :meth:`to_dict` is reports/agreement.json."""

    double_reviewed: int
    reviewers: list[str]
    overall: PairAgreement
    pairs: list[PairAgreement]
    labels: list[str]
    confusion: list[list[int]]  # rows: earlier judgement, columns: later, in ``labels`` order
    krippendorff_alpha: float | None
    more_than_two: int  # clips judged by three or more reviewers
    adjudicate: int = 0
    reviewer_stats: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return _clean(asdict(self))




def _kappas_of(confusion: np.ndarray) -> np.ndarray:
    """Cohen's kappa of each k x k confusion matrix in ``confusion`` (shape samples x k x k)."""
    n = confusion.sum(axis=(1, 2))
    observed = np.trace(confusion, axis1=1, axis2=2) / n
    expected = (confusion.sum(axis=2) * confusion.sum(axis=1)).sum(axis=1) / n**2
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(expected < 1, (observed - expected) / (1 - expected), np.nan)


def _kappa_interval(a: np.ndarray, b: np.ndarray, k: int, seed: int) -> tuple[float | None, float | None]:
    """95% percentile bootstrap interval of kappa over clips.

    Kappa depends only on the confusion counts, and resampling n clips with replacement draws those counts
    from a multinomial over the observed cells, so each bootstrap sample is one multinomial draw.
    """
    n = len(a)
    if n < 2:
        return None, None
    cells = np.bincount(a * k + b, minlength=k * k)
    seen = np.flatnonzero(cells)  # draw only the observed cells (the others have probability 0)
    counts = np.zeros((BOOTSTRAP_SAMPLES, k * k))
    counts[:, seen] = np.random.default_rng(seed).multinomial(n, cells[seen] / n, size=BOOTSTRAP_SAMPLES)
    found = _kappas_of(counts.reshape(-1, k, k))
    found = found[np.isfinite(found)]
    if not len(found):
        return None, None
    low, high = np.percentile(found, [2.5, 97.5])
    return float(low), float(high)


def _share(mask: np.ndarray) -> float | None:
    return float(mask.mean()) if len(mask) else None


def _pair_agreement(name: tuple[str, ...], pairs: pd.DataFrame, k: int, seed: int) -> PairAgreement:
    """Agreement over ``pairs`` (:func:`judgement_pairs` rows plus integer label codes ``code_a``, ``code_b``)."""
    from sklearn.metrics import cohen_kappa_score  # lazy: scikit-learn takes a second to import

    n = len(pairs)
    kappa = low = high = None
    if n:
        a, b = pairs["code_a"].to_numpy(), pairs["code_b"].to_numpy()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # one label on both sides: undefined, reported as None
            kappa = float(cohen_kappa_score(a, b, labels=np.arange(k)))  # codes: sklearn's checks are slow on text
        kappa = None if math.isnan(kappa) else kappa
        low, high = _kappa_interval(a, b, k, seed)
    column = {c: pairs[c].to_numpy(dtype=object) for c in ("verdict_a", "verdict_b", "object_a", "object_b",
                                                           "target_a", "target_b", "status_a", "status_b")}
    both = np.isin(column["status_a"], list(GROUND_TRUTH_STATUSES)) & np.isin(column["status_b"],
                                                                              list(GROUND_TRUTH_STATUSES))
    named = both & (pd.notna(column["target_a"]) | pd.notna(column["target_b"]))
    return PairAgreement(
        reviewers=name, clips=n, kappa=kappa, kappa_low=low, kappa_high=high,
        exact_match=_share(column["verdict_a"] == column["verdict_b"]),
        object_agreement=_share((column["object_a"] == column["object_b"])[both]), object_pairs=int(both.sum()),
        target_agreement=_share((column["target_a"] == column["target_b"])[named]), target_pairs=int(named.sum()),
    )  # fmt: skip


def judgement_pairs(marks: pd.DataFrame) -> pd.DataFrame:
    """Every pair of two reviewers' :func:`judgements` of one clip: columns ``*_a`` (earlier), ``*_b`` (later)."""
    shared = marks[marks["clip_id"].duplicated(keep=False)]
    pairs = shared.merge(shared, on="clip_id", suffixes=("_a", "_b"))
    return pairs[pairs["revision_a"] < pairs["revision_b"]].reset_index(drop=True)


def agreement(journal: pa.Table | pd.DataFrame, *, seed: int = 0, marks: pd.DataFrame | None = None) -> AgreementResult:
    """Agreement between reviewers over the double-reviewed clips of ``journal`` (see the module docstring).

    ``marks``: :func:`judgements` of the journal, when the caller has them already.
    """
    marks = judgements(journal) if marks is None else marks
    pairs = judgement_pairs(marks)
    labels = [*schema.PRIMITIVES, *(s for s in JUDGEMENT_STATUSES if s not in GROUND_TRUTH_STATUSES)]
    codes = {label: i for i, label in enumerate(labels)}
    k = len(labels)
    per_pair = []
    confusion = np.zeros((k, k), dtype=int)
    pairs = pairs.assign(code_a=pairs["label_a"].map(codes).to_numpy(dtype=np.int64) if len(pairs) else [],
                         code_b=pairs["label_b"].map(codes).to_numpy(dtype=np.int64) if len(pairs) else [])  # fmt: skip
    if len(pairs):
        a_first = (pairs["reviewer_a"] < pairs["reviewer_b"]).to_numpy()
        keyed = pairs.assign(first=np.where(a_first, pairs["reviewer_a"], pairs["reviewer_b"]),
                             second=np.where(a_first, pairs["reviewer_b"], pairs["reviewer_a"]))  # fmt: skip
        for (one, two), group in keyed.groupby(["first", "second"], sort=True):
            per_pair.append(_pair_agreement((one, two), group, k, seed))
        confusion = np.bincount(pairs["code_a"] * k + pairs["code_b"], minlength=k * k).reshape(k, k)
    per_clip = marks["clip_id"].value_counts()  # one judgement per reviewer and clip: reviewers per clip
    multi = per_clip.index[per_clip.to_numpy() >= 2]
    return AgreementResult(
        double_reviewed=len(multi),
        reviewers=sorted(set(marks["reviewer"])),
        overall=_pair_agreement(("all",), pairs, k, seed),
        pairs=per_pair,
        labels=labels,
        confusion=confusion.tolist(),
        krippendorff_alpha=_alpha(marks[marks["clip_id"].isin(set(multi))], codes),
        more_than_two=int((per_clip.to_numpy() > 2).sum()),
    )


def _alpha(marks: pd.DataFrame, codes: dict[str, int]) -> float | None:
    """Krippendorff's alpha (nominal) over reviewers x clips; None with fewer than two values to compare."""
    if marks.empty:
        return None
    import krippendorff

    table = marks.assign(code=marks["label"].map(codes).astype(float)).pivot(
        index="reviewer", columns="clip_id", values="code")
    if len(np.unique(table.to_numpy()[np.isfinite(table.to_numpy())])) < 2:
        return None  # one value everywhere: alpha is undefined
    return float(krippendorff.alpha(reliability_data=table.to_numpy(), level_of_measurement="nominal"))


# ---- per-reviewer statistics ------------------------------------------------------------------------
def _proposals(ws: Workspace, clip_ids: Collection[str]) -> pd.DataFrame | None:
    """Fields the review proposed for ``clip_ids`` (columns clip_id + :data:`CORRECTION_FIELDS`): each clip's
    :func:`~v2c_data.review.queue.suggestion` (the review page's rule) from the newest prediction run (read
    through :mod:`v2c_data.pipeline.runs`: a run in progress with its parts, never an actions file) and the
    label (:func:`~v2c_data.review.queue.suggestions`, the same rule for many clips). Clips with nothing
    proposed are left out; None without a clips table."""
    from v2c_data.pipeline.runs import latest_run, load_predictions
    from v2c_data.review.queue import suggestions

    if not ws.clips_path.exists():
        return None
    wanted = pc.unique(pa.array(np.asarray(clip_ids, dtype=object), pa.string()))  # is_in: joins are slower
    clips = pq.read_table(ws.clips_path, columns=["clip_id", "primitive", "object", "preposition", "target",
                                                 "command"])  # fmt: skip
    clips = clips.filter(pc.is_in(clips["clip_id"], value_set=wanted))
    run = None
    newest = latest_run(ws)  # runs.py's rule: the newest run, one in progress included, never an actions file
    if newest is not None:
        # six columns only (the full rows of a 150,000-clip run cost seconds); the latest row of a clip wins
        run = load_predictions(ws, newest.name, columns=[*CORRECTION_FIELDS, "command"])
        run = run.filter(pc.is_in(run["clip_id"], value_set=wanted))
    proposed = suggestions(clips, run)
    proposed = proposed.filter(pc.is_valid(proposed["action"])).select(["clip_id", *CORRECTION_FIELDS])
    return _pandas(proposed)


def _differs(a: pd.Series, b: pd.Series) -> np.ndarray:
    """Null-safe inequality of two aligned object columns (None and NaN are both "no value")."""
    a_missing, b_missing = a.isna().to_numpy(), b.isna().to_numpy()
    equal = a.to_numpy(dtype=object) == b.to_numpy(dtype=object)
    return ~((a_missing & b_missing) | (~a_missing & ~b_missing & equal))


def reviewer_stats(journal: pa.Table | pd.DataFrame, proposals: pd.DataFrame | None = None,
                   marks: pd.DataFrame | None = None) -> list[dict]:  # fmt: skip
    """Per reviewer, sorted by name: decisions, clips, by_status, active hours, clips per hour, median
    seconds per clip and ``corrected_share`` per field: the share of the reviewer's accepted / corrected
    :func:`judgements` (``marks``, computed when not given) whose field differs from ``proposals``
    (columns clip_id + fields; clips it lacks are not counted)."""
    df = _frame(journal)
    if df.empty:
        return []
    shares: dict[str, dict] = {}
    if proposals is not None:
        marks = judgements(df) if marks is None else marks
        decided = marks[marks["status"].isin(GROUND_TRUTH_STATUSES)]
        both = decided.merge(proposals, on="clip_id", suffixes=("", "_proposed"))
        differs = pd.DataFrame({f: _differs(both[f], both[f"{f}_proposed"]) for f in CORRECTION_FIELDS})
        means = differs.groupby(both["reviewer"].to_numpy()).mean()
        shares = {name: {f: float(row[f]) for f in CORRECTION_FIELDS} for name, row in means.iterrows()}
    # Times in ms (Arrow parses ISO 8601 ~50x faster than pandas); rows in (reviewer, time, revision) order.
    ms = pc.cast(pa.array(df["created_at"].to_numpy(dtype=object), pa.string()), pa.timestamp("ms", tz="UTC"))
    ms = ms.to_numpy(zero_copy_only=False).astype("int64")
    who, names = pd.factorize(df["reviewer"], sort=True)
    order = np.lexsort((df["revision"].to_numpy(), ms, who))
    who, ms = who[order], ms[order]
    status = df["status"].to_numpy(dtype=object)[order]
    clip = pd.factorize(df["clip_id"])[0][order]
    gap = np.diff(ms, prepend=ms[:1]) / 1000.0
    working = (gap <= IDLE_GAP_S) & (np.r_[False, who[1:] == who[:-1]])  # a reviewer's first row has no gap
    own = np.isin(status, list(JUDGEMENT_STATUSES)) & df["undoes"].isna().to_numpy()[order]
    out = []
    for code, reviewer in enumerate(names):
        rows = who == code
        active_s = float(gap[rows & working].sum())
        clips = len(np.unique(clip[rows & own]))
        times = gap[rows & own & working]
        counts = pd.Series(status[rows]).value_counts().sort_index()
        out.append({
            "reviewer": reviewer, "decisions": int(rows.sum()), "clips": clips,
            "by_status": {k: int(v) for k, v in counts.items()},
            "active_hours": active_s / 3600,
            "clips_per_hour": clips / (active_s / 3600) if active_s > 0 else None,
            "median_seconds_per_clip": float(np.median(times)) if len(times) else None,
            "corrected_share": shares.get(reviewer, dict.fromkeys(CORRECTION_FIELDS) if proposals is not None else {}),
        })  # fmt: skip
    return out


def team_review(ws: Workspace | str | os.PathLike, *, seed: int = 0, per_reviewer: bool = True) -> AgreementResult:
    """Agreement, adjudicate count and (``per_reviewer``) per-reviewer statistics of ``ws``'s journal (read once).

    Without ``per_reviewer`` it reads the journal only (the review page's summary: no clips, no predictions).
    """
    ws = ws if isinstance(ws, Workspace) else Workspace.open(ws)
    frame = journal_frame(read_journal(ws))
    marks = judgements(frame)
    result = agreement(frame, seed=seed, marks=marks)
    result.adjudicate = len(_to_adjudicate(frame, marks)[0]) if len(frame) else 0
    if per_reviewer:
        result.reviewer_stats = reviewer_stats(frame, _proposals(ws, marks["clip_id"]), marks)
    return result


# ---- report -----------------------------------------------------------------------------------------
def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.{digits}f}"


def _kappa_text(p: PairAgreement) -> str:
    interval = f" [{_fmt(p.kappa_low)}, {_fmt(p.kappa_high)}]" if p.kappa_low is not None else ""
    return _fmt(p.kappa) + interval


def reviewer_stats_markdown(stats: list[dict]) -> list[str]:
    """Markdown lines (a table) of :func:`reviewer_stats`, for agreement.md and the dataset card."""
    if not stats:
        return ["No review decisions yet."]
    lines = ["| reviewer | clips | decisions | clips/hour | median s/clip | corrected: action | object | "
             "preposition | target |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for s in stats:
        shares = [_fmt(s["corrected_share"].get(f), 2) for f in CORRECTION_FIELDS]
        name = " ".join(str(s["reviewer"]).split()).replace("|", "\\|").replace("<", "&lt;")
        lines.append(f"| {name} | {s['clips']} | {s['decisions']} | {_fmt(s['clips_per_hour'], 1)} | "
                     f"{_fmt(s['median_seconds_per_clip'], 1)} | " + " | ".join(shares) + " |")  # fmt: skip
    return lines


def card_section(ws: Workspace | str | os.PathLike) -> list[str]:
    """The dataset card's "Reviewers" section: per-reviewer statistics and the agreement summary."""
    result = team_review(ws)
    lines = ["## Reviewers", "", *reviewer_stats_markdown(result.reviewer_stats), ""]
    lines.append(f"Double-reviewed clips: {result.double_reviewed}; Cohen's kappa on actions "
                 f"{_kappa_text(result.overall)}; exact match on commands {_fmt(result.overall.exact_match)} "
                 "(`v2c agreement` writes the full report).")  # fmt: skip
    return [*lines, ""]


def _markdown(result: AgreementResult) -> str:
    o = result.overall
    lines = ["# Review agreement", "",
             f"- double-reviewed clips: {result.double_reviewed} (judged by three or more reviewers: "
             f"{result.more_than_two})",
             f"- Cohen's kappa on actions (95% bootstrap interval): {_kappa_text(o)}",
             f"- exact match on whole commands: {_fmt(o.exact_match)}",
             f"- object agreement: {_fmt(o.object_agreement)} ({o.object_pairs} pairs with two commands)",
             f"- target agreement: {_fmt(o.target_agreement)} ({o.target_pairs} pairs naming a target)",
             f"- Krippendorff's alpha (nominal, any number of reviewers): {_fmt(result.krippendorff_alpha)}",
             f"- clips waiting for adjudication (conflict or disagreement): {result.adjudicate}", "",
             "## Per reviewer pair", "",
             "| reviewers | clips | kappa [95% CI] | exact match | object | target |",
             "|---|---:|---|---:|---:|---:|"]  # fmt: skip
    for p in result.pairs:
        names = " / ".join(p.reviewers).replace("|", "\\|")
        lines.append(f"| {names} | {p.clips} | {_kappa_text(p)} | {_fmt(p.exact_match)} | "
                     f"{_fmt(p.object_agreement)} | {_fmt(p.target_agreement)} |")  # fmt: skip
    if not result.pairs:
        lines.append("| (no clip judged by two reviewers) | 0 | - | - | - | - |")
    lines += ["", f"Confusion matrix (earlier judgement in rows, later in columns): "
              f"[{REPORT_NAME}_confusion.csv]({REPORT_NAME}_confusion.csv), "
              f"![confusion]({REPORT_NAME}_confusion.png)", "", "## Per reviewer", "",
              *reviewer_stats_markdown(result.reviewer_stats), "",
              f"Clips per hour count active time only: gaps over {IDLE_GAP_S / 60:.0f} minutes between a "
              "reviewer's decisions are cut. Corrected shares compare accepted / corrected decisions with the "
              "proposed fields (newest prediction run, else the label).", ""]  # fmt: skip
    return "\n".join(lines)


def _confusion_png(result: AgreementResult, path: Path) -> None:
    """The confusion matrix as a heat map with counts (OpenCV: a matplotlib figure with 144 labels takes ~1 s)."""
    import cv2

    matrix = np.array(result.confusion)
    k, cell, margin = len(result.labels), 44, 90
    image = np.full((margin + k * cell + 30, margin + k * cell + 10, 3), 255, np.uint8)
    top = matrix.max() or 1
    font = cv2.FONT_HERSHEY_SIMPLEX
    for (i, j), n in np.ndenumerate(matrix):
        shade = int(245 - 200 * n / top)
        x, y = margin + j * cell, margin + i * cell
        cv2.rectangle(image, (x, y), (x + cell - 1, y + cell - 1), (255, shade, shade), -1)  # BGR: white -> blue
        cv2.rectangle(image, (x, y), (x + cell - 1, y + cell - 1), (200, 200, 200), 1)
        if n:
            colour = (255, 255, 255) if n > top / 2 else (0, 0, 0)
            cv2.putText(image, str(n), (x + 4, y + cell // 2 + 5), font, 0.38, colour, 1, cv2.LINE_AA)
    for i, label in enumerate(result.labels):
        cv2.putText(image, label[:10], (4, margin + i * cell + cell // 2 + 5), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        column = np.full((cell, margin - 6, 3), 255, np.uint8)
        cv2.putText(column, label[:10], (2, cell // 2 + 5), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        image[4 : margin - 2, margin + i * cell : margin + (i + 1) * cell] = np.rot90(column)[: margin - 6]
    cv2.putText(image, f"rows: earlier judgement, columns: later ({result.overall.clips} pairs)",
                (4, image.shape[0] - 10), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise AgreementError(f"{path}: could not encode the confusion matrix PNG")
    write_bytes_atomic(path, data.tobytes())


@dataclass(frozen=True)
class AgreementReport:
    """What :func:`write_agreement` computed and where it wrote it."""

    result: AgreementResult
    paths: dict[str, Path]


def write_agreement(ws: Workspace | str | os.PathLike, out: str | os.PathLike | None = None, *,
                    seed: int = 0) -> AgreementReport:  # fmt: skip
    """``v2c agreement``: compute agreement and per-reviewer statistics of ``ws``'s journal and write
    ``agreement.json``, ``agreement.md``, ``agreement_confusion.csv`` and ``.png`` into ``out``
    (default ``WS/reports``)."""
    ws = ws if isinstance(ws, Workspace) else Workspace.open(ws)
    result = team_review(ws, seed=seed)
    folder = Path(out) if out is not None else ws.reports_dir
    folder.mkdir(parents=True, exist_ok=True)
    paths = {kind: folder / f"{REPORT_NAME}{suffix}" for kind, suffix in
             [("json", ".json"), ("md", ".md"), ("csv", "_confusion.csv"), ("png", "_confusion.png")]}  # fmt: skip
    write_json_atomic(paths["json"], result.to_dict())
    write_bytes_atomic(paths["md"], _markdown(result).encode("utf-8"))
    csv = ["earlier \\ later," + ",".join(result.labels)]
    csv += [f"{label}," + ",".join(map(str, row)) for label, row in zip(result.labels, result.confusion, strict=True)]
    write_bytes_atomic(paths["csv"], ("\n".join(csv) + "\n").encode("utf-8"))
    _confusion_png(result, paths["png"])
    return AgreementReport(result=result, paths=paths)


def summary_lines(result: AgreementResult) -> list[str]:
    """A few terminal lines of :func:`write_agreement`'s result (the CLI prints them)."""
    o = result.overall
    lines = [f"double-reviewed clips: {result.double_reviewed}",
             f"kappa on actions: {_kappa_text(o)}   exact match: {_fmt(o.exact_match)}   "
             f"object: {_fmt(o.object_agreement)}   target: {_fmt(o.target_agreement)}",
             f"waiting for adjudication: {result.adjudicate}"]  # fmt: skip
    for p in result.pairs:
        lines.append(f"  {' / '.join(p.reviewers)}: {p.clips} clips, kappa {_kappa_text(p)}, "
                     f"exact {_fmt(p.exact_match)}")  # fmt: skip
    for s in result.reviewer_stats:
        lines.append(f"  {s['reviewer']}: {s['clips']} clips, {_fmt(s['clips_per_hour'], 1)} clips/hour, "
                     f"median {_fmt(s['median_seconds_per_clip'], 1)} s/clip")  # fmt: skip
    return lines

