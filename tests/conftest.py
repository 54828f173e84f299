"""Shared fixtures: the built sample workspace and the real SSv2 files when present."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from v2c_data.sample import write_sample
from v2c_data.ssv2 import build_ssv2
from v2c_data.workspace import Workspace

REAL_SSV2 = Path(os.environ.get("V2C_SSV2_DIR", Path(__file__).resolve().parents[2] / "shared" / "ssv2"))


def build_sample_workspace(root: Path) -> Workspace:
    """Write the bundled sample into ``root`` and run the SSv2 build on it (with videos)."""
    paths = write_sample(root)
    build_ssv2(labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos, workspace=root)  # fmt: skip
    return Workspace.open(root)


@pytest.fixture(scope="session")
def sample_workspace_readonly(tmp_path_factory) -> Workspace:
    """The sample workspace, built once per session. Do not modify it: use ``sample_workspace``."""
    return build_sample_workspace(tmp_path_factory.mktemp("sample") / "ws")


@pytest.fixture()
def sample_workspace(sample_workspace_readonly, tmp_path) -> Workspace:
    """A private copy of the built sample workspace, safe to modify."""
    root = tmp_path / "ws"
    shutil.copytree(sample_workspace_readonly.root, root)
    return Workspace.open(root)


@pytest.fixture(scope="session")
def real_ssv2() -> Path:
    """The real SSv2 files beside the checkout (``../shared/ssv2``, or ``$V2C_SSV2_DIR``); skip when absent."""
    if not (REAL_SSV2 / "something-something-v2-validation.json").is_file():
        pytest.skip(f"real SSv2 files not found at {REAL_SSV2}")
    return REAL_SSV2


# Test files whose tests are independent subprocess runs: under `pytest -n` their tests spread over the workers.
SPREAD_FILES = ("tests/test_benchmarks.py",)


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: without xdist (`-p no:xdist`) it is simply not called
def pytest_xdist_make_scheduler(config, log):
    """``pytest -n N --dist loadfile`` (how ``make test`` runs the suite) keeps each test file on one worker, so its
    module fixtures (a Ray cluster, a review server, METEOR's JVM, a pre-annotated sample) start once; the benchmark
    smoke runs, each its own subprocess and the longest tests, are spread over the workers instead (one worker
    taking them all would leave the others idle). xdist's own ``loadgroup`` marks do not reach pytest 9's node ids."""
    if config.getoption("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SpreadSubprocessFiles(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            return nodeid if path in SPREAD_FILES else path

    return SpreadSubprocessFiles(config, log)
