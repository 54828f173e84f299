"""`make demo` as a newcomer runs it: the Makefile's own steps, a relative workspace, from the repository root.

The Makefile's ``VENV`` points at a folder of two shims (``python`` and ``v2c`` running this interpreter on
this checkout), so the recipes run unchanged without installing anything.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from demo_check import demo_check

from v2c_data.testing import opencv_doc_clip
from v2c_data.workspace import Workspace

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


@pytest.fixture()
def venv(tmp_path) -> Path:
    """A stand-in for the Makefile's virtualenv: ``bin/python``, ``bin/v2c`` and the install stamp."""
    root = tmp_path / "venv"
    (root / "bin").mkdir(parents=True)
    env = f"PYTHONPATH={REPO}${{PYTHONPATH:+:$PYTHONPATH}}"
    (root / "bin" / "python").write_text(f'#!/bin/sh\n{env} exec {sys.executable} "$@"\n')
    (root / "bin" / "v2c").write_text(f'#!/bin/sh\n{env} exec {sys.executable} -m v2c_data.cli "$@"\n')
    for shim in (root / "bin").iterdir():
        shim.chmod(0o755)
    (root / ".core").touch()
    (root / ".real").touch()  # the real-footage detector's install: this interpreter has it (or its tests skip)
    return root


def make(venv: Path, workspace: Path, *targets: str) -> str:
    """Run ``make TARGETS`` in the repository root with ``WS`` given relative to it, as a user would type it."""
    relative = os.path.relpath(workspace, REPO)
    assert not Path(relative).is_absolute()
    done = subprocess.run(["make", *targets, f"VENV={venv}", f"WS={relative}"], cwd=REPO, capture_output=True,
                          text=True, timeout=1200)  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_make_demo_check_with_a_relative_workspace(venv, tmp_path):
    workspace = tmp_path / "demo-workspace"
    out = make(venv, workspace, "demo-check")
    real = 2 if opencv_doc_clip("cup.mp4", tmp_path) and opencv_doc_clip("box.mp4", tmp_path) else 0  # beside it
    assert "no_video" not in out and f"demo check passed: {77 + real} clips predicted" in out
    assert f"page 200; first clip {'self' if real else 'ssv2'}:" in out  # the queue opens on real footage
    clips = Workspace.open(workspace).load_clips()
    ssv2 = [row["video_path"] for row in clips.to_pylist() if row["source"] == "ssv2" and row["video_path"]]
    assert ssv2 and all(p.startswith("sources/ssv2/videos/") for p in ssv2)


@pytest.mark.slow
def test_the_demo_workspace_moved_after_the_build_still_works(venv, sample_workspace_readonly, tmp_path):
    # The test run's sample workspace is what `make demo-build` writes (`v2c sample` and `v2c ssv2 build` with the
    # same defaults; the test above runs demo-build itself): built in another folder, then copied here and moved.
    built = tmp_path / "here" / "demo-workspace"
    shutil.copytree(sample_workspace_readonly.root, built)
    moved = tmp_path / "elsewhere" / "copy"
    moved.parent.mkdir()
    shutil.move(built, moved)
    out = make(venv, moved, "demo-predict")
    assert "no_video" not in out
    seen = demo_check(moved)
    assert seen["predicted"] == 77 and seen["video_bytes"] > 1000
