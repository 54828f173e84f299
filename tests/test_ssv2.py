import csv
import json
import os
import shutil
import tempfile
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from v2c_data import schema
from v2c_data.commands import PREPOSITIONS
from v2c_data.ssv2 import PROFILES, BuildError, build_ssv2, class_name_of, load_templates

TEMPLATES = {p: list(csv.DictReader(path.open(encoding="utf-8"))) for p, path in PROFILES.items()}
LABELS = {row["class_name"]: row["template_id"] for row in TEMPLATES["strict"]}


def entry(video_id, template, *placeholders, label=None):
    text = template
    for p in placeholders:
        text = text[: text.index("[")] + p + text[text.index("]") + 1 :]
    return {"id": str(video_id), "label": label if label is not None else text.lower(),
            "template": template, "placeholders": list(placeholders)}  # fmt: skip


def write_files(tmp_path, train, validation=(), test=None, newline="\r\n"):
    src = tmp_path / "src"
    src.mkdir(parents=True, exist_ok=True)
    (src / "labels.json").write_text(json.dumps(LABELS, indent=1))

    def dump(name, entries):
        body = "[" + newline + ("," + newline).join(json.dumps(e) for e in entries) + newline + "]"
        (src / name).write_bytes(body.encode("utf-8"))
        return src / name

    files = {"labels": src / "labels.json", "train": dump("train.json", train),
             "validation": dump("validation.json", list(validation))}  # fmt: skip
    if test is not None:
        files["test"] = dump("test.json", test)
    return files


def build(tmp_path, train, validation=(), test=None, **kwargs):
    files = write_files(tmp_path, train, validation, test)
    report = build_ssv2(**files, workspace=tmp_path / "ws", **kwargs)
    clips = pq.read_table(tmp_path / "ws" / "clips.parquet").to_pandas().set_index("clip_id")
    rejected = pq.read_table(tmp_path / "ws" / "rejected.parquet").to_pandas()
    return report, clips, rejected


# ---- the template mapping -------------------------------------------------------------------------
@pytest.mark.parametrize("profile", ["strict", "broad"])
def test_mapping_lists_all_174_templates(profile):
    rows = TEMPLATES[profile]
    assert [int(r["template_id"]) for r in rows] == list(range(174))
    assert len(load_templates(PROFILES[profile])) == 174


@pytest.mark.parametrize("row", TEMPLATES["strict"], ids=lambda r: r["template_id"])
def test_every_template_row_is_consistent(row):
    assert class_name_of(row["template"]) == row["class_name"]
    num_slots = row["template"].count("[")
    if row["primitive"]:
        assert row["primitive"] in schema.PRIMITIVES and not row["excluded_reason"]
        assert 1 <= int(row["object_slot"]) <= num_slots
        if row["target_slot"]:
            assert row["primitive"] in schema.TRANSFER_PRIMITIVES
            assert row["preposition"] in PREPOSITIONS
            assert row["target_slot"] != row["object_slot"]
    else:
        assert row["excluded_reason"] and not row["object_slot"]


def test_strict_excludes_pretending_showing_camera_and_physics():
    reasons = {r["class_name"]: r["excluded_reason"] for r in TEMPLATES["strict"]}
    assert reasons["Pretending to pick something up"] == "pretending"
    assert reasons["Showing something to the camera"] == "showing"
    assert reasons["Turning the camera left while filming something"] == "camera_motion"
    assert reasons["Something falling like a rock"] == "physics"
    assert reasons["Failing to put something into something because something does not fit"] == "failed_attempt"


def test_broad_maps_attempts_to_the_attempted_primitive():
    broad = {r["class_name"]: r for r in TEMPLATES["broad"]}
    assert broad["Pretending to pick something up"]["primitive"] == "pick"
    assert broad["Pretending to put something into something"]["preposition"] == "into"
    assert broad["Showing something to the camera"]["excluded_reason"] == "showing"


