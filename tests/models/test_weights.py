"""v2c_data.models.weights: the native libraries' start-up chatter is kept off the user's terminal."""

from __future__ import annotations

import subprocess
import sys

from v2c_data.models.weights import quiet_native_logs

CHILD = """
import os, sys, threading
from v2c_data.models.weights import quiet_native_logs

def native(text):  # what C++ code does: write to descriptor 2, past Python's sys.stderr
    os.write(2, text.encode())

native("before\\n")
with quiet_native_logs():
    native("INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\\n")
    with quiet_native_logs():
        native("W0000 nested\\n")
barrier = threading.Barrier(4)

def worker():
    barrier.wait()
    for _ in range(200):
        with quiet_native_logs():
            native("W0000 from a thread\\n")

workers = [threading.Thread(target=worker) for _ in range(4)]
for w in workers: w.start()
for w in workers: w.join()
native("after\\n")
raise SystemExit("a Python error still shows")
"""


def test_native_chatter_is_dropped_and_stderr_comes_back_even_across_threads():
    done = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert done.stderr == "before\nafter\na Python error still shows\n"


def test_the_descriptor_is_restored_after_an_error_inside():
    import os

    before = os.fstat(2)
    try:
        with quiet_native_logs():
            assert os.fstat(2).st_ino != before.st_ino  # /dev/null meanwhile
            raise ValueError("boom")
    except ValueError:
        pass
    after = os.fstat(2)
    assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)
