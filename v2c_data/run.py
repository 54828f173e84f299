"""Executors: run one per-item function over many items, on this machine (``local``) or on Ray Data (``ray``).

Both back ends take the same picklable module-level function and argument tuples, and yield
``(index, result)`` pairs as items finish (in any order, each index exactly once):

- ``local`` (the default): ``jobs`` worker processes on this machine. An item that runs past its timeout
  has its worker killed (and replaced) and yields :class:`TaskTimeout`; an item whose
  worker dies (a decoder segfault, ``kill -9``) is retried once in a fresh worker, then yields
  :class:`WorkerCrashed`. With one job and no timeout the work runs in this process.
- ``ray``: the items are a Ray Data dataset; the function runs in Ray tasks (``jobs`` at a time, fractional
  CPUs so that model actors and Ray's own tasks still fit a 2-core machine), each item in a guarded child
  process of the Ray worker when there is a timeout. Model stages (:class:`ModelStage`) are actor classes in
  ``map_batches``, loaded once per actor, with ``num_gpus=1`` when the cluster has GPUs. Ray retries a task
  whose worker died; results are de-duplicated by index, and an item Ray never returned yields
  :class:`WorkerCrashed`. Connects to ``ray_address`` or Ray's ``RAY_ADDRESS``, else starts Ray here.

Errors are classified the same way on both: only bad input (``OSError`` and its subclasses such as
:class:`~v2c_data.video.VideoError`, OpenCV's ``cv2.error``, a crashed worker) is yielded as the item's
result, for the caller to record as a failure row with its reason. Any other exception is a bug: the run
stops with :class:`TaskBug`, whose cause carries the worker's traceback (``v2c --debug`` prints it).

Ray is an optional extra (``pip install 'v2c-data[ray]'``); it is imported only by the ``ray`` back end.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import pickle
import signal
import socket
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait

from v2c_data.errors import V2CError

# OpenCV is imported where it is used (``cv2.error``, one thread per worker), not here: the main process of a
# command needs only its classes.

EXECUTORS = ("local", "ray")


def default_jobs() -> int:
    """Local workers when ``--jobs`` is not given: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)
MAX_FAILED_STARTS = 3  # workers that die before taking a task: the environment is broken, stop
CRASH_RETRIES = 1  # a task whose worker died is run once more before it is recorded as crashed
MODEL_ACTOR_CPUS = 0.25  # a model actor on a CPU-only cluster takes this share of a core from the tasks


class RunError(V2CError, RuntimeError):
    """The executor cannot run (unknown back end, Ray not installed, cluster unreachable)."""


class WorkerCrashed(V2CError, RuntimeError):
    """The worker process died (e.g. a decoder segfault) while working on a task."""

    reason = "worker_crashed"


class TaskTimeout(V2CError, TimeoutError):
    """A task ran past its timeout; the worker doing it was killed (and replaced). Bad input, like an
    ``OSError``: the item's result, with ``reason`` ``timeout``."""

    def __init__(self, message: str, reason: str = "timeout"):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):
        return type(self), (str(self), self.reason)


class TaskBug(V2CError, RuntimeError):
    """A task raised an exception that is not about its input (a bug): the run stops."""


class RemoteTraceback(Exception):
    """The traceback text of an exception raised in a worker process (the cause of a :class:`TaskBug`)."""

    def __str__(self) -> str:
        return "\n" + self.args[0]


def is_bad_input(err: BaseException) -> bool:
    """Whether ``err`` is about the item's input (a failure row), not a bug (which stops the run)."""
    from v2c_data._opencv import cv2

    return isinstance(err, OSError | cv2.error | WorkerCrashed)


def _what(task: Sequence) -> str:
    """The item a task is about (its first argument that is not the function)."""
    named = [arg for arg in task if not callable(arg)]
    return str(named[0]) if named else "task"