def test_template_csv_errors_name_the_line(tmp_path):
    rows = TEMPLATES["strict"]
    path = tmp_path / "bad.csv"
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows[:5] + [{**rows[5], "primitive": "grab"}])
    with pytest.raises(BuildError, match=r"bad.csv:7: primitive 'grab'"):
        load_templates(path)


def test_labels_file_that_disagrees_with_the_mapping_is_an_error(tmp_path):
    files = write_files(tmp_path, [])
    labels = dict(LABELS, **{"Closing something": "99"})
    files["labels"].write_text(json.dumps(labels))
    with pytest.raises(BuildError, match="'Closing something' has id '99'"):
        build_ssv2(**files, workspace=tmp_path / "ws")


# ---- entries -> clips -----------------------------------------------------------------------------
def test_commands_objects_and_splits(tmp_path):
    train = [
        entry(1, "Putting [something] into [something]", "a red apple", "the bowl"),
        entry(2, "Pouring [something] into [something]", "water bottle", "mugs"),
        entry(3, "Picking [something] up", "carrots"),
        entry(4, "Putting [number of] [something] onto [something]", "3", "eggs", "a plate"),
        entry(5, "Touching (without moving) [part] of [something]", "the lid", "kettle"),
        entry(6, "Pretending to pick [something] up", "spoon"),
        entry(7, "[Something] falling like a rock", "knife"),
    ]
    validation = [entry(8, "Pushing [something] from left to right", "a glas bottle")]
    report, clips, _ = build(tmp_path, train, validation, test=[{"id": "9"}])
    expected = ["put apple into bowl", "standard", "train"]
    assert clips.loc["ssv2:1", ["command", "object_set", "split"]].tolist() == expected
    assert clips.loc["ssv2:2", "command"] == "pour bottle into cup"
    assert clips.loc["ssv2:3", ["command", "object_set", "split"]].tolist() == ["pick carrot", "novel", "test_novel"]
    assert clips.loc["ssv2:4", ["object_text", "command"]].tolist() == ["eggs", "put egg onto plate"]
    assert clips.loc["ssv2:5", ["object_text", "command"]].tolist() == ["kettle", "touch kettle"]
    assert clips.loc["ssv2:6", ["split", "excluded_reason"]].tolist() == ["excluded", "pretending"]
    assert clips.loc["ssv2:7", "excluded_reason"] == "physics" and pd.isna(clips.loc["ssv2:7", "command"])
    assert clips.loc["ssv2:8", ["command", "split"]].tolist() == ["push bottle", "test"]
    assert clips.loc["ssv2:9", ["split", "source_split"]].tolist() == ["unlabelled", "test"]
    assert report["splits"] == {"test": 1, "test_novel": 1, "train": 4, "unlabelled": 1}
    assert report["per_primitive"]["put"] == {"train": 2}


def test_broad_profile_keeps_pretended_actions(tmp_path):
    _, clips, _ = build(tmp_path, [entry(6, "Pretending to pick [something] up", "spoon")], profile="broad")
    assert clips.loc["ssv2:6", ["command", "split"]].tolist() == ["pick spoon", "train"]


BAD_ENTRIES = [
    pytest.param({"label": "x", "template": "Closing [something]", "placeholders": ["box"]}, "id", "missing_field",
                 id="missing-id"),
    pytest.param({"id": "5", "label": "closing box", "placeholders": ["box"]}, "template", "missing_field",
                 id="missing-template"),
    pytest.param({"id": [5], "label": "x", "template": "Closing [something]", "placeholders": ["box"]}, "id",
                 "wrong_type", id="id-wrong-type"),
    pytest.param({"id": "5", "label": "x", "template": "Closing [something]", "placeholders": "box"},
                 "placeholders", "wrong_type", id="placeholders-not-a-list"),
    pytest.param(entry(5, "Juggling [something]", "balls"), "template", "unknown_template", id="unknown-template"),
    pytest.param({**entry(5, "Closing [something]", "box"), "placeholders": ["box", "lid"]}, "placeholders",
                 "placeholder_count", id="count-mismatch"),
    pytest.param(entry(5, "Closing [something]", "shoe\x7f"), "placeholders[0]", "control_characters",
                 id="control-character"),
    pytest.param(entry(5, "Closing [something]", "something"), "placeholders[0]", "empty_placeholder",
                 id="literal-something"),
    pytest.param(entry(5, "Closing [something]", "  "), "placeholders[0]", "empty_placeholder", id="blank"),
    pytest.param("not an object", "entry", "wrong_type", id="not-an-object"),
    pytest.param({**entry(5, "Closing [something]", "box"), "id": "\u0661\u0662"}, "id", "wrong_type",
                 id="non-ascii-digits"),
]  # fmt: skip


