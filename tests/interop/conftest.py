"""Fixtures of the interop tests: the sample workspace pre-annotated by the real pipeline (a few clips), and the
outside tools, each in its own virtualenv under .cache/ (``make label-studio``, ``make datumaro``)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from v2c_data.pipeline.predict import PredictSettings, predict
from v2c_data.workspace import Workspace

ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / ".cache"
NUM_PREDICTED = 5


@pytest.fixture(scope="session")
def predicted_readonly(sample_workspace_readonly, tmp_path_factory) -> Path:
    """The sample workspace whose first labelled clips went through `v2c predict` (motion detector, tracks,
    selection; no namer, so the proposals' names come from the labels), made once per test session (the first
    pytest-xdist worker to need it makes it, under a lock). Do not modify it: use ``predicted_workspace``."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()  # every pytest-xdist worker's base temp is inside the session's
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "interop-predicted"
    done = folder.with_name("interop-predicted.done")
    with FileLock(folder.with_name("interop-predicted.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            shutil.copytree(sample_workspace_readonly.root, folder)
            predict(folder, PredictSettings(jobs=1), clip_ids=_first_labelled(Workspace.open(folder)), progress=False)
            done.touch()
    return folder


def _first_labelled(ws: Workspace) -> list[str]:
    clips = sorted(c["clip_id"] for c in ws.load_clips().to_pylist() if c["command"] and c["video_path"])
    return clips[:NUM_PREDICTED]


@pytest.fixture(scope="module")
def predicted_workspace(predicted_readonly, tmp_path_factory) -> Workspace:
    """A private copy of ``predicted_readonly`` for one test module; ``.predicted`` lists the predicted clips."""
    root = tmp_path_factory.mktemp("interop") / "ws"
    shutil.copytree(predicted_readonly, root)
    ws = Workspace.open(root)
    ws.predicted = _first_labelled(ws)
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
