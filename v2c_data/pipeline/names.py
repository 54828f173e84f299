"""Class names of real classifiers and detectors -> canonical object names, through reviewed tables.

``annotations/names_imagenet.csv`` (ImageNet-1k, EfficientNet-Lite0's 1000 outputs), ``names_coco.csv`` (COCO's 80,
NanoDet's), ``names_openimages.csv`` (the Open Images classes of MediaPipe Objectron's SSD): each class maps to a
canonical name (one :func:`v2c_data.objects.normalize` keeps as it is) or to nothing. No torch here: the tables are
read where names are composed, and the review page may read them too.

>>> detector_name("Coffee cup"), detector_name("cell_phone"), detector_name("suitcase"), detector_name("pen")
(('cup', 'openimages'), ('phone', 'coco'), (None, 'coco'), (None, None))
>>> detector_name("book"), detector_name("Book")
(('book', 'coco'), ('book', 'openimages'))
"""

from __future__ import annotations

import csv
import functools
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from v2c_data.errors import V2CError

ANNOTATIONS = Path(str(resources.files("v2c_data") / "annotations"))
IMAGENET_TABLE = ANNOTATIONS / "names_imagenet.csv"
DETECTOR_TABLES = {"openimages": ANNOTATIONS / "names_openimages.csv", "coco": ANNOTATIONS / "names_coco.csv"}
"""Detector vocabularies, in lookup order (Open Images' "Mug" before COCO's "cup": both give cup)."""
NAME_SOURCES: tuple[str, ...] = ("imagenet", "coco", "openimages", "learned", "vlm", "clip")
"""Values of ``SELECTION.name_source`` (null: not named)."""
UNKNOWN = "unknown"
"""The answer stored when a namer's best name scores below its threshold (the name stays null)."""


class NameTableError(V2CError, ValueError):
    """A name table is malformed."""


@dataclass(frozen=True)
class Proposal:
    """One crop's proposed name: ``answer`` (what the namer said, :data:`UNKNOWN` below its threshold), the
    canonical ``name`` (None when unknown), its calibrated ``score`` (None when the namer gives none) and the
    ``source`` (:data:`NAME_SOURCES`)."""

    answer: str
    name: str | None
    score: float | None
    source: str
    detail: str | None = None


def _rows(path: Path) -> list[dict]:
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    except OSError as err:
        raise NameTableError(f"{path}: cannot read the name table ({err})") from err
    for line, row in enumerate(rows, start=2):
        if not row.get("name") and row.get("name") != "":
            raise NameTableError(f"{path}: row {line}: expected the columns class (or index, imagenet_class) and name")
    return rows


@functools.cache
def imagenet_table() -> tuple[tuple[str, ...], tuple[str | None, ...]]:
    """The 1000 ImageNet class names and their canonical names (None: no name), by output index."""
    rows = _rows(IMAGENET_TABLE)
    if [int(r["index"]) for r in rows] != list(range(len(rows))) or len(rows) != 1000:
        raise NameTableError(f"{IMAGENET_TABLE}: expected rows index 0..999 in order, got {len(rows)} rows")
    return tuple(r["imagenet_class"] for r in rows), tuple(r["name"] or None for r in rows)


_KEY = re.compile(r"[\s_\-]+")


def _key(text: str) -> str:
    return _KEY.sub("", text.strip().lower())


@functools.cache
def detector_tables() -> dict[str, dict[str, str | None]]:
    """Per vocabulary (:data:`DETECTOR_TABLES`), class -> name as spelt in the table, and (``VOCABULARY:key``) by
    its key (lower case, no spaces, hyphens, underscores)."""
    out = {}
    for source, path in DETECTOR_TABLES.items():
        rows = _rows(path)
        out[source] = {r["class"]: r["name"] or None for r in rows}
        out[f"{source}:key"] = {_key(r["class"]): r["name"] or None for r in rows}
    return out


def detector_name(label: str | None) -> tuple[str | None, str | None]:
    """The canonical name of a detector's raw class name and its vocabulary (``coco`` | ``openimages``); the name is
    None for a class that names nothing, both None for a label in neither table."""
    if not label:
        return None, None
    tables = detector_tables()
    for suffix, key in (("", label.strip()), (":key", _key(label))):  # the exact spelling first: COCO's "book"
        for source in DETECTOR_TABLES:  # is not Open Images' "Book"
            table = tables[source + suffix]
            if key in table:
                return table[key], source
    return None, None