@pytest.mark.parametrize(("bad", "field", "reason"), BAD_ENTRIES)
def test_bad_entries_are_rejected_with_field_and_reason(tmp_path, bad, field, reason):
    good = entry(1, "Closing [something]", "a box")
    report, clips, rejected = build(tmp_path, [good, bad])
    assert list(clips.index) == ["ssv2:1"]
    assert rejected[["entry_index", "field", "reason"]].values.tolist() == [[1, field, reason]]
    assert rejected["source_file"].iloc[0].endswith("train.json")
    assert report["rejected"] == {reason: 1} and report["input_entries"] == 2


def test_duplicate_ids_are_rejected(tmp_path):
    _, clips, rejected = build(tmp_path, [entry(1, "Closing [something]", "box")],
                               [entry(1, "Opening [something]", "box")])  # fmt: skip
    assert clips.loc["ssv2:1", "source_split"] == "train"
    assert rejected["reason"].tolist() == ["duplicate_id"]


def test_strict_mode_names_file_entry_id_and_field(tmp_path):
    files = write_files(tmp_path, [entry(1, "Closing [something]", "box"), entry(77, "Closing [something]", "")])
    with pytest.raises(BuildError, match=r"train.json: entry 1 \(id 77\): field placeholders\[0\]"):
        build_ssv2(**files, workspace=tmp_path / "ws", strict_entries=True)
    assert not (tmp_path / "ws" / "clips.parquet").exists()


def test_lf_and_crlf_and_bom_give_the_same_clips(tmp_path):
    entries = [entry(1, "Closing [something]", "box"), entry(2, "Putting [something] onto [something]", "cup", "plate")]
    outputs = []
    for newline, bom in (("\n", b""), ("\r\n", b"\xef\xbb\xbf")):
        root = tmp_path / newline.encode().hex()
        files = write_files(root, entries, newline=newline)
        files["train"].write_bytes(bom + files["train"].read_bytes())
        build_ssv2(**files, workspace=root / "ws")
        outputs.append(pq.read_table(root / "ws" / "clips.parquet").drop(["video_path"]))
    assert outputs[0].equals(outputs[1])


def test_missing_videos_are_recorded_per_clip(tmp_path):
    videos = tmp_path / "videos"
    videos.mkdir()
    (videos / "1.webm").write_bytes(b"")
    files = write_files(tmp_path, [entry(1, "Closing [something]", "box"), entry(2, "Opening [something]", "box")])
    report = build_ssv2(**files, videos=videos, workspace=tmp_path / "ws")
    clips = pq.read_table(tmp_path / "ws" / "clips.parquet").to_pandas().set_index("clip_id")
    assert clips["video_status"].to_dict() == {"ssv2:1": "ok", "ssv2:2": "missing"}
    assert clips.loc["ssv2:2", "split"] == "train"
    assert report["videos"]["missing"] == 1


def test_rebuild_is_byte_identical(tmp_path):
    files = write_files(tmp_path, [entry(i, "Closing [something]", "box") for i in (3, 1, 2)], test=[{"id": "9"}])
    build_ssv2(**files, workspace=tmp_path / "ws")
    first = [(tmp_path / "ws" / name).read_bytes() for name in ("clips.parquet", "rejected.parquet")]
    build_ssv2(**files, workspace=tmp_path / "ws")
    assert [(tmp_path / "ws" / name).read_bytes() for name in ("clips.parquet", "rejected.parquet")] == first


