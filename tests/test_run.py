"""The executors (v2c_data.run): the local pool and Ray Data give the same results, classify errors the same way,
survive a killed worker and a hanging item, and a predict run moves between them (resume, Ctrl+C)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from v2c_data.pipeline.predict import PredictSettings, RunPaths, load_predictions, predict
from v2c_data.run import (
    Executor,
    ModelStage,
    RemoteTraceback,
    RunError,
    RunStats,
    TaskBug,
    TaskTimeout,
    WorkerCrashed,
    map_items,
    ray_resources,
)
from v2c_data.testing import CountingModel, crash_always, crash_once, touch
from v2c_data.workspace import Workspace

NUM_CLIPS = 6  # of the sample's 77: enough for several parts and blocks, quick on 2 cores


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray (2 CPUs, no dashboard, a short temp dir) for the whole module; its address."""
    ray = pytest.importorskip("ray")
    temp_dir = tempfile.mkdtemp(prefix="r", dir="/tmp")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=temp_dir, logging_level="ERROR", log_to_driver=False,
             configure_logging=False)  # fmt: skip
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()
    shutil.rmtree(temp_dir, ignore_errors=True)


def executor(kind: str, jobs: int = 2) -> Executor:
    return Executor(kind, jobs)


@pytest.fixture(params=["local", "ray"])
def kind(request) -> str:
    """Each executor in turn (Ray: on the module's cluster)."""
    if request.param == "ray":
        request.getfixturevalue("ray_cluster")
    return request.param


# ---- the executors, item by item -----------------------------------------------------------------------
def test_a_hanging_item_times_out_and_does_not_stall_the_rest(kind):
    # The hanging item sleeps an hour, far past pytest's 900 s timeout: that the run returns at all shows the item
    # was killed, not awaited (no wall-clock assertion, so a loaded machine cannot fail it).
    stats = RunStats()
    results = dict(map_items(time.sleep, [(0.05,), (3600,), (0.05,)], executor(kind), timeout_s=2, stats=stats))
    assert results[0] is None and results[2] is None
    assert isinstance(results[1], TaskTimeout) and results[1].reason == "timeout" and "3600" in str(results[1])
    assert stats.stages["work"]["items"] == 3 and stats.stages["work"]["failed"] == 1
    assert stats.executor == kind and stats.cluster_resources["CPU"] >= 1


def test_bad_input_is_a_result_and_a_bug_stops_the_run_with_its_traceback(kind, tmp_path):
    missing = str(tmp_path / "missing.webm")
    [(_, result)] = map_items(open, [(missing,)], executor(kind))
    assert isinstance(result, FileNotFoundError) and missing in str(result)
    with pytest.raises(TaskBug, match="x: ValueError: invalid literal") as caught:
        list(map_items(int, [("7",), ("x",)], executor(kind)))
    assert isinstance(caught.value.__cause__, RemoteTraceback)
    assert "Traceback (most recent call last)" in str(caught.value.__cause__)


def test_a_bug_in_this_process_keeps_its_own_traceback():
    with pytest.raises(TaskBug) as caught:
        list(map_items(int, [("x",)], Executor("local", 1)))
    assert isinstance(caught.value.__cause__, ValueError)


@pytest.mark.parametrize("timeout_s", [None, 60], ids=["in-worker", "guarded"])
def test_a_killed_worker_loses_and_duplicates_no_item(kind, timeout_s, tmp_path):
    """kill -9 of the worker running item 5 (once): Ray retries its task, the local pool the item."""
    tasks = [(str(tmp_path / f"marker-{i}"), i) for i in range(12)]
    for marker, i in tasks:
        if i != 5:
            Path(marker).touch()  # only item 5 kills its worker
    got = list(map_items(crash_once, tasks, executor(kind), timeout_s=timeout_s))
    assert sorted(index for index, _ in got) == list(range(12))
    assert dict(got) == {i: i for i in range(12)}
    assert (tmp_path / "marker-5").exists()


def test_an_item_that_kills_its_worker_every_time_is_a_crashed_item(kind):
    """Retried once, then recorded (a file that segfaults its decoder); the other items are unaffected."""
    results = dict(map_items(crash_always, [(1,)], executor(kind), timeout_s=30))
    assert isinstance(results[0], WorkerCrashed) and results[0].reason == "worker_crashed"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts processes in /proc (Linux)")
