"""Exchange with the annotation tools teams already use: one module per format, each a writer and a reader.

- :mod:`v2c_data.interop.label_studio`: a labelling config and tasks with the proposals as predictions;
  its JSON export back as journal decisions.
- :mod:`v2c_data.interop.cvat`: "CVAT for video 1.1" XML, one file per clip; its export back the same way.
- :mod:`v2c_data.interop.fiftyone`: a FiftyOne dataset of video samples (:func:`to_fiftyone`), predictions
  beside reviews.

Every reader ends in :func:`v2c_data.interop.base.store_decisions` (:meth:`ReviewStore.record_many`: the review
page's rules, one file one transaction). docs/guides/interop.md shows the commands and what maps to what.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

FORMATS: tuple[str, ...] = ("label-studio", "cvat", "fiftyone")
"""What ``v2c export --format`` writes besides the Parquet ground truth."""


def to_fiftyone(workspace: str | os.PathLike, name: str | None = None, *, overwrite: bool = False,
                persistent: bool = True):  # fmt: skip
    """The workspace as a FiftyOne dataset: :func:`v2c_data.interop.fiftyone.to_fiftyone` (needs ``fiftyone``)."""
    from v2c_data.interop.fiftyone import to_fiftyone as build

    return build(workspace, name, overwrite=overwrite, persistent=persistent)


def export_for(workspace: str | os.PathLike, format: str, *, name: str | None = None, force: bool = False,
               media_url: str | None = None) -> str:  # fmt: skip
    """Write the workspace's clips and proposals for ``format`` (one of :data:`FORMATS`); return one line saying
    what was written. Label Studio and CVAT files go to ``WS/exports/NAME/`` (NAME: the format's name unless
    given), whole or not at all; an existing folder is replaced only with ``force``. FiftyOne's dataset is named
    NAME (default ``v2c-<workspace folder>``), replaced only with ``force``."""
    from v2c_data.export import NAME_PATTERN
    from v2c_data.interop.base import InteropError
    from v2c_data.workspace import Workspace, exchange_paths

    if format not in FORMATS:
        raise InteropError(f"format {format!r} is not one of {', '.join(FORMATS)}")
    ws = Workspace.open(workspace)
    if format == "fiftyone":
        from v2c_data.interop.fiftyone import to_fiftyone

        dataset = to_fiftyone(ws, name=name, overwrite=force)
        return f"FiftyOne dataset {dataset.name!r}: {len(dataset)} video samples (open it with fiftyone.load_dataset)"
    name = name or format
    if not NAME_PATTERN.fullmatch(name):
        raise InteropError(f"export name {name!r}: use 1-100 letters, digits, '.', '_' or '-', starting with a "
                           "letter or digit")  # fmt: skip
    final = ws.exports_dir / name
    if final.exists() and not force:
        raise InteropError(f"{final} exists: pass --force to replace it, or choose another --name")
    ws.exports_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=ws.exports_dir))
    try:
        if format == "label-studio":
            from v2c_data.interop.label_studio import MEDIA_URL, write_label_studio

            done = write_label_studio(ws, tmp, media_url or MEDIA_URL)
            what = f"{done['tasks']} tasks ({done['predicted']} with predictions), label_config.xml and tasks.json"
        else:
            from v2c_data.interop.cvat import write_cvat

            done = write_cvat(ws, tmp)
            what = f"{done['files']} CVAT for video 1.1 files ({done['tracks']} tracks)"
        if final.exists() and exchange_paths(tmp, final):
            shutil.rmtree(tmp)
        else:
            shutil.rmtree(final, ignore_errors=True)
            os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return f"exported to {final}: {what}"