def test_rebuild_keeps_self_recorded_clips(tmp_path):
    files = write_files(tmp_path, [entry(1, "Closing [something]", "box")])
    build_ssv2(**files, workspace=tmp_path / "ws")
    from v2c_data.workspace import Workspace

    ws = Workspace.open(tmp_path / "ws")
    own = schema.from_rows([{"clip_id": "self:abc", "source": "self", "source_split": "self", "split": "unlabelled",
                             "object_set": "other"}], schema.CLIPS, "test")  # fmt: skip
    ws.replace_clips(own)
    build_ssv2(**files, workspace=tmp_path / "ws")
    assert sorted(ws.load_clips()["clip_id"].to_pylist()) == ["self:abc", "ssv2:1"]


def test_build_report_is_saved(tmp_path):
    report, _, _ = build(tmp_path, [entry(1, "Closing [something]", "box")])
    saved = json.loads((tmp_path / "ws" / "reports" / "build.json").read_text())
    assert saved == report
    assert saved["paper"] == {"train": 118_562, "test": 12_480}


# ---- properties -----------------------------------------------------------------------------------
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=5), children, max_size=3),
    max_leaves=6,
)
templates = st.sampled_from([r["template"] for r in TEMPLATES["strict"]] + ["Juggling [something]"])
entries = st.one_of(
    json_values,
    st.fixed_dictionaries(
        {"id": st.one_of(st.integers(0, 50).map(str), st.integers(0, 50), json_values),
         "label": st.text(max_size=10), "template": templates,
         "placeholders": st.lists(st.sampled_from(["box", "a cup", "something", "", "carrots", "x\x01", "3", "the"]),
                                  max_size=3)}  # fmt: skip
    ),
)


SHM = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(train=st.lists(entries, max_size=12), validation=st.lists(entries, max_size=6))
def test_no_input_crashes_the_build_and_every_entry_is_accounted_for(tmp_path_factory, train, validation):
    # 60 builds, each writing its files atomically (two fsyncs a file): in RAM where the machine has a tmpfs, so
    # the examples wait for no disk (the build's output is what is checked here, not its durability)
    root = Path(tempfile.mkdtemp(prefix="v2c-prop-", dir=SHM)) if SHM else tmp_path_factory.mktemp("prop")
    try:
        report, clips, rejected = build(root, train, validation)
        assert report["input_entries"] == len(train) + len(validation) == len(clips) + len(rejected)
        placed = sum(n for s, n in report["splits"].items() if s != "excluded")
        assert placed + sum(report["excluded"].values()) + sum(report["rejected"].values()) == report["input_entries"]
        assert not ((clips["split"] == "train") & (clips["object_set"] == "novel")).any()
    finally:
        shutil.rmtree(root, ignore_errors=True)


# ---- the real files -------------------------------------------------------------------------------
def test_real_validation_file(tmp_path, real_ssv2):
    empty = tmp_path / "train.json"
    empty.write_text("[]")
    report = build_ssv2(labels=real_ssv2 / "something-something-v2-labels.json", train=empty,
                        validation=real_ssv2 / "something-something-v2-validation.json",
                        test=real_ssv2 / "something-something-v2-test.json", workspace=tmp_path / "ws")  # fmt: skip
    assert report["input_entries"] == 24_777 + 27_157
    assert report["splits"]["unlabelled"] == 27_157
    kept = report["splits"]["test"] + report["splits"]["test_novel"]
    print(f"real validation: {kept} mapped clips (paper's test set: 12,480); rejected {report['rejected']}")
    assert 10_000 < kept < 15_000
    assert report["rejected"]["control_characters"] == 1  # 'shoe\x7f' in entry 35035
    clips = pq.read_table(tmp_path / "ws" / "clips.parquet").to_pandas().set_index("clip_id")
    assert clips.loc["ssv2:74225", ["split", "excluded_reason"]].tolist() == ["excluded", "not_a_primitive"]
