"""What every benchmark script shares: the ``--smoke`` and ``--json`` flags and one way to report figures.

A script builds its parser with :func:`make_parser`, measures, adds each figure to a :class:`Report`
(value, and the same-run baseline it is compared with), then calls :meth:`Report.finish`, which prints
the table and, with ``--json PATH``, writes the figures with the machine's core count and load average::

    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=10_000)
    args = parser.parse_args()
    if args.smoke:
        args.clips = 100
    report = Report("select", args)
    report.add("select_batch", 0.17, unit="s", baseline=4.9, baseline_name="per-track loop", target="< 2 s")
    report.finish()

``--smoke`` means tiny sizes and one repeat: it checks that the script still runs (the test suite runs
every script this way) and its figures mean nothing. Nothing here asserts on time.

>>> import argparse
>>> r = Report("demo", argparse.Namespace(smoke=True, json=None))
>>> r.add("work", 2.0, unit="s", baseline=1.0, baseline_name="no-op").ratio
2.0
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path


def make_parser(doc: str | None, fresh_commands: bool = False) -> argparse.ArgumentParser:
    """An argument parser with the shared flags; the description is the docstring's first line. A script that
    runs fresh ``v2c`` commands (``fresh_commands``) also gets ``--no-bytecode`` (see :func:`prepare_bytecode`)."""
    parser = argparse.ArgumentParser(
        description=(doc or "").strip().splitlines()[0] if doc else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join((doc or "").strip().splitlines()[1:]),
    )
    parser.add_argument("--smoke", action="store_true", help="tiny sizes, one repeat, no targets: checks it runs")
    parser.add_argument("--json", type=Path, metavar="PATH", help="also write the figures as JSON to PATH")
    if fresh_commands:
        parser.add_argument("--no-bytecode", action="store_true",
                            help="do not compile v2c's bytecode first (fresh processes compile the modules they "
                                 "import)")  # fmt: skip
    return parser


def compile_v2c() -> None:
    """Write the bytecode of v2c's modules (``__pycache__``, as ``pip install`` does): a fresh ``v2c`` then loads
    it, as an installed v2c does, instead of compiling every module it imports."""
    import compileall

    import v2c_data

    compileall.compile_dir(str(Path(v2c_data.__file__).parent), quiet=1)


def prepare_bytecode(args: argparse.Namespace) -> str:
    """Compile v2c's bytecode for the fresh commands to come (:func:`compile_v2c`) unless ``--no-bytecode`` or
    ``--smoke`` (a smoke run writes nothing into the checkout); return what the figures' notes say about it."""
    if not args.no_bytecode and not args.smoke:
        compile_v2c()
    return "v2c compiled by each process" if args.no_bytecode else "v2c's bytecode compiled first"


@dataclass
class Figure:
    """One measured figure and the same-run baseline it is compared with (``ratio = value / baseline``)."""

    measure: str
    value: float
    unit: str
    baseline: float | None = None
    baseline_name: str | None = None
    ratio: float | None = None
    target: str | None = None
    note: str | None = None


class Report:
    """The figures of one benchmark run, printed as a table and optionally written as JSON."""

    def __init__(self, name: str, args: argparse.Namespace):
        self.name = name
        self.smoke = bool(getattr(args, "smoke", False))
        self.json_path: Path | None = getattr(args, "json", None)
        self.figures: list[Figure] = []
        self.started = time.time()
        self.settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "json"}

    def add(
        self,
        measure: str,
        value: float,
        unit: str = "s",
        baseline: float | None = None,
        baseline_name: str | None = None,
        target: str | None = None,
        note: str | None = None,
    ) -> Figure:
        """Record a figure; the ratio to ``baseline`` is computed here (None without one, or a zero baseline)."""
        ratio = float(value) / float(baseline) if baseline not in (None, 0) else None
        figure = Figure(measure, float(value), unit, None if baseline is None else float(baseline), baseline_name,
                        ratio, target, note)  # fmt: skip
        self.figures.append(figure)
        return figure

    def table(self) -> str:
        """The figures as a plain-text table (one row per figure)."""
        header = ("measure", "value", "baseline", "ratio", "target")
        rows = [header]
        for f in self.figures:
            base = "" if f.baseline is None else f"{_fmt(f.baseline)} {f.unit} ({f.baseline_name or 'baseline'})"
            rows.append((f.measure, f"{_fmt(f.value)} {f.unit}", base,
                         "" if f.ratio is None else f"{f.ratio:.2f}x", f.target or ""))  # fmt: skip
        widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
        lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]
        lines.insert(1, "  ".join("-" * w for w in widths))
        return "\n".join(lines)

    def as_dict(self) -> dict:
        load = os.getloadavg() if hasattr(os, "getloadavg") else None
        return {
            "benchmark": self.name,
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "smoke": self.smoke,
            "settings": self.settings,
            "machine": {"cpu_count": os.cpu_count(), "load_average": list(load) if load else None,
                        "python": platform.python_version(), "platform": platform.platform()},  # fmt: skip
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started)),
            "seconds": round(time.time() - self.started, 3),
            "figures": [asdict(f) for f in self.figures],
        }

    def finish(self) -> None:
        """Print the table (marked as a smoke run when it is one) and write the JSON file if asked."""
        smoke_note = " (smoke run: sizes too small for the figures to mean anything)" if self.smoke else ""
        print(f"== {self.name}{smoke_note}")
        print(self.table())
        if self.json_path is not None:
            self.json_path.parent.mkdir(parents=True, exist_ok=True)
            self.json_path.write_text(json.dumps(self.as_dict(), indent=2) + "\n", encoding="utf-8")
            print(f"figures written to {self.json_path}")


def _fmt(x: float) -> str:
    if x == 0 or 0.01 <= abs(x) < 100_000:
        return f"{x:.3g}" if abs(x) < 100 else f"{x:,.0f}"
    return f"{x:.3g}"
