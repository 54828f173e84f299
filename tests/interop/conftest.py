"""Fixtures of the interop tests: the sample workspace pre-annotated by the real pipeline (a few clips), and the
outside tools, each in its own virtualenv under .cache/ (``make label-studio``, ``make datumaro``)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from v2c_data.pipeline.predict import PredictSettings, predict
from v2c_data.workspace import Workspace

ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / ".cache"
NUM_PREDICTED = 5


@pytest.fixture(scope="module")
def predicted_workspace(sample_workspace_readonly, tmp_path_factory) -> Workspace:
    """A private copy of the sample workspace whose first labelled clips went through `v2c predict` (motion
    detector, tracks, selection; no namer, so the proposals' names come from the labels)."""
    root = tmp_path_factory.mktemp("interop") / "ws"
    shutil.copytree(sample_workspace_readonly.root, root)
    ws = Workspace.open(root)
    clips = sorted(c["clip_id"] for c in ws.load_clips().to_pylist() if c["command"] and c["video_path"])
    predict(ws.root, PredictSettings(jobs=1), clip_ids=clips[:NUM_PREDICTED], progress=False)
    ws.predicted = clips[:NUM_PREDICTED]
    return ws


@pytest.fixture(scope="session")
def tool_python():
    """``tool_python(NAME)``: the interpreter of ``.cache/venv-NAME`` (made by ``make NAME``), or the test skips."""

    def find(name: str) -> Path:
        python = CACHE / f"venv-{name}" / "bin" / "python"
        if not python.is_file():
            pytest.skip(f"{python} missing: `make {name}` installs it (make test does)")
        return python

    return find


@pytest.fixture(scope="session")
def tool_cache() -> Path:
    """The project's .cache/ folder (the tools' virtualenvs and the Label Studio template live there)."""
    return CACHE