def _checked(task: Sequence, err: BaseException, trace: str | None) -> BaseException:
    """``err`` when it is bad input; else raise :class:`TaskBug` with the worker's traceback as its cause."""
    if is_bad_input(err):
        return err
    bug = TaskBug(f"{_what(task)}: {type(err).__name__}: {err} (a bug, not a bad file; v2c --debug shows the "
                  f"traceback)")  # fmt: skip
    raise bug from (RemoteTraceback(trace) if trace else err)


@dataclass(frozen=True)
class Executor:
    """Where per-item work runs: ``kind`` local or ray, ``jobs`` workers (None: this machine's cores locally,
    :func:`default_jobs`; the cluster's CPUs on Ray), ``ray_address`` of a running cluster (else
    ``RAY_ADDRESS``, else a Ray started here)."""

    kind: str = "local"
    jobs: int | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise RunError(f"executor {self.kind!r}: expected one of {', '.join(EXECUTORS)}")
        if self.ray_address and self.kind != "ray":
            raise RunError("--ray-address needs --executor ray")

    def alone(self, items: int) -> bool:
        """Whether one local worker has the machine for ``items`` tasks (one task, or ``jobs`` 1): only then do
        FFmpeg's decoder threads pay. Workers that keep every core busy decode on their own thread: the
        threads cost CPU (frame threads ~1.6x the CPU of one thread for a 1080p H.264 clip here) for the same
        frames, which every decoder gives bit for bit whatever its threads.

        >>> Executor(jobs=2).alone(1), Executor(jobs=1).alone(5), Executor(jobs=2).alone(2), Executor("ray").alone(1)
        (True, True, False, False)
        """
        return self.kind == "local" and min(self.jobs or default_jobs(), items) <= 1


@dataclass(frozen=True)
class ModelStage:
    """A model applied to the successful results in batches: ``cls(*args)`` once per process or actor, then
    ``instance(results) -> results`` (same length) per batch of ``batch_size``."""

    name: str
    cls: type
    args: tuple = ()
    batch_size: int = 8


@dataclass
class RunStats:
    """What a mapping did, for the run's JSON: per stage items, failures and busy seconds (summed over
    workers), the wall time, the executor and the cluster's resources."""

    executor: str = "local"
    cluster_resources: dict[str, float] = field(default_factory=dict)
    stages: dict[str, dict[str, float]] = field(default_factory=dict)
    wall_s: float = 0.0

    def add(self, stage: str, items: int = 0, failed: int = 0, seconds: float = 0.0) -> None:
        entry = self.stages.setdefault(stage, {"items": 0, "failed": 0, "seconds": 0.0})
        entry["items"] += items
        entry["failed"] += failed
        entry["seconds"] = round(entry["seconds"] + seconds, 4)

    def run_keys(self) -> dict:
        """The keys a run's JSON records: the executor, the cluster's resources, busy seconds per stage (summed
        over workers) and the run's wall time (``wall``)."""
        seconds = {stage: entry["seconds"] for stage, entry in self.stages.items()}
        return {"executor": self.executor, "cluster_resources": self.cluster_resources,
                "stage_seconds": {**seconds, "wall": round(self.wall_s, 3)}}  # fmt: skip


def stage_counts(stats: RunStats) -> str:
    """Done / failed per stage, for a progress bar: ``analyse 40 (2 failed) · write 32``."""
    parts = []
    for stage, entry in stats.stages.items():
        failed = int(entry["failed"])
        parts.append(f"{stage} {int(entry['items']) - failed}" + (f" ({failed} failed)" if failed else ""))
    return " · ".join(parts)


