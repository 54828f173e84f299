"""Object selection over the box trajectories of many clips: vectorised select_batch vs a per-track Python loop.

Run: ``python benchmarks/bench_select.py [--clips 10000] [--baseline-clips 1000] [--json PATH]``. Each
synthetic clip has a hand, a lifted object and a static container over 8 keyframes (3 tracks, 24 boxes).
Reports the time of :func:`v2c_data.pipeline.select.select_batch` over all clips (target: under 2 s for
10,000 clips) against the baseline, which computes D, V, roles and the quality argmax track by track in
Python (timed on ``--baseline-clips`` clips and scaled to all), and checks that both choose the same
object and target boxes. ``--smoke``: 300 clips, 100 for the loop.
"""

from __future__ import annotations

import time

import numpy as np
from _common import Report, make_parser

from v2c_data.pipeline.select import SelectionParams, select_batch
from v2c_data.pipeline.tracks import Tracks


def make_batch(num_clips: int, num_frames: int = 8, seed: int = 0) -> tuple[np.ndarray, Tracks]:
    rng = np.random.default_rng(seed)
    f = np.arange(num_frames)
    lift = rng.uniform(0, 60, (num_clips, 1)) * np.sin(np.pi * f / (num_frames - 1))
    slide = rng.uniform(-50, 50, (num_clips, 1)) * f / (num_frames - 1)
    ox, oy = 60 + slide + rng.normal(0, 1, (num_clips, num_frames)), 120 - lift
    cx, cy = rng.uniform(100, 200, (num_clips, 1)) + 0 * f, rng.uniform(80, 160, (num_clips, 1)) + 0 * f
    boxes = np.stack(
        [
            np.stack([ox - 5, oy - 25, ox + 35, oy + 5], -1),  # hand, overlapping the object
            np.stack([ox - 10, oy - 10, ox + 10, oy + 10], -1),  # object
            np.stack([cx - 25, cy - 20, cx + 25, cy + 20], -1),  # container
        ],
        axis=2,
    )  # fmt: skip  (clips, frames, 3, 4)
    n = num_clips * num_frames * 3
    clip = np.repeat(np.arange(num_clips), num_frames * 3)
    tracks = Tracks(
        frame_index=np.tile(np.repeat(f, 3), num_clips).astype(np.int64),
        xyxy=boxes.reshape(n, 4),
        track_id=np.tile([0, 1, 2], num_clips * num_frames).astype(np.int64),
        score=np.ones(n),
        kind=np.tile(np.array(["hand", "object", "object"], object), num_clips * num_frames),
        blur=rng.uniform(0, 100, n),
    )
    return clip, tracks


def loop_baseline(clip: np.ndarray, tracks: Tracks, p: SelectionParams) -> tuple[list[int], list[int]]:
    """The straightforward version: per clip, per track, Python loops (rows of the chosen boxes)."""
    objects, targets = [], []
    bounds = np.flatnonzero(np.diff(clip)) + 1
    for rows in np.split(np.arange(len(clip)), bounds):
        hands = [r for r in rows if tracks.kind[r] == "hand"]
        stats = {}
        for tid in sorted({int(tracks.track_id[r]) for r in rows if tracks.kind[r] == "object"}):
            own = sorted((r for r in rows if tracks.track_id[r] == tid and tracks.kind[r] == "object"),
                         key=lambda r: tracks.frame_index[r])  # fmt: skip
            c = tracks.centers[own]
            d = float(sum(np.hypot(*(c[i] - c[i - 1])) for i in range(1, len(c))))
            stats[tid] = (own, d, float(np.var(c[:, 1])))
        max_d, max_v = max(s[1] for s in stats.values()), max(s[2] for s in stats.values())
        tau_d, tau_v = max(p.rel_displacement * max_d, p.min_displacement), max(p.rel_vertical * max_v, p.min_vertical)
        max_blur = max(tracks.blur[r] for s in stats.values() for r in s[0]) or 1.0

        def quality(r, hands=hands, max_blur=max_blur):
            ious = [
                _iou(tracks.xyxy[r], tracks.xyxy[h]) for h in hands if tracks.frame_index[h] == tracks.frame_index[r]
            ]
            return p.alpha * tracks.blur[r] / max_blur - p.beta * max(ious, default=0.0)

        p1 = [r for s in stats.values() if s[1] > tau_d and s[2] > tau_v for r in s[0]]
        p2 = [r for s in stats.values() if not (s[1] > tau_d and s[2] > tau_v) for r in s[0]]
        mover = [r for s in stats.values() if s[1] == max_d for r in s[0]]  # no P1: the track that moved most
        objects.append(_best(p1 or mover, quality))
        targets.append(_best(p2, quality) if p1 else -1)
    return objects, targets


def _best(rows: list[int], quality) -> int:
    return max(rows, key=lambda r: (quality(r), -r)) if rows else -1


def _iou(a, b) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=10_000, help="clips selected in one batch (default 10,000)")
    parser.add_argument("--baseline-clips", type=int, default=1_000, help="the loop is timed on fewer clips")
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.baseline_clips = 300, 100
    report = Report("select", args)
    clip, tracks = make_batch(args.clips)
    params = SelectionParams()
    select_batch(clip[:240], tracks[:240], params)  # warm up
    start = time.perf_counter()
    batch = select_batch(clip, tracks, params)
    vectorised = time.perf_counter() - start
    n_base = min(args.baseline_clips, args.clips)
    rows = clip < n_base
    start = time.perf_counter()
    objects, targets = loop_baseline(clip[rows], tracks[rows], params)
    loop = (time.perf_counter() - start) * args.clips / n_base
    if objects != batch.object_row[:n_base].tolist() or targets != batch.target_row[:n_base].tolist():
        raise SystemExit(f"select_batch and the per-track loop chose different boxes on the first {n_base} clips")
    print(f"clips: {args.clips:,}, boxes: {len(tracks):,}; same choices as the loop on {n_base:,} clips")
    report.add("select_batch, all clips", vectorised, "s", baseline=loop,
               baseline_name=f"per-track Python loop, timed on {n_base:,} clips, scaled", target="< 2 s")  # fmt: skip
    report.finish()


if __name__ == "__main__":
    main()