def test_a_local_pool_starts_no_more_workers_than_tasks_forked_with_the_preloaded_modules():
    """Issue 22: one clip with four jobs is one worker (a phone clip's run paid for three idle imports); the
    workers are forks of a forkserver that imported the modules given to preload_worker_modules (in a new
    process: this one's server may have started with other modules)."""
    script = (
        "from v2c_data.run import map_guarded, preload_worker_modules\n"
        "from v2c_data.testing import worker_siblings\n"
        "preload_worker_modules(['v2c_data.pipeline.analyse'])\n"
        "print(list(map_guarded(worker_siblings, [()], jobs=4, timeout_s=60)))\n"
        "print(all(count <= 2 for _, (count, _) in map_guarded(worker_siblings, [()] * 3, jobs=2, timeout_s=60)))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.splitlines() == ["[(0, (1, True))]", "True"], out.stderr


def test_a_free_worker_has_its_next_task_while_the_caller_handles_a_result(tmp_path):
    """Issue 22: a worker gets its next clip before the caller writes the last one's result, not after (it sat
    idle while predict wrote rows and crops). The caller holds result 0 here; task 1 starts all the same."""
    from v2c_data.run import map_guarded

    markers = [str(tmp_path / f"started-{i}") for i in range(3)]
    results = map_guarded(touch, [(m,) for m in markers], jobs=1, timeout_s=60)
    assert next(results) == (0, markers[0])
    for _ in range(600):  # up to a minute for the worker to start task 1
        if Path(markers[1]).exists():
            break
        time.sleep(0.1)
    assert Path(markers[1]).exists(), "the worker got no task while the caller held a result"
    assert list(results) == [(1, markers[1]), (2, markers[2])]


def test_model_stage_is_loaded_once_and_sees_only_successes(kind):
    model = ModelStage("scale", CountingModel, (10,), batch_size=3)
    stats = RunStats()
    got = dict(map_items(abs, [(-i,) for i in range(7)], executor(kind), models=[model], stats=stats))
    assert sorted(value for value, _ in got.values()) == [10 * i for i in range(7)]
    assert len({instance for _, instance in got.values()}) == 1  # one process / one actor loaded it
    assert stats.stages["scale"]["items"] == 7


def test_resources_fit_two_cores_with_a_model_actor():
    tasks, [actor] = ray_resources({"CPU": 2.0}, 2, [ModelStage("name", CountingModel, (1,))])
    assert 2 * tasks["num_cpus"] + actor["num_cpus"] * actor["actors"] <= 2.0
    _, [gpu_actor] = ray_resources({"CPU": 8.0, "GPU": 2.0}, 8, [ModelStage("name", CountingModel, (1,))])
    assert gpu_actor["num_gpus"] == 1 and gpu_actor["actors"] == 2


def test_ray_items_are_striped_over_equal_blocks_each_returned_once(ray_cluster):
    """Issue 22: a few large blocks (Ray Data's scheduler round trip between a worker's blocks cost more than a
    clip), items striped over them so the blocks cost the same; without a model stage the items' dataset runs
    without Ray Data's per-operator reservation and downstream backpressure (they held the second task back), the
    global DataContext untouched."""
    from ray.data import DataContext

    from v2c_data.run import RAY_BLOCK_ROWS, _ray_blocks, _ray_dataset

    assert _ray_blocks(1000, 2) == 16 and _ray_blocks(1000, 2) % 2 == 0 and 1000 / 16 <= RAY_BLOCK_ROWS
    assert _ray_blocks(10**6, 64) * RAY_BLOCK_ROWS >= 10**6 and _ray_blocks(3, 8) == 3
    ray = pytest.importorskip("ray")
    context = DataContext.get_current()
    before = context.op_resource_reservation_enabled
    alone, staged = (_ray_dataset(ray, [{"index": 0}], 1, reserve=r) for r in (False, True))
    assert alone.context.op_resource_reservation_enabled is False and staged.context.op_resource_reservation_enabled
    assert alone.context.downstream_capacity_backpressure_ratio is None
    assert staged.context.downstream_capacity_backpressure_ratio == context.downstream_capacity_backpressure_ratio
    assert context.op_resource_reservation_enabled == before
    got = list(map_items(abs, [(-i,) for i in range(37)], Executor("ray", 2)))
    assert sorted(got) == [(i, i) for i in range(37)]


def test_an_unreachable_ray_address_is_refused_at_once():
    from v2c_data.run import _check_reachable

    with pytest.raises(RunError, match="Ray at 127.0.0.1:1: cannot connect"):
        _check_reachable("127.0.0.1:1")
    with pytest.raises(RunError, match="expected HOST:PORT"):
        _check_reachable("headnode")


def test_a_ray_that_does_not_start_is_one_line_with_what_to_try(tmp_path):
    pytest.importorskip("ray")
    ws = Workspace.create(tmp_path / "ws")
    env = {**os.environ, "RAY_TMPDIR": "/proc/v2c-no-such-dir"}  # a real start failure: no session folder
    env.pop("RAY_ADDRESS", None)
    done = subprocess.run([sys.executable, "-m", "v2c_data.cli", "predict", str(ws.root), "--executor", "ray"],
                          capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    [line] = done.stderr.strip().splitlines()
    assert line.startswith("error: Ray did not start on this machine (") and "v2c-no-such-dir" in line
    assert "try again" in line and "--ray-address" in line and "--executor local" in line


def test_executor_options_are_checked():
    with pytest.raises(RunError, match="expected one of local, ray"):
        Executor("dask")
    with pytest.raises(RunError, match="--ray-address needs --executor ray"):
        Executor("local", ray_address="127.0.0.1:6379")


# ---- predict on both executors -------------------------------------------------------------------------
def _copy(ws: Workspace, root: Path) -> Path:
    shutil.copytree(ws.root, root)
    return root


def _clip_ids(ws: Workspace) -> list[str]:
    return sorted(ws.load_clips()["clip_id"].to_pylist())[:NUM_CLIPS]


def _settings(kind: str, **options) -> PredictSettings:
    return PredictSettings(run="r", executor=kind, jobs=2, flush_every=3, **options)


@pytest.fixture(scope="module")
def local_run(sample_workspace_readonly, tmp_path_factory):
    """The reference: a local run over NUM_CLIPS clips of a copy of the sample workspace; its rows."""
    root = _copy(sample_workspace_readonly, tmp_path_factory.mktemp("local") / "ws")
    predict(root, _settings("local"), clip_ids=_clip_ids(sample_workspace_readonly), progress=False)
    return pq.read_table(root / "predictions" / "r.parquet")


def test_ray_and_local_predictions_are_equal_row_by_row(ray_cluster, local_run, sample_workspace_readonly, tmp_path):
    root = _copy(sample_workspace_readonly, tmp_path / "ws")
    report = predict(root, _settings("ray"), clip_ids=_clip_ids(sample_workspace_readonly), progress=False)
    table = pq.read_table(root / "predictions" / "r.parquet")
    assert report["new"] == NUM_CLIPS and table.num_rows == NUM_CLIPS
    assert table.to_pylist() == local_run.to_pylist()
    assert table.schema.metadata == local_run.schema.metadata  # same run settings: either may resume the other
    stored = json.loads((root / "predictions" / "r.json").read_text())
    assert stored["executor"] == "ray" and stored["cluster_resources"]["CPU"] == 2.0
    assert {"analyse", "write", "wall"} <= set(stored["stage_seconds"])


@pytest.mark.parametrize(("first", "then"), [("ray", "local"), ("local", "ray")])
def test_a_run_resumes_on_the_other_executor(ray_cluster, local_run, sample_workspace_readonly, tmp_path, first,
                                             then):  # fmt: skip
    root = _copy(sample_workspace_readonly, tmp_path / "ws")
    ids = _clip_ids(sample_workspace_readonly)
    predict(root, _settings(first), clip_ids=ids[:2], progress=False)
    report = predict(root, _settings(then), clip_ids=ids, progress=False)
    assert (report["new"], report["skipped"]) == (NUM_CLIPS - 2, 2)
    assert pq.read_table(root / "predictions" / "r.parquet").to_pylist() == local_run.to_pylist()


@pytest.mark.parametrize(("first", "then"), [("ray", "local"), ("local", "ray")])
def test_ctrl_c_keeps_the_parts_and_the_other_executor_finishes_the_run(ray_cluster, local_run,
                                                                        sample_workspace_readonly, tmp_path, first,
                                                                        then):  # fmt: skip
    """SIGINT to a run (on Ray: `--ray-address` of the module's cluster) after its first part: the parts stay,
    the lock is free, and the other executor resumes from them to the same rows as the reference."""
    root = _copy(sample_workspace_readonly, tmp_path / "ws")
    ids = _clip_ids(sample_workspace_readonly)
    address = ray_cluster if first == "ray" else None
    # After its first part (3 clips) the run waits for the SIGINT, so the kill never comes after the last clip,
    # however loaded the machine.
    # The child takes SIGINT as a terminal's Ctrl+C does (default handler, not blocked, whatever the test process
    # inherited) and dumps its threads on SIGUSR1, so a run that does not end says where it waits.
    code = ("import faulthandler, signal, sys, time; import v2c_data.pipeline.predict as p; "
            "signal.signal(signal.SIGINT, signal.default_int_handler); "
            "signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT]); "
            "faulthandler.register(signal.SIGUSR1, all_threads=True); "
            "write = p.write_part; p.write_part = lambda *args: (write(*args), time.sleep(600)); "
            "p.predict(sys.argv[1], p.PredictSettings(run='r', executor=sys.argv[2], ray_address=sys.argv[3] or None, "
            "jobs=1, flush_every=3), clip_ids=sys.argv[4:], progress=False)")  # fmt: skip
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    child = subprocess.Popen([sys.executable, "-c", code, str(root), first, address or "", *ids], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
    parts = RunPaths.of(Workspace.open(root), "r").parts
    deadline = time.monotonic() + 120
    while not list(parts.glob("part-*.parquet")) and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    child.send_signal(signal.SIGINT)
    try:
        output = child.communicate(timeout=180)[0].decode(errors="replace")
    except subprocess.TimeoutExpired:
        child.send_signal(signal.SIGUSR1)  # its threads' stacks, then stop it
        time.sleep(3)
        child.kill()
        output = child.communicate()[0].decode(errors="replace")
        pytest.fail(f"the run did not end within 180 s of SIGINT; its output and threads:\n{output}")
    assert child.returncode != 0, output  # interrupted, not finished
    assert "KeyboardInterrupt" in output
    assert not (root / "predictions" / "r.parquet").exists()
    kept = load_predictions(root, "r")
    assert kept.num_rows == 3 and len(set(kept["clip_id"].to_pylist())) == kept.num_rows < NUM_CLIPS
    report = predict(root, _settings(then), clip_ids=ids, progress=False)  # the lock was released
    assert report["skipped"] == kept.num_rows
    assert pq.read_table(root / "predictions" / "r.parquet").to_pylist() == local_run.to_pylist()


def test_a_clip_past_its_timeout_is_a_failed_row(kind, sample_workspace):
    """A per-clip timeout shorter than any decode: each clip is recorded failed (reason timeout), none stalls."""
    ids = _clip_ids(sample_workspace)[:2]
    report = predict(sample_workspace.root, _settings(kind, timeout_s=0.01), clip_ids=ids, progress=False)
    assert report["statuses"] == {"failed": 2} and report["reasons"] == {"timeout": 2}
    rows = load_predictions(sample_workspace, "r").to_pylist()
    assert all("no result after 0.01 s" in row["detail"] for row in rows)


def test_action_testing_on_ray_equals_local(ray_cluster, sample_workspace, tmp_path):
    """`v2c test-action --executor ray`: decode tasks and a TSM actor give the local DataLoader's predictions."""
    torch = pytest.importorskip("torch")
    from v2c_data import schema
    from v2c_data.action.model import TSM
    from v2c_data.action.test import run_action_test
    from v2c_data.export import export_workspace
    from v2c_data.workspace import read_parquet

    export_dir = export_workspace(sample_workspace, "v1").path
    torch.manual_seed(0)
    weights = tmp_path / "tsm.pth"
    torch.save(TSM(num_segments=2).state_dict(), weights)
    common = {"splits": ("test",), "num_crops": 1, "num_segments": 2, "crop_size": 32, "batch_size": 4}
    local = run_action_test(weights, export_dir, out=tmp_path / "local.parquet", workers=0, **common)
    on_ray = run_action_test(weights, export_dir, out=tmp_path / "ray.parquet", workers=2, executor="ray", **common)
    assert on_ray.metrics == local.metrics and local.metrics["test"]["n"] > 0
    mine, theirs = (read_parquet(r.predictions_path, schema.ACTION_PREDICTIONS).to_pylist() for r in (on_ray, local))
    assert [(r["clip_id"], r["action_id"]) for r in mine] == [(r["clip_id"], r["action_id"]) for r in theirs]
    assert [r["action_score"] for r in mine] == pytest.approx([r["action_score"] for r in theirs], abs=1e-5)


def test_a_model_that_cannot_load_is_a_one_line_error_on_both(kind):
    from v2c_data.pipeline.predict import NameStage
    from v2c_data.pipeline.vlm import NamerError

    with pytest.raises(NamerError, match="needs a model"):
        list(map_items(abs, [(1,)], executor(kind, 1), models=[ModelStage("name", NameStage, ("vlm:",))]))
