"""Imported in the local workers' forkserver only (:func:`v2c_data.run.start_forkserver` preloads it).

When its caller has gone (the ``v2c`` process ended), the server ends without the interpreter's teardown of
the numpy, OpenCV and PyAV it preloaded (0.1-0.2 s): the server shares the caller's stdout and stderr, so
whoever reads a command's output through a pipe waits for the server's end too. Its workers, forks of the
server, end by ``os._exit`` anyway. Imported anywhere else, this module does nothing.
"""

from __future__ import annotations

import atexit
import os
import sys


def _in_forkserver() -> bool:
    """Whether this import is the forkserver's preload (``multiprocessing.forkserver.main`` on the stack)."""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == "main" and frame.f_globals.get("__name__") == "multiprocessing.forkserver":
            return True
        frame = frame.f_back
    return False


def _quick_exit() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(0)


def _quiet_orphan(kind, value, trace) -> None:
    """The server's and its forks' ``sys.excepthook``: a worker forked for a caller that has gone meanwhile (Ctrl+C
    while the ``v2c`` command starts its workers) finds the pipe of its start-up data empty and raises EOFError
    before any v2c code runs; it ends without a traceback. Anything else is printed as usual. (In a worker, an
    EOFError from the work itself is sent to the caller as the task's error, :func:`v2c_data.run._serve`.)"""
    if issubclass(kind, EOFError):
        return
    sys.__excepthook__(kind, value, trace)


if _in_forkserver() and not __import__("v2c_data._early")._early._bench_off("exit"):
    atexit.register(_quick_exit)  # last registered, first run: before multiprocessing's own handler
    sys.excepthook = _quiet_orphan  # multiprocessing.forkserver prints a fork's uncaught error with it
