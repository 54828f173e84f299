"""The workers' forkserver of a ``v2c`` command, started before the CLI imports click and rich.

``v2c predict``, ``v2c ingest`` and ``v2c keyframes`` run their per-clip work in worker processes forked from
a forkserver that imports numpy, OpenCV, PyAV and the stage's modules once (:func:`v2c_data.run.start_forkserver`).
Started here, at the top of :mod:`v2c_data.cli`, when this process is the ``v2c`` console script (or ``python -m
v2c_data``), the server's imports overlap with the CLI's own (click, rich: ~0.06-0.1 s) instead of following
them; the server (and multiprocessing's resource tracker) are forks of this process, which has imported
nothing heavy yet, not new interpreters (:func:`v2c_data.run.start_forkserver`). The command is read from
``sys.argv`` as click will read it, only as far as needed: the first argument not starting with ``-`` (the
group's options take no value); ``--executor ray``, ``-h``/``--help`` and ``--version`` start nothing, and a
wrong guess costs a server that is never used. The command itself then asks for the same server
(:data:`WORKER_MODULES`), a no-op once it runs. The command's workers (``--jobs`` of them, else one per core)
are forked from the server as soon as its imports are done, while this process still imports the command's
own modules: its first tasks go to workers already waiting.
"""

from __future__ import annotations

import os
import sys

WORKER_MODULES: dict[str, tuple[str, ...]] = {
    "predict": ("v2c_data.pipeline.analyse", "v2c_data.video"),
    "ingest": ("v2c_data.pipeline.keyframes", "v2c_data.video"),
    "keyframes": ("v2c_data.pipeline.keyframes", "v2c_data.video"),
}
"""What each command's workers import, preloaded in the server (never a model's packages)."""
MOTION_MODULES: tuple[str, ...] = ("v2c_data.pipeline.detect_motion",)
"""Added for ``v2c predict`` with the motion detector (the default); not scipy.optimize: tracking solves its
small assignment problems without it."""
SCRIPT_NAMES = ("v2c", "v2c.exe", "v2c-script.py")


def worker_modules(command: str, detector: str | None = "motion") -> tuple[str, ...]:
    """The modules the server preloads for ``command`` (``predict``'s with ``detector``)."""
    extra = ("scipy.optimize",) if _bench_off("assign") and command == "predict" else ()
    return WORKER_MODULES[command] + (MOTION_MODULES if command == "predict" and detector == "motion" else ()) + extra


def _option(args: list[str], name: str) -> str | None:
    """The value of ``--name X`` or ``--name=X`` in ``args`` (the last one given), else None."""
    value = None
    for i, arg in enumerate(args):
        if arg == name and i + 1 < len(args):
            value = args[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def command_workers(args: list[str]) -> tuple[str, ...] | None:
    """The server's modules for the command line ``args`` (``sys.argv[1:]``), None when it needs no server.

    >>> command_workers(["--debug", "ingest", "clips/", "--workspace", "ws"])
    ('v2c_data.pipeline.keyframes', 'v2c_data.video')
    >>> command_workers(["predict", "ws", "--executor", "ray"]) is None
    True
    >>> command_workers(["predict", "ws", "--detector=hands"])
    ('v2c_data.pipeline.analyse', 'v2c_data.video')
    """
    command = next((arg for arg in args if not arg.startswith("-")), None)
    if command not in WORKER_MODULES or {"-h", "--help", "--version"} & set(args):
        return None
    if (_option(args, "--executor") or "local") != "local":
        return None
    return worker_modules(command, _option(args, "--detector") or "motion")


def command_jobs(args: list[str]) -> int:
    """The local workers the command line ``args`` asks for (``--jobs``, else the machine's cores); 0 when
    ``--jobs`` is not a number (click then refuses the command line).

    >>> command_jobs(["predict", "ws", "--jobs", "3"]), command_jobs(["ingest", "d", "--jobs=x"])
    (3, 0)
    """
    value = _option(args, "--jobs")
    if value is None:
        from v2c_data.run import default_jobs

        return default_jobs()
    return int(value) if value.isdigit() else 0


def _is_the_command() -> bool:
    """Whether this process runs ``v2c`` itself: the console script, or ``python -m v2c_data``."""
    main = sys.modules.get("__main__")
    if getattr(getattr(main, "__spec__", None), "name", None) == "v2c_data.__main__":
        return True
    return getattr(main, "__spec__", None) is None and os.path.basename(getattr(main, "__file__", "")) in SCRIPT_NAMES


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")
"""What OpenBLAS (numpy's) reads for its thread count at load; set by the user, they are left alone."""


def one_blas_thread() -> None:
    """Load numpy's OpenBLAS with one thread in this process and those it starts (``OPENBLAS_NUM_THREADS=1``)
    unless the user chose a count. At load OpenBLAS starts a thread per core that spins before it sleeps:
    ~0.05 CPU-s per process importing numpy here (the command, its server; the workers are its forks), taken
    from the imports the workers wait for. The local workers are one per core and their per-clip work makes
    no large matrix products (the same reason each runs OpenCV on one thread, ``run._serve``)."""
    if _bench_off("blas"):
        return
    if not any(name in os.environ for name in BLAS_THREAD_VARIABLES):
        os.environ["OPENBLAS_NUM_THREADS"] = "1"


def _bench_off(name: str) -> bool:  # measuring only
    import os as _os

    return name in _os.environ.get("V2C_BENCH_OFF", "").split(",")


def start_early() -> None:
    """Start the server for this process's command line when this process is ``v2c`` and the command needs it."""
    if _bench_off("early"):
        return
    if not _is_the_command():
        return
    modules = command_workers(sys.argv[1:])
    if modules is not None:
        one_blas_thread()  # before numpy loads, here or in the server (a fork of this process)
        from v2c_data.run import start_forkserver

        # nothing heavy imported yet, one thread: the server is a fork; the workers start as soon as it is ready
        start_forkserver(modules, fork=True, workers=command_jobs(sys.argv[1:]))
