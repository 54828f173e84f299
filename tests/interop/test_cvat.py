"""CVAT round trips (issue 32): v2c's "CVAT for video 1.1" files read by Datumaro's CVAT importer, edited there,
written back by its exporter, then imported into the journal."""

from __future__ import annotations

import json
import shutil
import subprocess
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

import cv2
import pytest

from v2c_data.interop.base import InteropError
from v2c_data.interop.cvat import file_stem, import_cvat, read_cvat, write_cvat
from v2c_data.review.store import ReviewStore
from v2c_data.video import read_frames

HELPER = Path(__file__).with_name("datumaro_cvat.py")


def _with_frames(ws, clip_id: str, xml: Path, folder: Path) -> Path:
    """``folder`` laid out like CVAT's export with images: the clip's XML and its decoded frames in images/."""
    (folder / "images").mkdir(parents=True)
    shutil.copy(xml, folder / xml.name)
    clip = next(c for c in ws.load_clips().to_pylist() if c["clip_id"] == clip_id)
    for i, frame in enumerate(read_frames(ws.resolve_video(clip))):
        cv2.imwrite(str(folder / "images" / f"frame_{i:06d}.png"), frame)
    return folder


def _datumaro(python: Path, src: Path, out: Path, edits: dict) -> dict:
    done = subprocess.run([str(python), str(HELPER), str(src), str(out), json.dumps(edits)], capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def cvat_files(predicted_workspace, tmp_path_factory):
    ws = predicted_workspace
    out = tmp_path_factory.mktemp("cvat")
    return ws, out, write_cvat(ws, out)


def _tracked_clip(ws, folder: Path, roles: set[str]) -> str:
    """A predicted clip whose file has a track of each of ``roles``."""
    for clip_id in ws.predicted:
        path = folder / f"{file_stem(clip_id)}.xml"
        if path.is_file() and all(f'label="{role}"' in path.read_text() for role in roles):
            return clip_id
    raise AssertionError(f"no predicted clip has {sorted(roles)} tracks: {ws.predicted}")


def test_datumaro_reads_every_track_box_and_attribute(cvat_files, tool_python, tmp_path):
    ws, folder, written = cvat_files
    assert written["files"] >= len(ws.predicted) and written["tracks"] > 0
    clip_id = _tracked_clip(ws, folder, {"object"})
    xml = folder / f"{file_stem(clip_id)}.xml"
    seen = _datumaro(tool_python("datumaro"), _with_frames(ws, clip_id, xml, tmp_path / "src"), tmp_path / "out", {})
    written_boxes = Counter()
    for track in ET.parse(xml).getroot().iter("track"):
        written_boxes[track.get("label")] += len(track.findall("box"))  # a track's end (outside="1") included
    assert seen["boxes"] == dict(written_boxes)
    assert set(seen["attributes"]["object"]) == {"action", "name", "review", "note"}


def test_an_edit_made_in_datumaro_comes_back_as_the_decision(cvat_files, tool_python, tmp_path):
    ws, folder, _ = cvat_files
    clip_id = _tracked_clip(ws, folder, {"object", "target"})
    src = _with_frames(ws, clip_id, folder / f"{file_stem(clip_id)}.xml", tmp_path / "src")
    edits = {"object": {"review": "accepted", "action": "put", "name": "a red apple"},
             "target": {"name": "the bowl", "preposition": "into"}}  # fmt: skip
    _datumaro(tool_python("datumaro"), src, tmp_path / "out", edits)
    (exported,) = (tmp_path / "out").glob("*.xml")
    report = import_cvat(ws, [exported], reviewer="ben")
    assert (report.stored, report.by_status) == (1, {"corrected": 1})
    with ReviewStore.open(ws) as store:
        row = store.latest_decision(clip_id)
        assert (row.command, row.reviewer, row.status) == ("put apple into bowl", "ben", "corrected")
        rows = store.to_table().num_rows
    again = import_cvat(ws, [exported], reviewer="ben")
    assert (again.stored, again.unchanged) == (0, 1)
    with ReviewStore.open(ws) as store:
        assert store.to_table().num_rows == rows


def test_unreviewed_files_store_nothing(cvat_files):
    ws, folder, _ = cvat_files
    assert read_cvat(ws, [folder], reviewer="ben") == []  # every exported track says review=unreviewed


@pytest.mark.parametrize(
    ("change", "said"),
    [
        pytest.param(lambda t: t.replace('label="hand"', 'label="person"', 1), "label 'person' is not one of",
                     id="unknown-label"),
        pytest.param(lambda t: t[: len(t) // 2], "not a readable CVAT XML file", id="truncated"),
        pytest.param(lambda t: t.replace("<name>ssv2:", "<name>other:", 1), "meta/task/name 'other:",
                     id="another-task"),
        pytest.param(lambda t: t.replace(">unreviewed<", ">maybe<"), "review 'maybe' is not one of", id="bad-review"),
    ],
)  # fmt: skip
def test_a_bad_file_is_one_line_and_stores_nothing(cvat_files, tmp_path, capsys, change, said):
    from v2c_data.cli import main

    ws, folder, _ = cvat_files
    clip_id = _tracked_clip(ws, folder, {"object", "hand"})
    good = tmp_path / "good.xml"  # a valid, reviewed file beside the bad one: not stored either
    good.write_text((folder / f"{file_stem(clip_id)}.xml").read_text().replace(">unreviewed<", ">rejected<"))
    bad = tmp_path / "bad.xml"
    bad.write_text(change((folder / f"{file_stem(clip_id)}.xml").read_text()))
    with ReviewStore.open(ws) as store:
        before = store.to_table().num_rows
    with pytest.raises(SystemExit) as exit_:
        main(["import", "cvat", str(ws.root), str(good), str(bad), "--reviewer", "ben"])
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and err.count("\n") == 1 and "bad.xml" in err and said in err, err
    with ReviewStore.open(ws) as store:
        assert store.to_table().num_rows == before
    with pytest.raises(InteropError, match="bad.xml"):
        read_cvat(ws, [bad], reviewer="ben")


def test_v2c_export_format_cvat_writes_its_folder_whole_and_replaces_it_only_when_told(cvat_files, capsys):
    from v2c_data.cli import main

    ws, folder, written = cvat_files
    main(["export", str(ws.root), "--format", "cvat"])
    assert f"{written['files']} CVAT for video 1.1 files" in capsys.readouterr().out
    out = ws.exports_dir / "cvat"
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in folder.glob("*.xml"))
    with pytest.raises(SystemExit) as exit_:
        main(["export", str(ws.root), "--format", "cvat"])
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and "exists: pass --force" in err and err.count("\n") == 1
    main(["export", str(ws.root), "--format", "cvat", "--force"])
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in folder.glob("*.xml"))
    assert [p.name for p in ws.exports_dir.iterdir()] == ["cvat"]  # no temp folder left behind