def progress_bar(enabled: bool = True):
    """A transient rich progress bar whose tasks carry a ``counts`` field (see :func:`stage_counts`); disabled,
    it shows nothing."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[counts]}"), TimeElapsedColumn()]  # fmt: skip
    return Progress(*columns, transient=True, disable=not enabled)


def map_items(
    fn: Callable,
    tasks: Sequence[tuple],
    executor: Executor = Executor(),
    *,
    timeout_s: float | None = None,
    models: Sequence[ModelStage] = (),
    stage: str = "work",
    stats: RunStats | None = None,
) -> Iterator[tuple[int, object]]:
    """Run ``fn(*task)`` for every task (then the ``models`` over the successful results) on ``executor``;
    yield ``(task_index, result_or_bad_input_exception)`` as items finish. A bug raises :class:`TaskBug`.

    ``fn`` and the models must be importable by name (module-level). ``stats`` (optional) is filled with
    per-stage items, failures and seconds.
    """
    stats = stats if stats is not None else RunStats()
    started = time.monotonic()
    try:
        if executor.kind == "ray":
            yield from _ray_map(fn, tasks, executor, timeout_s, models, stage, stats)
        else:
            yield from _local_map(fn, tasks, executor, timeout_s, models, stage, stats)
    finally:
        stats.wall_s = time.monotonic() - started


# ---- local: worker processes on this machine --------------------------------------------------------
def _timed(fn: Callable, *args):
    started = time.perf_counter()
    return fn(*args), time.perf_counter() - started


def _local_map(fn, tasks, executor, timeout_s, models, stage, stats) -> Iterator[tuple[int, object]]:
    jobs = executor.jobs or default_jobs()
    stats.executor = "local"
    stats.cluster_resources = {"CPU": float(os.cpu_count() or 1)}
    loaded = [(m, m.cls(*m.args)) for m in models]
    batch_size = min((m.batch_size for m in models), default=1)
    done: list[tuple[int, object]] = []

    def through_models() -> Iterator[tuple[int, object]]:
        results = [r for _, r in done]
        for model, instance in loaded:
            results, seconds = _timed(instance, results)
            stats.add(model.name, items=len(results), seconds=seconds)
        yield from zip([i for i, _ in done], results, strict=True)
        done.clear()

    for index, outcome in map_guarded(_timed, [(fn, *task) for task in tasks], jobs=jobs, timeout_s=timeout_s):
        if isinstance(outcome, BaseException):
            stats.add(stage, items=1, failed=1)
            yield index, outcome
            continue
        result, seconds = outcome
        stats.add(stage, items=1, seconds=seconds)
        if not loaded:
            yield index, result
            continue
        done.append((index, result))
        if len(done) >= batch_size:
            yield from through_models()
    if done:
        yield from through_models()


def _serve(conn) -> None:
    """Worker loop: receive ``(fn, args)``, send ``("ok", result)`` or ``("error", exception, traceback)``.

    One OpenCV thread per worker: the parallelism is the workers', and OpenCV's own thread pool on small
    frames mostly competes with the decoder's threads (measured in ``benchmarks/bench_ingest.py``).
    """
    from v2c_data._opencv import cv2

    cv2.setNumThreads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C is the caller's: it stops the workers
    try:
        conn.send("ready")
        task = conn.recv()
    except (EOFError, OSError):  # the caller has gone
        return
    while task is not None:
        fn, args = task
        try:
            conn.send(("ok", fn(*args)))
        except Exception as err:  # noqa: BLE001 - every failure goes back to the caller, which classifies it
            trace = traceback.format_exc()
            try:
                conn.send(("error", err, trace))
            except Exception:  # noqa: BLE001 - unpicklable exception: keep its text
                conn.send(("error", RuntimeError(f"{type(err).__name__}: {err}"), trace))
        try:
            task = conn.recv()
        except (EOFError, OSError):  # the caller has gone
            return


class _Worker:
    def __init__(self, context):
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_serve, args=(child,), daemon=True)
        self.process.start()
        child.close()
        self.ready = False
        self.task: int | None = None
        self.deadline = float("inf")

    def kill(self) -> None:
        self.process.kill()
        self.process.join()
        self.conn.close()

    def stop(self, wait: bool = True) -> None:
        """Ask the worker to end; with ``wait``, wait for it (killed after 5 s). Asking every worker first and
        then waiting (:meth:`join`) lets them end at once."""
        try:
            self.conn.send(None)
        except OSError:
            pass
        if wait:
            self.join()

    def join(self) -> None:
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.kill()


_PRELOADED: set[str] = set()
"""The modules asked for so far by :func:`preload_worker_modules` (the forkserver imports them all)."""


def preload_worker_modules(modules: Sequence[str] = (), main: bool = True) -> None:
    """Have the forkserver the local workers are forked from import ``modules`` (with those asked for before)
    once, when it starts at the first worker: each worker is then a fork of a process that has imported what
    the work needs, instead of importing it itself. ``modules`` should be light and must not start threads at
    import (the workers are forks). Once the server runs, its modules are the ones it started with.

    ``main=False`` leaves out multiprocessing's default preload of this process's ``__main__`` (for work
    defined there): a Ray worker's guard (:class:`_Guard`), whose ``__main__`` is Ray's ``default_worker.py``.
    """
    _PRELOADED.update(modules)
    preload = [*(["__main__"] if main else []), *sorted(_PRELOADED)]
    multiprocessing.get_context("forkserver").set_forkserver_preload(preload)


def _modules_of(task: Sequence) -> list[str]:
    """The modules of the functions in ``task`` (what a worker imports to unpickle it), with the modules each
    declares its work imports later (its ``WORKER_IMPORTS``, e.g. PyAV's ``v2c_data.video``, imported in the
    functions that decode so that the main process, which only needs the module's classes, does not)."""
    modules = {f.__module__ for f in task if callable(f) and getattr(f, "__module__", None)} - {"__main__"}
    for name in list(modules):
        modules.update(getattr(sys.modules.get(name), "WORKER_IMPORTS", ()))
    return sorted(modules)


def _wait_timeout(wait_s: float) -> float | None:
    return None if wait_s == float("inf") else max(0.0, wait_s)


def map_guarded(
    fn: Callable, tasks: Sequence[tuple], *, jobs: int = 1, timeout_s: float | None = None
) -> Iterator[tuple[int, object]]:
    """Run ``fn(*task)`` for every task, yielding ``(task_index, result_or_bad_input_exception)`` as they finish.

    With ``jobs == 1`` and no timeout the work runs in this process. Otherwise each task runs in one of
    ``jobs`` worker processes; a task that runs past ``timeout_s`` seconds has its worker killed (and
    replaced) and yields :class:`TaskTimeout`; a task whose worker dies is retried once, then yields
    :class:`WorkerCrashed`. Bad input (:func:`is_bad_input`) is yielded, so one bad file never stops the
    run; any other exception raises :class:`TaskBug`. ``fn`` must be importable by name.
    """
    if jobs <= 1 and timeout_s is None:
        for index, args in enumerate(tasks):
            try:
                result = fn(*args)
            except Exception as err:  # noqa: BLE001 - classified: bad input is returned, a bug raises
                result = _checked(args, err, None)
            yield index, result
        return
    context = multiprocessing.get_context("forkserver")
    preload_worker_modules(_modules_of((fn, *tasks[0])) if len(tasks) else ())
    pending = list(range(len(tasks)))[::-1]
    crashes = [0] * len(tasks)
    workers: list[_Worker] = []
    failed_starts = 0

    def dispatch() -> None:
        for worker in workers:
            if worker.ready and worker.task is None and pending:
                worker.task = pending.pop()
                worker.conn.send((fn, tasks[worker.task]))
                worker.deadline = time.monotonic() + timeout_s if timeout_s is not None else float("inf")

    try:
        while pending or any(w.task is not None for w in workers):
            idle = sum(w.task is None for w in workers)  # starting or ready for a task
            while pending and len(workers) < max(1, jobs) and idle < len(pending):  # no more workers than tasks
                workers.append(_Worker(context))
                idle += 1
            dispatch()
            wait_s = min((w.deadline for w in workers), default=float("inf")) - time.monotonic()
            ready = wait([w.conn for w in workers], timeout=_wait_timeout(wait_s))
            finished: list[tuple[int, object, bool]] = []  # (index, result or error message, is it one), handed
            # to the caller once the free workers have their next task; an error message is classified then
            for worker in list(workers):
                if worker.conn in ready:
                    try:
                        message = worker.conn.recv()
                    except (EOFError, OSError):
                        message = None
                    if message == "ready":
                        worker.ready = True
                        continue
                    index, worker.task, worker.deadline = worker.task, None, float("inf")
                    if message is None:
                        worker.kill()
                        workers.remove(worker)
                        failed_starts += not worker.ready
                        if failed_starts >= MAX_FAILED_STARTS:
                            raise WorkerCrashed(f"{failed_starts} worker processes died while starting")
                        if index is not None:
                            crashes[index] += 1
                            if crashes[index] <= CRASH_RETRIES:
                                pending.append(index)
                            else:
                                died = WorkerCrashed(f"{_what(tasks[index])}: worker process died")
                                finished.append((index, died, False))
                        continue
                    if message[0] == "ok":
                        finished.append((index, message[1], False))
                    else:
                        finished.append((index, message, True))
                elif worker.task is not None and time.monotonic() >= worker.deadline:
                    index = worker.task
                    worker.kill()
                    workers.remove(worker)
                    timed_out = TaskTimeout(f"{_what(tasks[index])}: no result after {timeout_s:g} s (worker killed)")
                    finished.append((index, timed_out, False))
            dispatch()  # a free worker computes its next task while the caller handles these results
            for index, outcome, is_error in finished:  # a bug raises only after the results before it
                yield index, _checked(tasks[index], outcome[1], outcome[2]) if is_error else outcome
    except BaseException:  # Ctrl+C, a bug, or the caller stopped early: busy workers are not waited for
        for worker in workers:
            worker.kill()
        raise
    else:
        for worker in workers:
            worker.stop(wait=False)
        for worker in workers:
            worker.join()


class _Guard:
    """One child process that runs calls one at a time under a timeout, kept across calls (Ray workers)."""

    def __init__(self) -> None:
        self.worker: _Worker | None = None

    def call(self, fn: Callable, args: tuple, timeout_s: float) -> tuple[str, object, str | None]:
        if self.worker is None:  # the server preloads the task's modules, not __main__
            preload_worker_modules(_modules_of((fn, *args)), main=False)
            self.worker = _Worker(multiprocessing.get_context("forkserver"))
            if not self.worker.conn.poll(60) or self.worker.conn.recv() != "ready":
                self._drop()
                return "error", WorkerCrashed("guarded worker process did not start"), None
        self.worker.conn.send((fn, args))
        if not self.worker.conn.poll(timeout_s):
            self._drop()
            return "error", TaskTimeout(f"{_what(args)}: no result after {timeout_s:g} s (worker killed)"), None
        try:
            message = self.worker.conn.recv()
        except (EOFError, OSError):
            self._drop()
            return "error", WorkerCrashed(f"{_what(args)}: worker process died"), None
        return message if message[0] == "error" else (message[0], message[1], None)

    def _drop(self) -> None:
        if self.worker is not None:
            self.worker.kill()
        self.worker = None


_GUARD = _Guard()


# ---- ray: Ray Data tasks and actors -------------------------------------------------------------------
def _import_ray():
    try:
        import ray
    except ImportError as err:
        raise RunError("--executor ray needs Ray: pip install 'v2c-data[ray]' (ray[data]>=2.60)") from err
    return ray


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Refuse a ``host:port`` cluster address that takes no connection (Ray itself retries for minutes)."""
    if not address or address in ("auto", "local") or "://" in address:
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise RunError(f"Ray address {address!r}: expected HOST:PORT (e.g. 10.0.0.1:6379), auto or local")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise RunError(f"Ray at {address}: cannot connect ({err}); is `ray start --head` running there, and is "
                       f"this the address it printed?") from err


def _ray_start_failure(address: str | None, err: BaseException) -> str:
    """One line for a Ray that did not start or could not be joined: what happened and what to try."""
    first = next((line.strip() for line in str(err).splitlines() if line.strip()), type(err).__name__)
    with contextlib.suppress(Exception):  # a half-started local node is stopped, so a retry starts clean
        import ray

        ray.shutdown()
    if address:
        return (f"Ray at {address}: could not join the cluster ({first}); check that it runs (`ray status` "
                f"there) and the address, or run on this machine with --executor local")
    return (f"Ray did not start on this machine ({first}); on a busy machine its processes can take longer than "
            f"Ray waits: try again, start Ray first with `ray start --head --num-cpus N` and pass "
            f"--ray-address 127.0.0.1:6379, or use --executor local")


def connect_ray(address: str | None = None) -> dict[str, float]:
    """Connect to the Ray cluster at ``address`` (else ``RAY_ADDRESS``, else start one here, or keep the one
    this process already joined); return its resources (``ray.cluster_resources()``)."""
    ray = _import_ray()
    if not ray.is_initialized():
        _check_reachable(address or os.environ.get("RAY_ADDRESS"))
        try:
            ray.init(address=address or None, include_dashboard=False, logging_level="ERROR", log_to_driver=False,
                     configure_logging=False)  # fmt: skip
        except Exception as err:  # noqa: BLE001 - Ray raises bare Exception / TimeoutError when a node fails to start
            raise RunError(_ray_start_failure(address or os.environ.get("RAY_ADDRESS"), err)) from err
    from ray.data import DataContext

    warnings.filterwarnings("ignore", "The maximum number of concurrent tasks", UserWarning)  # short runs
    logging.getLogger("ray.data").setLevel(logging.ERROR)  # no "execution finished" or "progress bars disabled"
    context = DataContext.get_current()
    context.enable_progress_bars = False  # ours shows done/failed per stage
    context.print_on_execution_start = False
    return {k: float(v) for k, v in sorted(ray.cluster_resources().items()) if k in ("CPU", "GPU", "memory")}


def _ray_batch(batch: dict, fn: Callable, timeout_s: float | None) -> dict:
    """The per-item function as a Ray Data batch function (a Ray task): each row's ``payload`` becomes the
    pickled ``(status, result_or_error, traceback, seconds)``; with a timeout each item runs in a guarded child
    process of the Ray worker, which is killed at the timeout instead of the Ray worker."""
    from v2c_data._opencv import cv2

    cv2.setNumThreads(1)
    out = []
    for payload in batch["payload"]:
        args = pickle.loads(payload)
        started = time.perf_counter()
        if timeout_s is not None:
            for _ in range(1 + CRASH_RETRIES):  # a crashed child is retried, as in the local pool
                status, value, trace = _GUARD.call(fn, args, timeout_s)
                if not isinstance(value, WorkerCrashed):
                    break
        else:
            try:
                status, value, trace = "ok", fn(*args), None
            except Exception as err:  # noqa: BLE001 - classified by the driver like the local pool's
                status, value, trace = "error", err, traceback.format_exc()
        out.append(pickle.dumps((status, value, trace, time.perf_counter() - started)))
    return {"index": batch["index"], "payload": out}


class _ModelActor:
    """A :class:`ModelStage` as a Ray Data actor: the model is loaded once, then applied per batch to the
    successful results (failures pass through). A model that cannot load (a :class:`V2CError`) is sent back
    for the driver to raise."""

    def __init__(self, model: ModelStage):
        self.instance, self.error = None, None
        try:
            self.instance = model.cls(*model.args)
        except V2CError as err:  # a model that cannot load: the driver raises it as itself (a one-line error)
            self.error = err

    def __call__(self, batch: dict) -> dict:
        if self.error is not None:
            fatal = pickle.dumps(("fatal", self.error, None, 0.0))
            return {"index": batch["index"], "payload": [fatal] * len(batch["index"])}
        records = [pickle.loads(p) for p in batch["payload"]]
        ok = [i for i, record in enumerate(records) if record[0] == "ok"]
        started = time.perf_counter()
        results = self.instance([records[i][1] for i in ok]) if ok else []
        seconds = (time.perf_counter() - started) / max(len(ok), 1)
        for i, result in zip(ok, results, strict=True):
            status, _, trace, spent = records[i]
            records[i] = (status, result, trace, spent, seconds)
        return {"index": batch["index"], "payload": [pickle.dumps(r) for r in records]}


def ray_resources(resources: dict[str, float], workers: int, models: Sequence[ModelStage]) -> tuple[dict, list]:
    """Ray remote args of the per-item tasks and of each model's actors on a cluster with ``resources``.

    Models get one GPU per actor (one actor per GPU) when there are GPUs, else one actor with
    :data:`MODEL_ACTOR_CPUS`; the tasks share the CPUs left, at most one each, so that ``workers`` tasks and
    the actors run at once (2 x 1 CPU tasks plus a 1-CPU actor on 2 cores would starve).

    >>> ray_resources({"CPU": 2.0}, 2, [ModelStage("name", object)])
    ({'num_cpus': 0.875}, [{'num_cpus': 0.25, 'actors': 1}])
    """
    cpus, gpus = resources.get("CPU", 1.0), int(resources.get("GPU", 0))
    actors = [{"num_gpus": 1, "num_cpus": MODEL_ACTOR_CPUS, "actors": gpus} if gpus else
              {"num_cpus": MODEL_ACTOR_CPUS, "actors": 1} for _ in models]  # fmt: skip
    left = cpus - sum(a["num_cpus"] * a["actors"] for a in actors)
    return {"num_cpus": round(min(1.0, max(left, 0.1) / max(workers, 1)), 3)}, actors


RAY_BLOCK_ROWS = 64  # items per Ray task at most: what a killed run loses per worker, and how often results come
RAY_ROUNDS = 4  # Ray tasks per worker at least, while blocks stay under RAY_BLOCK_ROWS


def _ray_blocks(items: int, workers: int) -> int:
    """How many blocks (Ray tasks) ``items`` are split into for ``workers`` tasks at a time.

    Each Ray task costs a round trip through Ray Data's scheduler between two blocks of the same worker (~0.1-0.2 s
    on 2 cores, where the driver and the raylet share the cores with the busy workers): with per-clip work of
    ~25 ms that is 4-8 clips' work per block, so blocks are as large as :data:`RAY_BLOCK_ROWS` allows, but at least
    :data:`RAY_ROUNDS` per worker (a multiple of ``workers``) so that every worker gets its share. Items are striped
    over the blocks (block ``b`` has items ``b``, ``b + blocks``, ...), so blocks cost the same and the workers end
    together whatever the order of the items (predict's come biggest first).

    >>> _ray_blocks(1000, 2), _ray_blocks(1000, 1), _ray_blocks(77, 2), _ray_blocks(3, 2), _ray_blocks(0, 4)
    (16, 16, 8, 3, 1)
    """
    if items <= 0:
        return 1
    per_worker = max(RAY_ROUNDS, -(-items // (workers * RAY_BLOCK_ROWS)))
    return max(1, min(items, per_worker * workers))


def _ray_dataset(ray, rows: list[dict], blocks: int, reserve: bool):
    """``rows`` as a Ray dataset of ``blocks`` blocks; without ``reserve``, with two of Ray Data's throttles off
    (the dataset keeps the context it was made with; the global one is left as it was).

    Ray Data's per-operator resource reservation keeps a share of the cluster for each operator of a pipeline
    so that none starves the others (a model actor after the tasks), and its downstream-capacity backpressure
    holds an operator back while its output waits. With the per-item tasks alone (their output read by this
    process as it comes) both only held the second task back: items that sleep 25 ms on 2 tasks at a time ran
    at 0.67-0.68 of the ideal rate with the reservation and 0.91-0.94 without (Ray 2.61, 600 items, load ~4 on
    2 cores); with real clips one of 2 workers then still sat idle for ~3 s of a 17 s run (438 / 562 clips),
    58-60 clips/s, and without the backpressure as well both did 500, 67-68 clips/s (load 1.7-1.9). With a
    model stage both stay on."""
    from ray.data import DataContext

    context = DataContext.get_current()
    changes = {"op_resource_reservation_enabled": False, "downstream_capacity_backpressure_ratio": None}
    before = {name: getattr(context, name) for name in changes if hasattr(context, name)}
    if reserve or not before:
        return ray.data.from_items(rows, override_num_blocks=blocks)
    for name in before:
        setattr(context, name, changes[name])
    try:
        return ray.data.from_items(rows, override_num_blocks=blocks)
    finally:
        for name, value in before.items():
            setattr(context, name, value)


def _ray_results(dataset) -> Iterator[tuple[int, bytes]]:
    """``(index, payload)`` of every output row, read a block at a time (cheaper for the driver than a row at a
    time: no per-row dict)."""
    for batch in dataset.iter_batches(batch_size=None, batch_format="pyarrow"):
        yield from zip(batch.column("index").to_pylist(), batch.column("payload").to_pylist(), strict=True)


def _ray_map(fn, tasks, executor, timeout_s, models, stage, stats) -> Iterator[tuple[int, object]]:
    ray = _import_ray()
    resources = connect_ray(executor.ray_address)
    workers = executor.jobs or max(1, int(resources.get("CPU", 1)))
    stats.executor, stats.cluster_resources = "ray", resources
    if not tasks:
        return
    task_args, actor_args = ray_resources(resources, workers, models)
    blocks = _ray_blocks(len(tasks), workers)
    order = [i for block in range(blocks) for i in range(block, len(tasks), blocks)]  # block b: items b, b+B, ...
    rows = [{"index": i, "payload": pickle.dumps(tuple(tasks[i]))} for i in order]
    dataset = _ray_dataset(ray, rows, blocks, reserve=bool(models))
    dataset = dataset.map_batches(_ray_batch, fn_kwargs={"fn": fn, "timeout_s": timeout_s}, batch_size=None,
                                  compute=ray.data.TaskPoolStrategy(size=workers), **task_args)  # fmt: skip
    for model, args in zip(models, actor_args, strict=True):
        pool = ray.data.ActorPoolStrategy(size=args.pop("actors"))
        dataset = dataset.map_batches(_ModelActor, fn_constructor_args=(model,), batch_size=model.batch_size,
                                      compute=pool, **args)  # fmt: skip
    seen: set[int] = set()
    for index, payload in _ray_results(dataset):
        if index in seen:  # a retried task's output delivered twice
            continue
        seen.add(index)
        status, value, trace, seconds, *model_seconds = pickle.loads(payload)
        if status == "fatal":
            raise value
        stats.add(stage, items=1, failed=status != "ok", seconds=seconds)
        for model, spent in zip(models, model_seconds, strict=False):
            stats.add(model.name, items=1, seconds=spent)
        yield index, value if status == "ok" else _checked(tasks[index], value, trace)
    for index in sorted(set(range(len(tasks))) - seen):
        stats.add(stage, items=1, failed=1)
        yield index, WorkerCrashed(f"{_what(tasks[index])}: Ray returned no result")
