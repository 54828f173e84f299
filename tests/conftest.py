"""Shared fixtures: the built sample workspace and the real SSv2 files when present."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

# One OpenMP / BLAS thread per process unless the caller says otherwise: under `pytest -n auto` every core already
# runs a worker (and its Ray, DataLoader or subprocess children), so torch's and sklearn's extra threads only spin
# waiting for each other (test_learn took half the CPU with one). Set before anything imports torch; subprocesses
# (benchmark smokes, notebook kernels, `make demo-check`, Ray workers) inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from v2c_data.sample import write_sample  # noqa: E402
from v2c_data.ssv2 import build_ssv2  # noqa: E402
from v2c_data.workspace import Workspace  # noqa: E402

REAL_SSV2 = Path(os.environ.get("V2C_SSV2_DIR", Path(__file__).resolve().parents[2] / "shared" / "ssv2"))


def build_sample_workspace(root: Path) -> Workspace:
    """Write the bundled sample into ``root`` and run the SSv2 build on it (with videos)."""
    paths = write_sample(root)
    build_ssv2(labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos, workspace=root)  # fmt: skip
    return Workspace.open(root)


def session_folder(tmp_path_factory) -> Path:
    """This test session's base temp folder, the same for every pytest-xdist worker of one ``pytest -n`` run
    (each worker's own base temp is a ``popen-gwN`` folder inside it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def sample_workspace_readonly(tmp_path_factory) -> Workspace:
    """The sample workspace, built once per test session (the first pytest-xdist worker to need it builds it
    under a lock, the others wait and open the same folder). Do not modify it: use ``sample_workspace``."""
    from filelock import FileLock

    folder = session_folder(tmp_path_factory) / "sample"
    built = folder.with_name("sample.built")  # written last: a worker that failed mid-build leaves none
    with FileLock(folder.with_name("sample.lock")):
        if not built.exists():
            shutil.rmtree(folder, ignore_errors=True)
            build_sample_workspace(folder / "ws")
            built.touch()
    return Workspace.open(folder / "ws")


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

# Rough CPU seconds of the costliest work units (a test file, or one test of SPREAD_FILES) on the 2-core machine, from
# per-test process-tree CPU (pytest-xdist workers, Ray, chromium and subprocesses included); only their order matters.
# `make test` hands the costliest waiting unit out first, so the long ones start early and the last minutes are many
# short files shared by both workers (each unit not named here counts a tenth of a second per test). A unit missing
# here is handed out late: a heavy one left out makes a tail where one worker runs it and the other idles.
SMOKE = "tests/test_benchmarks.py::test_smoke_run_prints_its_table_and_writes_json"
BREAKS = "tests/test_benchmarks.py::test_smoke_run_fails_when_the_measured_code_breaks"
UNIT_SECONDS = {
    "tests/test_run.py": 126, "tests/review/test_browser.py": 105, "tests/review/test_browser_intent.py": 75,
    "tests/review/test_browser_restart.py": 65, "tests/pipeline/test_predict.py": 56,
    "tests/test_evaluate_notebook.py": 40, "tests/pipeline/test_detect_hands.py": 38, "tests/test_demo.py": 36,
    "tests/test_evaluate.py": 30, "tests/action/test_train.py": 28, f"{SMOKE}[bench_evaluate]": 27,
    f"{SMOKE}[bench_run]": 26, "tests/test_learn.py": 22, f"{SMOKE}[bench_predict]": 20,
    "tests/pipeline/test_embed.py": 20, "tests/test_export.py": 18, f"{SMOKE}[bench_loop]": 16,
    f"{SMOKE}[bench_review_browser]": 15, "tests/action/test_model.py": 14, f"{SMOKE}[bench_action]": 13,
    "tests/pipeline/test_detect_zero_shot.py": 12, "tests/review/test_team.py": 12, f"{SMOKE}[bench_predict_cli]": 12,
    f"{SMOKE}[bench_review]": 8.5, "tests/test_export_diff.py": 7.5, "tests/test_core_imports.py": 7.4,
    f"{SMOKE}[bench_agreement]": 7.3, "tests/test_ssv2.py": 22, f"{BREAKS}[bench_review]": 6.8,
    "tests/review/test_app.py": 6.7, f"{SMOKE}[bench_ingest]": 6.2, "tests/test_browser_video.py": 5.3,
    "tests/test_notebooks.py": 5.1, "tests/test_video.py": 5.0, "tests/review/test_store.py": 4.8,
    "tests/pipeline/test_keyframes.py": 4.8, "tests/test_cli.py": 4.6, "tests/test_sample.py": 4.6,
    f"{SMOKE}[bench_store]": 4.2, "tests/test_wheel.py": 16, "tests/test_docs.py": 8,
}  # fmt: skip


@pytest.hookimpl(optionalhook=True)  # pytest-xdist's hook: without xdist (`-p no:xdist`) it is simply not called
def pytest_xdist_make_scheduler(config, log):
    """``pytest -n N --dist loadfile`` (how ``make test`` runs the suite) keeps each test file on one worker, so its
    module fixtures (a Ray cluster, a review server, METEOR's JVM, a pre-annotated sample) start once; the benchmark
    smoke runs, each its own subprocess and the longest tests, are spread over the workers instead (one worker
    taking them all would leave the others idle). xdist's own ``loadgroup`` marks do not reach pytest 9's node ids.

    Two changes to xdist's order keep both workers busy to the end: the costliest waiting unit goes out first
    (``UNIT_SECONDS``; xdist orders by number of tests, which put the long single-test units last), and a worker
    gets its next unit only when it is down to its last test (xdist's "at most two left" let one worker queue
    up three long benchmark runs while the other ran out of work)."""
    if config.getoption("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class SpreadSubprocessFiles(LoadFileScheduling):
        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            return nodeid if path in SPREAD_FILES else path

        def _assign_work_unit(self, node) -> None:
            def cost(scope: str) -> float:
                return UNIT_SECONDS.get(scope, 0.1 * len(self.workqueue[scope]))

            self.workqueue.move_to_end(max(self.workqueue, key=cost), last=False)
            super()._assign_work_unit(node)

        def _reschedule(self, node) -> None:
            # A worker runs a test once it knows the next one (for fixture teardown), so one queued test is the least.
            if not node.shutting_down and self.workqueue and self._pending_of(self.assigned_work[node]) > 1:
                return
            super()._reschedule(node)

    return SpreadSubprocessFiles(config, log)
