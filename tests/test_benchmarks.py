"""Every benchmark script still runs: each ``benchmarks/bench_*.py`` at ``--smoke`` size, its table and JSON checked.

The scripts are found by glob, so a new one is covered without editing this file. ``--smoke`` sizes make the
figures meaningless; nothing here asserts on time, only that the script runs through and reports.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(ROOT.glob("benchmarks/bench_*.py"))

HEADER = re.compile(r"^measure\s+value\s+baseline\s+ratio\s+target$")

# A deliberate break in a scratch copy of the package that a benchmark must notice: (script, file, text in that
# file, its replacement, a word the failure must name). Each shows that the script's smoke run fails when the
# code it measures changes under it, as a refactor would.
BREAKAGES = [
    ("bench_select", "v2c_data/pipeline/select.py", "def select_batch(", "def select_batch_renamed(", "select_batch"),
    ("bench_review", "v2c_data/review/api.py", "    def decide(self, body: dict, reviewer: str)",
     "    def decide_renamed(self, body: dict, reviewer: str)", "/decide: HTTP 500"),
]


def run_benchmark(script: Path, *args: str, pythonpath: Path = ROOT) -> subprocess.CompletedProcess:
    """Run ``script`` as a user would (``python benchmarks/bench_X.py ...`` from the repository root)."""
    env = {**os.environ, "PYTHONPATH": str(pythonpath)}
    return subprocess.run([sys.executable, str(script.relative_to(ROOT)), *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def scripts() -> list:
    """Every script as a test parameter named after it."""
    return [pytest.param(script, id=script.stem) for script in SCRIPTS]


def _real_footage() -> bool:
    """Whether the real test footage (never shipped) is beside the checkout or at ``$V2C_REAL_DIR``."""
    real = Path(os.environ.get("V2C_REAL_DIR") or ROOT.parent / "shared" / "real")
    return (real / "something_else" / "videos").is_dir()


NEEDS_REAL_FOOTAGE = {"bench_real"}


def smoke_scripts() -> list:
    """:func:`scripts`, those that measure real footage skipped where it is absent."""
    skip = pytest.mark.skipif(not _real_footage(), reason="no real footage at ../shared/real or $V2C_REAL_DIR")
    return [pytest.param(script, id=script.stem, marks=[skip] if script.stem in NEEDS_REAL_FOOTAGE else [])
            for script in SCRIPTS]  # fmt: skip


def test_every_script_is_found():
    names = {script.stem for script in SCRIPTS}
    assert {"bench_build", "bench_select", "bench_store", "bench_evaluate", "bench_action", "bench_review",
            "bench_review_browser", "bench_ingest", "bench_predict", "bench_agreement"} <= names  # fmt: skip


@pytest.mark.parametrize("script", smoke_scripts())
def test_smoke_run_prints_its_table_and_writes_json(script, tmp_path):
    json_path = tmp_path / "figures.json"
    done = run_benchmark(script, "--smoke", "--json", str(json_path))
    assert done.returncode == 0, f"{script.name} --smoke exited {done.returncode}:\n{done.stderr[-4000:]}"
    lines = done.stdout.splitlines()
    assert any(HEADER.match(line) for line in lines), f"{script.name} printed no figure table:\n{done.stdout}"

    report = json.loads(json_path.read_text(encoding="utf-8"))
    assert report["smoke"] is True
    machine = report["machine"]
    assert isinstance(machine["cpu_count"], int) and machine["cpu_count"] >= 1
    assert len(machine["load_average"]) == 3
    figures = report["figures"]
    assert figures, f"{script.name} reported no figures"
    for figure in figures:
        assert {"measure", "value", "baseline", "ratio"} <= figure.keys()
        assert math.isfinite(figure["value"]), figure
        if figure["baseline"]:
            assert figure["ratio"] == pytest.approx(figure["value"] / figure["baseline"]), figure
        assert any(line.startswith(figure["measure"]) for line in lines), f"{figure['measure']} not in the table"
    assert any(figure["baseline"] is not None for figure in figures), f"{script.name}: no same-run baseline"


@pytest.mark.parametrize("script", scripts())
def test_help_says_what_it_measures(script):
    done = run_benchmark(script, "--help")
    assert done.returncode == 0, done.stderr
    assert "--smoke" in done.stdout and "--json" in done.stdout, f"{script.name} lacks the shared flags"
    source = script.read_text(encoding="utf-8")
    first_line = source.split('"""')[1].strip().splitlines()[0]
    assert " ".join(first_line.split()) in " ".join(done.stdout.split()), f"{script.name} --help:\n{done.stdout}"


@pytest.mark.parametrize(("name", "path", "old", "new", "named"), BREAKAGES, ids=[b[0] for b in BREAKAGES])
def test_smoke_run_fails_when_the_measured_code_breaks(name, path, old, new, named, tmp_path):
    shutil.copytree(ROOT / "v2c_data", tmp_path / "v2c_data", ignore=shutil.ignore_patterns("__pycache__"))
    broken = tmp_path / path
    text = broken.read_text(encoding="utf-8")
    assert text.count(old) == 1, f"{path} no longer holds {old!r}: update BREAKAGES"
    broken.write_text(text.replace(old, new), encoding="utf-8")
    done = run_benchmark(ROOT / "benchmarks" / f"{name}.py", "--smoke", "--json", str(tmp_path / "x.json"),
                         pythonpath=tmp_path)  # fmt: skip
    assert done.returncode != 0, f"{name} --smoke still passed with {old!r} broken in {path}:\n{done.stdout}"
    assert named in done.stderr, f"{name} failed, but not over {named!r}:\n{done.stderr[-4000:]}"
    assert not (tmp_path / "x.json").exists()
