"""The review benchmark measures through the app's public API: a renamed handler makes its smoke run fail.

Shown once on a scratch copy of the package (issue 15), so a refactor that breaks the benchmark is caught.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import v2c_data

REPO = Path(__file__).resolve().parents[2]


def test_a_broken_handler_name_makes_the_review_benchmark_smoke_run_fail(tmp_path):
    scratch = tmp_path / "v2c_data"
    shutil.copytree(Path(v2c_data.__file__).parent, scratch, ignore=shutil.ignore_patterns("__pycache__"))
    app = scratch / "review" / "app.py"
    source = app.read_text(encoding="utf-8")
    assert source.count("    def decide(self, body: dict, reviewer: str) -> dict:") == 1
    app.write_text(source.replace("    def decide(self, body: dict, reviewer: str) -> dict:",
                                  "    def decide_renamed(self, body: dict, reviewer: str) -> dict:"), encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    result = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_review.py"), "--smoke"], env=env,
                            capture_output=True, text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert result.returncode != 0
    assert "/decide: HTTP 500" in result.stderr + result.stdout
