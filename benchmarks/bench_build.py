"""Speed of `v2c ssv2 build` on a synthetic 220,847-entry SSv2 set vs parsing the same JSON with orjson.

Writes a synthetic set in the official format (train 168,913 / validation 24,777 / test 27,157 entries,
templates drawn uniformly from the 174, placeholders from a Zipf-distributed pool of ~8,000 distinct
crowd-style strings with articles, plurals, colours and compounds), then measures in child processes:
  parse: orjson.loads of the three files (the fastest JSON parser we use),
  build: the full build (parse, checks, names, splits, Parquet + report written).
Reports the build's CPU time (process time, best of ``--repeats`` alternating runs: robust on a shared
machine) against the parse's (target <= 3x) and the build's peak memory (target < 2 GB).

    python benchmarks/bench_build.py [--out DIR] [--repeats 3] [--json PATH]

``--smoke``: 1,000 / 150 / 150 entries, one run.
"""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _common import Report, make_parser

from v2c_data.ssv2 import PROFILES, load_templates

SIZES = {"train": 168_913, "validation": 24_777, "test": 27_157}
SMOKE_SIZES = {"train": 1_000, "validation": 150, "test": 150}
NOUNS = ("pen cup bottle box book glass phone remote spoon knife plate apple orange banana lemon carrot block "
         "grape pot pan kettle egg spatula marker pencil wallet bag bowl scissors pillow toy mouse candle coin "
         "laptop key notebook towel shoe stapler lighter container chair battery tissue drawer comb can socket "
         "tape jar fork lid cable blanket napkin plug door card purse cord eraser headphones newspaper watch hat "
         "shirt toothbrush bucket coaster salt flower plant ring envelope sponge soap basket candy stick ruler "
         "brush milk cap clip lipstick tablet magnet rock controller desk screwdriver pebble crayon sock bread "
         "strawberry chili cooker").split()  # fmt: skip
MODIFIERS = ("", "a ", "the ", "an ", "red ", "blue ", "small ", "plastic ", "water ", "orange ", "green ",
             "empty ", "my ", "black ", "white ", "big ", "glass ", "paper ", "two ")  # fmt: skip
SUFFIXES = ("", "s", ".", " cap", " holder", " box")


def placeholder_pool(rng: np.random.Generator) -> list[str]:
    pool = sorted({m + n + s for m in MODIFIERS for n in NOUNS for s in SUFFIXES})
    rng.shuffle(pool)
    return pool + ["something"]


def write_synthetic(root: Path, sizes: dict[str, int], seed: int = 0) -> dict[str, Path]:
    rng = np.random.default_rng(seed)
    rules = list(load_templates(PROFILES["strict"]).values())
    pool = placeholder_pool(rng)
    zipf = 1.0 / np.arange(1, len(pool) + 1) ** 1.1
    zipf /= zipf.sum()
    labels = {r.class_name: str(r.template_id) for r in sorted(rules, key=lambda r: r.template_id)}
    (root / "labels.json").write_text(json.dumps(labels, indent=1))
    paths = {"labels": root / "labels.json"}
    next_id = 1
    for split, size in sizes.items():
        lines = []
        picks = rng.integers(0, len(rules), size)
        words = rng.choice(len(pool), size=(size, 3), p=zipf)
        for i in range(size):
            if split == "test":
                lines.append(json.dumps({"id": str(next_id)}))
            else:
                rule = rules[picks[i]]
                texts = [pool[w] for w in words[i, : rule.num_slots]]
                label = rule.template
                for text in texts:
                    label = label[: label.index("[")] + text + label[label.index("]") + 1 :]
                lines.append(json.dumps({"id": str(next_id), "label": label.lower(), "template": rule.template,
                                         "placeholders": texts}, separators=(",", ":")))  # fmt: skip
            next_id += 1
        paths[split] = root / f"{split}.json"
        paths[split].write_text("[\r\n" + ",\r\n".join(lines) + "\r\n]\r\n")
    return paths


def run_child(code: str) -> tuple[float, float]:
    """Run ``code`` in a fresh interpreter; return (seconds reported by the child, its peak RSS in MB)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if child.returncode:
        raise SystemExit(f"benchmark child failed (exit {child.returncode}):\n{child.stderr.strip()}")
    out = child.stdout
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return float(out.strip().splitlines()[-1]), max(peak, before) / 1024


def measure(root: Path, sizes: dict[str, int], repeats: int) -> tuple[list[float], list[float], list[float]]:
    """Write the synthetic set under ``root``, then time parse and build alternately ``repeats`` times:
    (parse CPU seconds, build CPU seconds, build peak RSS in MB) per run."""
    started = time.perf_counter()
    paths = write_synthetic(root, sizes)
    print(f"synthetic set: {sum(sizes.values()):,} entries in {root} ({time.perf_counter() - started:.1f} s)")
    parse_code = (
        "import orjson, time\n"
        f"paths = {[str(paths[s]) for s in sizes]!r}\n"
        "t = time.process_time()\n"
        "for p in paths:\n    orjson.loads(open(p, 'rb').read())\n"
        "print(time.process_time() - t)"
    )
    build_code = (  # a first build (fresh workspace), not a rebuild over 220,847 old rows
        "import time\nfrom v2c_data.ssv2 import build_ssv2\n"
        "t = time.process_time()\n"
        f"build_ssv2(labels={str(paths['labels'])!r}, train={str(paths['train'])!r}, "
        f"validation={str(paths['validation'])!r}, test={str(paths['test'])!r}, workspace={str(root / 'ws')!r})\n"
        "print(time.process_time() - t)"
    )
    parse_runs, build_runs, peaks = [], [], []
    for _ in range(repeats):  # alternate, keep the best of each: the machine is shared
        parse_runs.append(run_child(parse_code)[0])
        shutil.rmtree(root / "ws", ignore_errors=True)
        seconds, peak = run_child(build_code)
        build_runs.append(seconds)
        peaks.append(peak)
    return parse_runs, build_runs, peaks


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--out", type=Path, help="Folder for the synthetic files (default: a temp folder, removed).")
    parser.add_argument("--repeats", type=int, default=3, help="alternating parse/build runs; the best counts")
    args = parser.parse_args()
    sizes = SIZES
    if args.smoke:
        sizes, args.repeats = SMOKE_SIZES, 1
    report = Report("build", args)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        parse_runs, build_runs, peaks = measure(args.out, sizes, args.repeats)
    else:
        with tempfile.TemporaryDirectory(prefix="v2c-bench-build-") as tmp:
            parse_runs, build_runs, peaks = measure(Path(tmp), sizes, args.repeats)
    report.add("build_ssv2, CPU time", min(build_runs), "s", baseline=min(parse_runs),
               baseline_name="orjson.loads of the three files", target="<= 3x parse")  # fmt: skip
    report.add("build peak memory (RSS)", max(peaks), "MB", target="< 2,048 MB")
    report.finish()


if __name__ == "__main__":
    main()
