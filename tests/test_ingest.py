"""Ingest of self-recorded videos on a real folder: many containers, a rotated phone clip, broken files,
a duplicate, label sidecars with good and bad rows, resumed runs, timeouts and the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_video import write_rotated_mp4

from v2c_data import schema
from v2c_data.cli import cli
from v2c_data.ingest import LabelError, clip_id_of, ingest_recorded, label_to_columns, load_label_rows
from v2c_data.video import VideoReader, probe, sha256_file, write_video
from v2c_data.workspace import Workspace, WorkspaceLocked

HEIGHT = 60  # small playable copies keep the tests fast


def scene(num_frames: int = 24, seed: int = 0) -> np.ndarray:
    """A static scene with a block that moves in the middle third; ``seed`` changes the colours."""
    rng = np.random.default_rng(seed)
    frames = np.empty((num_frames, 72, 96, 3), np.uint8)
    frames[:] = rng.integers(30, 120, 3, dtype=np.uint8)
    for i in range(num_frames):
        x = 8 + 4 * min(max(i - num_frames // 3, 0), num_frames // 3)
        frames[i, 20:44, x : x + 20] = rng.integers(150, 255, 3, dtype=np.uint8)
    return frames


@pytest.fixture(scope="module")
def recordings(tmp_path_factory) -> Path:
    """A folder of recordings as a user would have it, good and bad."""
    root = tmp_path_factory.mktemp("recordings")
    (root / "kitchen").mkdir()
    write_video(root / "pick_spoon.webm", scene(seed=1), 12)
    write_video(root / "kitchen" / "put_apple.MP4", scene(seed=2), 24, fourcc="mp4v")
    write_video(root / "push_box.avi", scene(seed=3), 15, fourcc="MJPG")
    write_video(root / "open_pot.mkv", scene(seed=4), 12, fourcc="XVID")
    write_video(root / "pour.MOV", scene(seed=5), 30, fourcc="mp4v")
    write_rotated_mp4(root / "phone.mp4", scene(seed=6), 90)
    shutil.copy(root / "pick_spoon.webm", root / "pick_spoon (copy).webm")
    (root / "empty.mp4").write_bytes(b"")
    (root / "notes.mp4").write_text("these are my notes, not a video\n")
    good = (root / "push_box.avi").read_bytes()
    (root / "cut.avi").write_bytes(good[:400])
    mp4 = (root / "pour.MOV").read_bytes()
    (root / "half.mp4").write_bytes(mp4[: len(mp4) // 2])
    (root / "readme.txt").write_text("not a video suffix: ignored")
    (root / "labels.csv").write_text(
        "file,command\n"
        "pick_spoon.webm,pick the spoon\n"
        "kitchen/put_apple.MP4,put a red apple into the bowl\n"
        "push_box.avi,fly the box\n"
        "missing.mp4,pick cup\n"
        "phone.mp4,\n"
        "pick_spoon.webm,touch spoon\n"
    )
    return root


@pytest.fixture(scope="module")
def ingested(recordings, tmp_path_factory):
    ws_root = tmp_path_factory.mktemp("ws") / "ws"
    report = ingest_recorded(recordings, ws_root, labels=recordings / "labels.csv", height=HEIGHT, jobs=2,
                             progress=False)  # fmt: skip
    return Workspace.open(ws_root), report


def test_counts_add_up_to_the_files_found(ingested):
    ws, report = ingested
    assert report["files_found"] == 11  # labels.csv and readme.txt do not have a video suffix
    counts = (report["ingested"], report["duplicates"], report["skipped"], report["rejected"])
    assert counts == (6, 1, 0, 4) and sum(counts) == report["files_found"]
    assert {r["file"]: r["reason"] for r in report["rejected_files"]} == {
        "empty.mp4": "empty", "notes.mp4": "not_a_video", "cut.avi": "corrupt", "half.mp4": "truncated",
    }  # fmt: skip
    root = Path(report["directory"])
    [duplicate] = report["duplicate_files"]
    # of two copies, the labelled one is kept
    assert (duplicate["file"], duplicate["duplicate_of"]) == ("pick_spoon (copy).webm", str(root / "pick_spoon.webm"))
    assert duplicate["clip_id"] == clip_id_of(sha256_file(root / "pick_spoon.webm"))
    assert report["splits"] == {"self": 2, "unlabelled": 4}
    assert json.loads((ws.reports_dir / "ingest.json").read_text()) == report


def test_clip_rows(ingested, recordings):
    ws, _ = ingested
    rows = {Path(r["video_path"]).name: r for r in ws.load_clips().to_pylist()}
    assert sorted(rows) == ["open_pot.mkv", "phone.mp4", "pick_spoon.webm", "pour.MOV", "push_box.avi", "put_apple.MP4"]
    for name, row in rows.items():
        assert row["clip_id"] == "self:" + row["sha256"][:16]
        assert row["sha256"] == sha256_file(recordings / row["video_path"])
        assert Path(row["video_path"]).is_absolute()
        assert (row["source"], row["source_split"], row["video_status"]) == ("self", "self", "ok")
        assert row["num_frames"] == 24, name
        copy = probe(ws.media_dir / row["media_path"])
        if name == "pick_spoon.webm":  # VP9 WebM with one stream plays as it is: the file itself, linked
            assert row["media_path"] == f"self/{row['sha256'][:16]}/video.webm"
            assert (ws.media_dir / row["media_path"]).read_bytes() == (recordings / name).read_bytes()
            assert (copy.codec, copy.height, copy.fps) == ("vp9", row["height"], row["fps"])
        else:  # MPEG-4 Part 2 and MJPEG are transcoded to H.264 at 12 fps (or the source's lower rate)
            assert row["media_path"] == f"self/{row['sha256'][:16]}/video.mp4"
            assert (copy.codec, copy.pixel_format, min(copy.width, copy.height)) == ("h264", "yuv420p", HEIGHT)
            assert copy.width % 2 == 0 and copy.moov_first
            assert copy.fps == min(12.0, row["fps"])
        assert (ws.media_dir / row["thumbnail_path"]).is_file()
        assert 1 <= len(row["keyframes"]) <= 8 and row["keyframes"] == sorted(row["keyframes"])
        assert all((ws.media_dir / p).is_file() for p in row["keyframe_paths"])
    assert rows["pour.MOV"]["fps"] == 30.0 and rows["push_box.avi"]["codec"] == "mjpeg"
    phone = rows["phone.mp4"]
    assert phone["rotation"] == 90 and (phone["width"], phone["height"]) == (72, 96)
    phone_copy = probe(ws.media_dir / phone["media_path"])
    assert phone_copy.width < phone_copy.height  # the playable copy is upright
    spoon, apple = rows["pick_spoon.webm"], rows["put_apple.MP4"]
    assert (spoon["split"], spoon["command"], spoon["object_set"]) == ("self", "pick spoon", "standard")
    assert [apple[k] for k in ("primitive", "object", "preposition", "target")] == ["put", "apple", "into", "bowl"]
    assert apple["command"] == "put apple into bowl"
    assert rows["open_pot.mkv"]["split"] == "unlabelled" and rows["open_pot.mkv"]["command"] is None


def test_rejections_are_recorded_with_reason_and_line(ingested, recordings):
    ws, report = ingested
    rejected = ws.load_rejected().to_pylist()
    files = {r["entry_id"]: r for r in rejected if r["source_file"] != str(recordings / "labels.csv")}
    assert {k: v["reason"] for k, v in files.items()} == {
        "empty.mp4": "empty", "notes.mp4": "not_a_video", "cut.avi": "corrupt", "half.mp4": "truncated",
        "pick_spoon (copy).webm": "duplicate",
    }  # fmt: skip
    assert all(r["source"] == "self" and r["source_file"] == str(recordings / r["entry_id"]) for r in files.values())
    labels = [r for r in rejected if r["source_file"] == str(recordings / "labels.csv")]
    by_line = {r["detail"].split(":")[0]: (r["entry_id"], r["reason"], r["field"]) for r in labels}
    assert by_line == {
        "line 4": ("push_box.avi", "bad_command", "command"),
        "line 5": ("missing.mp4", "unknown_file", "file"),
        "line 6": ("phone.mp4", "bad_command", "command"),
        "line 7": ("pick_spoon.webm", "duplicate_label", "file"),
    }
    assert "'fly'" in next(r["detail"] for r in labels if r["entry_id"] == "push_box.avi")
    assert [b["line"] for b in report["labels"]["bad_rows"]] == [4, 5, 6, 7]
    assert (report["labels"]["rows"], report["labels"]["applied"]) == (6, 2)


def test_rerun_skips_everything_and_keeps_tables(ingested, recordings):
    ws, _ = ingested
    clips_before, rejected_before = ws.load_clips(), ws.load_rejected()
    report = ingest_recorded(recordings, ws.root, labels=recordings / "labels.csv", height=HEIGHT, progress=False)
    assert (report["ingested"], report["skipped"], report["duplicates"], report["rejected"]) == (0, 6, 1, 4)
    assert ws.load_clips().equals(clips_before)
    assert ws.load_rejected().equals(rejected_before)


def test_interrupted_run_resumes_with_the_new_files(tmp_path):
    src = tmp_path / "videos"
    write_video(src / "a.webm", scene(seed=7), 12)
    ws_root = tmp_path / "ws"
    assert ingest_recorded(src, ws_root, height=HEIGHT, progress=False)["ingested"] == 1
    write_video(src / "b.webm", scene(seed=8), 12)
    (src / "labels.json").write_text(json.dumps({"a.webm": "drop the lemon", "b.webm": {"action": "pull",
                                                 "object": "drawer"}}, indent=1))  # fmt: skip
    report = ingest_recorded(src, ws_root, labels=src / "labels.json", height=HEIGHT, progress=False)
    assert (report["ingested"], report["skipped"]) == (1, 1)
    rows = Workspace.open(ws_root).load_clips().to_pylist()
    commands = {Path(r["video_path"]).name: (r["command"], r["split"]) for r in rows}
    # a skipped clip takes the label the new sidecar gives it, without decoding again
    assert commands == {"a.webm": ("drop lemon", "self"), "b.webm": ("pull drawer", "self")}


def test_a_file_that_hangs_past_the_timeout_is_rejected(tmp_path):
    src = tmp_path / "videos"
    long_clip = np.repeat(scene(num_frames=30, seed=9), 10, axis=0)  # 300 frames: far more than 10 ms of work
    write_video(src / "long.avi", np.repeat(np.repeat(long_clip, 4, axis=1), 4, axis=2), 30, fourcc="MJPG")
    report = ingest_recorded(src, tmp_path / "ws", height=HEIGHT, timeout_s=0.01, progress=False)
    assert report["rejected_files"][0]["reason"] == "timeout"
    assert "long.avi: no result after 0.01 s" in report["rejected_files"][0]["detail"]
    assert Workspace.open(tmp_path / "ws").load_rejected()["reason"].to_pylist() == ["timeout"]
    clip_dir = Workspace.open(tmp_path / "ws").clip_media_dir(clip_id_of(sha256_file(src / "long.avi")))
    assert not clip_dir.exists()  # its half-written media are removed


def test_a_locked_workspace_is_refused(tmp_path):
    src = tmp_path / "videos"
    write_video(src / "a.webm", scene(), 12)
    ws = Workspace.create(tmp_path / "ws")
    with ws.lock(), pytest.raises(WorkspaceLocked, match="another v2c process"):
        ingest_recorded(src, ws.root, progress=False)
    assert ws.load_clips().num_rows == 0


@pytest.mark.parametrize(("fields", "expected"), [
    pytest.param({"command": "Pick the Spoon"}, ("pick", "spoon", None, None, "pick spoon"), id="command"),
    pytest.param({"command": "pour water bottle into a cup"}, ("pour", "bottle", "into", "cup", "pour bottle into cup"),
                 id="command-transfer"),
    pytest.param({"action": "put", "object": "banana", "preposition": "onto", "target": "plate"},
                 ("put", "banana", "onto", "plate", "put banana onto plate"), id="columns"),
    pytest.param({"action": "push", "object": "box", "preposition": "onto", "target": "plate"},
                 ("push", "box", None, None, "push box"), id="single-object-drops-target"),
])  # fmt: skip
def test_label_to_columns(fields, expected):
    columns = label_to_columns(fields)
    assert tuple(columns[k] for k in ("primitive", "object", "preposition", "target", "command")) == expected
    assert set(columns) <= set(schema.CLIPS.names)


def test_an_unlabelled_row_has_the_object_set_of_no_object_without_the_label_grammar():
    """ingest's unlabelled rows take objects.OTHER_SET, clip_object_set(None, None); importing ingest (and so
    objects) imports none of the grammar's packages (yaml, lemminflect, rapidfuzz)."""
    import subprocess
    import sys

    from v2c_data.objects import OTHER_SET, clip_object_set

    assert clip_object_set(None, None) == OTHER_SET
    code = ("import sys, v2c_data.ingest as i; "
            "print(sorted(m for m in ('yaml', 'lemminflect', 'rapidfuzz', 'v2c_data.commands') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stderr


@pytest.mark.parametrize(("fields", "field", "message"), [
    pytest.param({"command": "juggle balls"}, "command", "not one of the ten primitives", id="unknown-action"),
    pytest.param({"action": "pik", "object": "cup"}, "action", "'pik'", id="unknown-action-column"),
    pytest.param({"action": "pick", "object": ""}, "object", "no object", id="no-object"),
    pytest.param({"action": "put", "object": "cup", "preposition": "beside", "target": "bowl"}, "preposition",
                 "'beside'", id="bad-preposition"),
    pytest.param({"note": "x"}, "command", "needs a 'command'", id="nothing"),
])  # fmt: skip
def test_label_to_columns_errors(fields, field, message):
    with pytest.raises(LabelError, match=message) as caught:
        label_to_columns(fields)
    assert caught.value.field == field


def test_sidecar_shapes_and_errors(tmp_path):
    (tmp_path / "l.json").write_text('[\n {"file": "a.mp4", "command": "pick cup"},\n {"command": "pick cup"}\n]')
    rows = load_label_rows(tmp_path / "l.json")
    assert [(r.file, r.entry) for r in rows] == [("a.mp4", 0), ("", 1)]
    (tmp_path / "bad.json").write_text('{"a.mp4": "pick cup",\n "b.mp4" "pick cup"}')
    with pytest.raises(LabelError, match=r"bad.json: line 2: not valid JSON"):
        load_label_rows(tmp_path / "bad.json")
    (tmp_path / "bad.csv").write_text("name,what\na.mp4,pick cup\n")
    with pytest.raises(LabelError, match=r"bad.csv: line 1: the header needs a file column"):
        load_label_rows(tmp_path / "bad.csv")
    (tmp_path / "labels.txt").write_text("a.mp4 pick cup")
    with pytest.raises(LabelError, match="must be a .csv or .json"):
        load_label_rows(tmp_path / "labels.txt")


def test_cli_ingest(tmp_path):
    src = tmp_path / "videos"
    write_video(src / "a.mp4", scene(), 12, fourcc="mp4v")
    (src / "b.mp4").write_text("text")
    result = CliRunner().invoke(cli, ["ingest", str(src), "--workspace", str(tmp_path / "ws"), "--height", "48",
                                      "--jobs", "2", "--top-m", "2"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "2 files: 1 ingested, 0 duplicates, 0 skipped (already ingested), 1 rejected" in result.output
    assert "rejected b.mp4: not_a_video" in result.output
    [row] = Workspace.open(tmp_path / "ws").load_clips().to_pylist()
    assert len(row["keyframes"]) <= 2
    copy = probe(tmp_path / "ws" / "media" / row["media_path"])
    assert (copy.codec, copy.height) == ("h264", 48)
    usage = CliRunner().invoke(cli, ["ingest", str(src), "--workspace", str(tmp_path / "ws"), "--fps", "0"])
    assert usage.exit_code == 2 and "--fps" in usage.output
    usage = CliRunner().invoke(cli, ["ingest", str(src), "--workspace", str(tmp_path / "ws"), "--height", "tall"])
    assert usage.exit_code == 2 and "'source'" in usage.output and "'tall'" in usage.output


@pytest.mark.parametrize(("name", "content", "message"), [
    pytest.param("labels.csv", "file,command\nclip.webm,pick cup caf\xe9\n".encode("latin-1"), "not UTF-8 text",
                 id="latin-1-csv"),
    pytest.param("labels.json", b"\xff\xfe{}", "not UTF-8 text", id="utf-16-bom-json"),
    pytest.param("labels.csv", b'file,command\n"clip.webm,pick cup\n', "not a readable CSV file", id="open-quote"),
])  # fmt: skip
def test_unreadable_sidecar_is_one_line_naming_it(tmp_path, capsys, name, content, message):
    from v2c_data.cli import main

    (tmp_path / "videos").mkdir()
    (tmp_path / name).write_bytes(content)
    with pytest.raises(SystemExit) as exit_:
        main(["ingest", str(tmp_path / "videos"), "--workspace", str(tmp_path / "ws"),
              "--labels", str(tmp_path / name)])  # fmt: skip
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and err.count("\n") == 1 and f"{name}: {message}" in err, err


# ---- phone recordings written with PyAV: what the playable copy is -----------------------------------
@pytest.fixture(scope="module")
def phone_recordings(tmp_path_factory) -> Path:
    """H.264 portrait phone MP4 (rotation, audio), HEVC MP4, VP9 WebM (with and without audio), a
    variable-frame-rate HEVC, a faststart H.264 with no audio, and a truncated H.264."""
    from test_video import write_phone_h264

    from v2c_data.video import encode_video

    root = tmp_path_factory.mktemp("phone")
    write_phone_h264(root / "IMG_0001.MP4")
    encode_video(root / "IMG_0002.MOV", scene(num_frames=24, seed=11), 30, "libx265", rotation=90)
    encode_video(root / "clean.webm", scene(seed=12), 24, "libvpx-vp9", options={"deadline": "realtime"})
    encode_video(root / "talk.webm", scene(seed=13), 24, "libvpx-vp9", audio=True, options={"deadline": "realtime"})
    encode_video(root / "clean.mp4", scene(seed=14), 25, faststart=True)
    times = [i / 30 for i in range(12)] + [0.8 + i / 60 for i in range(12)]  # 30 fps, then 60 fps after a gap
    encode_video(root / "vfr.mp4", scene(num_frames=24, seed=15), 30, "libx265", times_s=times)
    full = encode_video(root / "whole.mp4", scene(num_frames=60, seed=16), 30, faststart=True).read_bytes()
    (root / "whole.mp4").unlink()
    (root / "cut.mp4").write_bytes(full[: len(full) // 2])
    return root


@pytest.fixture(scope="module")
def phone_ingested(phone_recordings, tmp_path_factory):
    ws_root = tmp_path_factory.mktemp("phone-ws") / "ws"
    report = ingest_recorded(phone_recordings, ws_root, jobs=2, progress=False)
    rows = {Path(r["video_path"]).name: r for r in Workspace.open(ws_root).load_clips().to_pylist()}
    return Workspace.open(ws_root), report, rows


def test_phone_files_are_kept_remuxed_or_transcoded(phone_ingested, phone_recordings):
    ws, report, rows = phone_ingested
    assert report["playable_copies"] == {"keep": 2, "remux": 2, "transcode": 2}
    assert {r["file"]: r["reason"] for r in report["rejected_files"]} == {"cut.mp4": "truncated"}
    copies = {name: probe(ws.media_dir / row["media_path"]) for name, row in rows.items()}
    for name in ("clean.webm", "clean.mp4"):  # played as they are: the same bytes, linked
        assert (ws.media_dir / rows[name]["media_path"]).read_bytes() == (phone_recordings / name).read_bytes()
    assert Path(rows["clean.mp4"]["media_path"]).name == "video.mp4"
    assert Path(rows["clean.webm"]["media_path"]).name == "video.webm"
    phone, talk = copies["IMG_0001.MP4"], copies["talk.webm"]  # remuxed: same frames, video stream only
    assert (phone.codec, phone.rotation, phone.width, phone.height, phone.fps) == ("h264", 90, 1080, 1920, 30.0)
    assert phone.num_streams == 1 and phone.moov_first and phone.num_frames == rows["IMG_0001.MP4"]["num_frames"]
    assert (talk.codec, talk.num_streams, talk.num_frames) == ("vp9", 1, 24)
    assert Path(rows["talk.webm"]["media_path"]).name == "video.webm"
    iphone = copies["IMG_0002.MOV"]  # HEVC: transcoded to H.264, upright, 240 px on the short side, 12 fps
    assert (iphone.codec, iphone.pixel_format, iphone.rotation, iphone.fps) == ("h264", "yuv420p", 0, 12.0)
    assert (iphone.width, iphone.height) == (240, 320)  # 72x96 upright: portrait stays portrait, 240 px wide
    assert iphone.num_frames == 10  # 24 frames at 30 fps: 0.8 s at 12 fps
    row = rows["IMG_0002.MOV"]
    assert (row["codec"], row["rotation"], row["width"], row["height"]) == ("hevc", 90, 72, 96)


def test_variable_frame_rate_copy_keeps_the_timeline(phone_ingested):
    ws, _, rows = phone_ingested
    row = rows["vfr.mp4"]
    assert row["num_frames"] == 24
    copy = probe(ws.media_dir / row["media_path"])
    # one frame per 1/12 s slot that has a source frame: 5 in the first 0.4 s, none in the gap, 3 after
    assert copy.num_frames == 5 + 3
    with VideoReader(ws.media_dir / row["media_path"]) as reader:
        times = [round(time_s * 12) for _, time_s, _ in reader.decoded()]
    assert times == [0, 1, 2, 3, 4, 9, 10, 11]  # 0.75 s onwards is slot 9: the gap is kept, not closed


def test_keyframes_and_thumbnail_of_a_portrait_phone_video_are_upright(phone_ingested):
    import cv2

    ws, _, rows = phone_ingested
    row = rows["IMG_0001.MP4"]
    first = cv2.imread(str(ws.media_dir / row["keyframe_paths"][0]))
    thumbnail = cv2.imread(str(ws.media_dir / row["thumbnail_path"]))
    # 1080x1920 portrait as shown; the strip's JPEGs are the analysis frames (240 px on the short side, as
    # v2c predict sees them), like the thumbnail
    assert first.shape == (426, 240, 3) and thumbnail.shape == (426, 240, 3)
    assert first[:20, 120, 0].min() > 200 and first[-20:, 120, 0].max() < 100  # the stored left edge is on top


def test_height_source_keeps_the_source_height(tmp_path, phone_recordings):
    src = tmp_path / "videos"
    src.mkdir()
    shutil.copy(phone_recordings / "IMG_0002.MOV", src)
    result = CliRunner().invoke(cli, ["ingest", str(src), "--workspace", str(tmp_path / "ws"), "--height", "source"])
    assert result.exit_code == 0, result.output
    [row] = Workspace.open(tmp_path / "ws").load_clips().to_pylist()
    copy = probe(tmp_path / "ws" / "media" / row["media_path"])
    assert (copy.codec, copy.width, copy.height) == ("h264", 72, 96)


def test_the_report_says_per_file_what_happened_and_accounts_for_every_label_row(tmp_path, capsys):
    """Issue 21 item 15: per-file outcomes, the original of two copies kept, label rows of duplicates and
    rejected files accounted for, and "1 file"."""
    from v2c_data.ingest import print_report

    src = tmp_path / "phone"
    write_video(src / "IMG_0412 copy.MOV", scene(seed=11), 12, fourcc="mp4v")
    shutil.copy(src / "IMG_0412 copy.MOV", src / "IMG_0412.MOV")
    write_video(src / "clip.webm", scene(seed=12), 12)
    (src / "broken.mp4").write_text("not a video")
    (src / "labels.csv").write_text(
        "file,command\n"
        "IMG_0412 copy.MOV,pick cup\n"  # line 2: a copy; line 5 labels the original
        "broken.mp4,pick spoon\n"  # line 3: a file that is rejected
        "clip.webm,push box\n"
        "IMG_0412.MOV,pick cup\n"
    )
    report = ingest_recorded(src, tmp_path / "ws", labels=src / "labels.csv", height=HEIGHT, progress=False)
    files = {f["file"]: f for f in report["files"]}
    assert {name: f["outcome"] for name, f in files.items()} == {
        "IMG_0412 copy.MOV": "duplicate", "IMG_0412.MOV": "transcoded", "broken.mp4": "rejected", "clip.webm": "kept",
    }  # fmt: skip
    assert files["IMG_0412 copy.MOV"]["detail"] == "same bytes as IMG_0412.MOV"  # the original name is kept
    assert files["IMG_0412.MOV"]["command"] == "pick cup" and files["clip.webm"]["command"] == "push box"
    assert files["broken.mp4"]["detail"].startswith("not_a_video: ")
    bad = {row["line"]: row for row in report["labels"]["bad_rows"]}
    assert bad[2]["reason"] == "duplicate_file" and "which line 5 labels" in bad[2]["detail"]
    assert "label that file instead" not in bad[2]["detail"]
    assert bad[3]["reason"] == "rejected_file" and "broken.mp4" in bad[3]["detail"]
    labels = report["labels"]
    assert labels["rows"] == labels["applied"] + len(labels["bad_rows"]) == 4  # every row is accounted for
    print_report(report)
    out = capsys.readouterr().out
    assert out.startswith("4 files: 2 ingested, 1 duplicate, 0 skipped (already ingested), 1 rejected\n")
    assert "  duplicate IMG_0412 copy.MOV: same bytes as IMG_0412.MOV" in out
    assert "  transcoded IMG_0412.MOV as self:" in out and "labelled 'pick cup'" in out
    assert "  kept clip.webm as self:" in out and "  rejected broken.mp4: not_a_video" in out
    assert "4 label rows, 2 applied, 2 not used" in out

    single = tmp_path / "one"
    write_video(single / "a.webm", scene(seed=13), 12)
    print_report(ingest_recorded(single, tmp_path / "ws1", height=HEIGHT, progress=False))
    assert capsys.readouterr().out.startswith("1 file: 1 ingested, 0 duplicates,")
