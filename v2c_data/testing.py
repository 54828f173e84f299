"""Factories for tests and doctests: small, valid instances of the shared nouns.

>>> make_tracks().num_tracks
3
>>> clips = make_clips({"object": "carrot"}, {"primitive": "put", "object": "apple", "target": "bowl"})
>>> clips["command"].to_pylist(), clips["object_set"].to_pylist()
(['pick carrot', 'put apple onto bowl'], ['novel', 'standard'])
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

import numpy as np
import pyarrow as pa

from v2c_data import schema
from v2c_data.commands import from_fields
from v2c_data.objects import clip_object_set
from v2c_data.pipeline.tracks import Tracks


def make_clips(*rows: dict, **defaults: object) -> pa.Table:
    """A clips table (:data:`schema.CLIPS`), one row per dict: each names only what matters to the test.

    Unnamed columns of row ``i`` default to a labelled SSv2 train clip: ``clip_id`` ``ssv2:<i+1>``,
    ``pick cup``, ``video_path`` ``sources/ssv2/videos/<id>.webm``; ``defaults`` override those for every row.
    ``command``, ``preposition`` and ``object_set`` follow from the fields (:func:`commands.from_fields`)
    unless given; a row with ``primitive`` None is unlabelled (or excluded, with an ``excluded_reason``).
    """
    out = []
    for i, given in enumerate(rows or ({},)):
        row = {"clip_id": f"ssv2:{i + 1}", "source": "ssv2", "source_split": "train", "split": "train",
               "primitive": "pick", "object": "cup", **defaults, **given}  # fmt: skip
        source, _, key = row["clip_id"].partition(":")
        row.setdefault("video_path", f"sources/{source}/videos/{key}.webm")
        row["source"] = given.get("source", defaults.get("source", source))
        if row["primitive"] is not None and "command" not in row:
            command = from_fields(row["primitive"], row["object"], row.get("preposition"), row.get("target"))
            row.update(object=command.object, preposition=command.preposition, target=command.target,
                       command=command.text)  # fmt: skip
        if row["primitive"] is None and "object" not in given and "object" not in defaults:
            row["object"] = None
        row.setdefault("object_set", clip_object_set(row.get("object"), row.get("target")))
        out.append(row)
    return schema.from_rows(out, schema.CLIPS, "make_clips")


def make_imported_decisions(num: int, prefix: str = "t", num_clips: int | None = None, **changes: dict) -> list:
    """``num`` :class:`~v2c_data.interop.base.ImportedDecision` rows as a tool's file gives them: entry ``k``
    (``task k``, decision id ``<prefix>:<k>``, reviewer ``ana``) decides clip ``ssv2:<k % num_clips + 1>``, in turn
    accepted as shown (``pick cup``), corrected to ``put apple into bowl`` and flagged with a note;
    ``changes[f"e{k}"]`` changes entry ``k``'s fields.

    >>> [(d.where, d.clip_id, d.status) for d in make_imported_decisions(3, num_clips=2, e2={"status": "rejected"})]
    [('task 0', 'ssv2:1', 'accepted'), ('task 1', 'ssv2:2', 'corrected'), ('task 2', 'ssv2:1', 'rejected')]
    """
    from v2c_data.interop.base import ImportedDecision

    out = []
    for k in range(num):
        fields = {"status": "accepted", "action": "pick", "object": "cup", "proposed": "pick cup"}
        if k % 3 == 1:
            fields = {"status": "corrected", "action": "put", "object": "apple", "preposition": "into",
                      "target": "bowl", "proposed": "pick cup"}  # fmt: skip
        elif k % 3 == 2:
            fields = {"status": "flagged", "note": "two cups?"}
        fields = {"reviewer": "ana", **fields, **changes.get(f"e{k}", {})}
        clip = f"ssv2:{k % (num_clips or num) + 1}"
        out.append(ImportedDecision(f"task {k}", clip, decision_id=f"{prefix}:{k}", **fields))
    return out


def make_tracks(num_frames: int = 6, lift: float = 40.0, slide: float = 0.0, with_hand: bool = True) -> Tracks:
    """A linked put-like clip: track 0 a hand, track 1 an object lifted by ``lift`` px (and slid by
    ``slide`` px) over ``num_frames`` frames with the hand on it, track 2 a static container.

    >>> t = make_tracks(num_frames=3)
    >>> t.track_id.tolist()
    [0, 1, 2, 0, 1, 2, 0, 1, 2]
    """
    rows = []
    for frame in range(num_frames):
        step = frame / max(num_frames - 1, 1)
        x, y = 40.0 + slide * step, 120.0 - lift * np.sin(np.pi * step)
        rows.append((frame, (x - 14, y - 18, x + 16, y + 12), 0, "hand"))
        rows.append((frame, (x - 10, y - 10, x + 10, y + 10), 1, "object"))
        rows.append((frame, (150.0, 110.0, 200.0, 150.0), 2, "object"))
    if not with_hand:
        rows = [row for row in rows if row[3] != "hand"]
    return Tracks.from_boxes(
        frame_index=[r[0] for r in rows],
        xyxy=[r[1] for r in rows],
        track_id=[r[2] for r in rows],
        kind=[r[3] for r in rows],
    )


def crash_once(marker: str, value: object) -> object:
    """Return ``value``; but the first time (``marker`` does not exist yet) create ``marker`` and kill this
    process with SIGKILL, as ``kill -9`` of a worker mid-run would (the executors' fault tests)."""
    import os
    import signal
    from pathlib import Path

    path = Path(marker)
    if not path.exists():
        path.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return value


def touch(path: str) -> str:
    """Create ``path`` (a task that says it started) and return it."""
    Path(path).touch()
    return path


def worker_siblings(_: object = None) -> tuple[int, bool]:
    """In a local worker: how many processes its parent (the forkserver) has running now, this one included,
    and whether this process had ``v2c_data.pipeline.analyse`` imported before its task came (forked with it).
    Linux only (``/proc``)."""
    import os
    import sys

    parent = os.getppid()
    with open(f"/proc/{parent}/task/{parent}/children", encoding="ascii") as children:
        return len(children.read().split()), "v2c_data.pipeline.analyse" in sys.modules


def crash_always(value: object) -> object:
    """Kill this process with SIGKILL, every time: a file that crashes its decoder (the executors' tests)."""
    import os
    import signal

    os.kill(os.getpid(), signal.SIGKILL)
    return value


class CountingModel:
    """A model stage for the executors' tests: multiplies results by ``factor`` and tags each with the id of
    this instance (one per process or actor), so a test can count how often the model was loaded."""

    def __init__(self, factor: int):
        import uuid

        self.factor, self.instance = factor, uuid.uuid4().hex

    def __call__(self, results: list) -> list:
        return [(value * self.factor, self.instance) for value in results]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now (for test and benchmark servers)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


OPENCV_DOC_FILES = {  # name -> where Debian's opencv-doc package installs it
    "cup.mp4": "usr/share/doc/opencv-doc/opencv4/html/cup.mp4.gz",
    "box.mp4": "usr/share/doc/opencv-doc/opencv4/html/box.mp4.gz",
    "vtest.avi": "usr/share/doc/opencv-doc/examples/data/vtest.avi",
}
OPENCV_DOC_CACHE = Path(__file__).resolve().parent.parent / ".cache" / "opencv-doc"
"""Where ``make test`` unpacks the clips (``apt-get download opencv-doc``; see the Makefile)."""


def opencv_doc_clip(name: str, out_dir: str | os.PathLike) -> Path | None:
    """A real clip of Debian's ``opencv-doc`` package (``cup.mp4``, ``box.mp4``, ``vtest.avi``), unpacked into
    ``out_dir``; None when it is not on this machine. Looked for in ``$V2C_OPENCV_DOC`` (a folder holding the
    files, gzipped or not), the checkout's ``.cache/opencv-doc`` (filled by ``make test``) and ``/`` (the
    package installed)."""
    import gzip
    import shutil

    relative = OPENCV_DOC_FILES[name]
    folders = [Path(os.environ["V2C_OPENCV_DOC"])] if os.environ.get("V2C_OPENCV_DOC") else []
    candidates = [folder / file for folder in [*folders, OPENCV_DOC_CACHE]
                  for file in (name, Path(relative).name)]  # fmt: skip
    candidates.append(Path("/") / relative)
    out = Path(out_dir) / name
    for found in candidates:
        if not found.is_file():
            continue
        out.parent.mkdir(parents=True, exist_ok=True)
        if found.suffix == ".gz":
            with gzip.open(found, "rb") as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
        else:
            shutil.copyfile(found, out)
        return out
    return None


def boxes_in_two_orders(detector, frames: dict[str, np.ndarray]) -> dict[str, tuple[tuple, tuple]]:
    """Per clip name, the boxes ``detector`` gives it (frame, box and kind of each, rounded) when the clips of
    ``frames`` are detected in their order and in the reverse order by the same detector object, as one worker
    does with the clips it is given: equal pairs mean no state carried from one clip to the next."""
    seen: dict[tuple[str, int], tuple] = {}
    for order, names in enumerate((list(frames), list(frames)[::-1])):
        for name in names:
            boxes = detector.detect(frames[name], np.arange(len(frames[name])), f"self:{name}")
            seen[name, order] = (boxes.frame_index.tolist(), boxes.xyxy.round(6).tolist(), boxes.kind.tolist())
    return {name: (seen[name, 0], seen[name, 1]) for name in frames}
