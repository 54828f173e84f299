"""Label Studio round trips against a real Label Studio server (issue 32): v2c's tasks imported through its REST
API, annotations made there, its JSON export imported back into the journal."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from v2c_data.interop.base import InteropError
from v2c_data.interop.label_studio import (
    CONFIG_NAME,
    TASKS_NAME,
    import_label_studio,
    label_config,
    read_label_studio,
    task_to_decisions,
    write_label_studio,
)
from v2c_data.review.store import ReviewStore
from v2c_data.testing import free_port

TOKEN = "v2c0interop0test0token0123456789"
USER = "ana@example.com"
START_TIMEOUT_S = 180.0  # a fresh data folder runs Label Studio's migrations first (~1-2 min); the template's: ~5 s


class LabelStudio:
    """A Label Studio server of this test module: REST calls with the user's token."""

    def __init__(self, url: str):
        self.url = url

    def call(self, method: str, path: str, body: object = None) -> object:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self.url + path, data=data, method=method, headers={
            "Authorization": f"Token {TOKEN}", "Content-Type": "application/json"})  # fmt: skip
        try:
            with urllib.request.urlopen(request, timeout=60) as response:
                return json.loads(response.read() or b"null")
        except urllib.error.HTTPError as err:
            raise AssertionError(f"{method} {path}: HTTP {err.code}: {err.read()[:1000]!r}") from err

    def project(self, title: str, config: str, tasks: list[dict]) -> int:
        project = self.call("POST", "/api/projects", {"title": title, "label_config": config})
        imported = self.call("POST", f"/api/projects/{project['id']}/import", tasks)
        assert imported["task_count"] == len(tasks), imported
        return project["id"]

    def tasks(self, project: int) -> list[dict]:
        found = self.call("GET", f"/api/tasks?project={project}&page_size=1000")
        return found["tasks"] if isinstance(found, dict) else found

    def annotate(self, task: int, result: list[dict], **extra) -> dict:
        return self.call("POST", f"/api/tasks/{task}/annotations", {"result": result, **extra})

    def export(self, project: int, path: Path) -> Path:
        path.write_text(json.dumps(self.call("GET", f"/api/projects/{project}/export?exportType=JSON")))
        return path


@pytest.fixture(scope="module")
def label_studio(tmp_path_factory, tool_python, tool_cache):
    """`label-studio start` on 127.0.0.1 with its own SQLite in a temp folder (a copy of the migrated template
    that `make label-studio` leaves in .cache/label-studio-template, when there), a legacy API token; stopped
    after the module."""
    python = tool_python("label-studio")
    data = tmp_path_factory.mktemp("label-studio") / "data"
    template = tool_cache / "label-studio-template"
    if template.is_dir():
        shutil.copytree(template, data)
    port = free_port()
    env = {**os.environ, "LABEL_STUDIO_BASE_DATA_DIR": str(data), "LATEST_VERSION_CHECK": "false",
           "COLLECT_ANALYTICS": "false", "SENTRY_DSN": "", "FRONTEND_SENTRY_DSN": ""}  # fmt: skip
    log = (data.parent / "server.log").open("wb")
    server = subprocess.Popen(
        [str(python), str(python.parent / "label-studio"), "start", "--no-browser", "--internal-host", "127.0.0.1",
         "--port", str(port), "--username", USER, "--password", "interop-test-password", "--user-token", TOKEN,
         "--enable-legacy-api-token"],
        stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=5) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                tail = (data.parent / "server.log").read_text(errors="replace")[-3000:]
                raise AssertionError(f"Label Studio did not start (exit {server.poll()}):\n{tail}")
            time.sleep(0.25)
        yield LabelStudio(url)
    finally:
        os.killpg(server.pid, signal.SIGTERM)  # its own session: the server and any child it started
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
        log.close()


def _fields(action: str, obj: str, target: str | None = None, preposition: str | None = None) -> list[dict]:
    """An annotation's answers as Label Studio's editor stores them."""
    result = [{"from_name": "action", "to_name": "video", "type": "choices", "value": {"choices": [action]}},
              {"from_name": "object", "to_name": "video", "type": "textarea", "value": {"text": [obj]}}]  # fmt: skip
    if target:
        result.append({"from_name": "target", "to_name": "video", "type": "textarea", "value": {"text": [target]}})
    if preposition:
        result.append({"from_name": "preposition", "to_name": "video", "type": "choices",
                       "value": {"choices": [preposition]}})  # fmt: skip
    return result


@pytest.fixture(scope="module")
def annotated(label_studio, predicted_workspace, tmp_path_factory):
    """v2c's tasks in a Label Studio project, four of them annotated through its API, and its JSON export."""
    ws = predicted_workspace
    out = tmp_path_factory.mktemp("ls-export")
    written = write_label_studio(ws, out)
    tasks = json.loads((out / TASKS_NAME).read_text())
    project = label_studio.project("v2c", (out / CONFIG_NAME).read_text(), tasks)
    stored = {t["data"]["clip_id"]: t for t in label_studio.tasks(project)}
    predicted = [c for c in ws.predicted if c in stored]
    assert len(predicted) >= 4, predicted
    by_clip = {t["data"]["clip_id"]: t for t in tasks}
    user = label_studio.call("GET", "/api/current-user/whoami")
    accepted, corrected, skipped, rejected = predicted[:4]
    shown = by_clip[accepted]["predictions"][0]["result"]  # the proposal, boxes and fields, submitted as it is
    assert {r["type"] for r in shown} >= {"videorectangle", "choices", "textarea"}
    made = {
        accepted: label_studio.annotate(stored[accepted]["id"], shown),
        corrected: label_studio.annotate(stored[corrected]["id"], _fields("put", "a red apple", "the bowl", "into")),
        skipped: label_studio.annotate(stored[skipped]["id"], [], was_cancelled=True),
        rejected: label_studio.annotate(stored[rejected]["id"], [
            {"from_name": "verdict", "to_name": "video", "type": "choices", "value": {"choices": ["reject"]}}]),
    }
    path = label_studio.export(project, out / "export.json")
    return {"ws": ws, "written": written, "tasks": tasks, "stored": stored, "project": project, "export": path,
            "made": made, "user": user, "clips": {"accepted": accepted, "corrected": corrected, "skipped": skipped,
                                                   "rejected": rejected}}  # fmt: skip


def test_label_studio_takes_the_config_tasks_and_predictions(annotated, label_studio):
    ws, tasks, stored = annotated["ws"], annotated["tasks"], annotated["stored"]
    assert annotated["written"]["tasks"] == len(tasks) == len(stored)
    project = label_studio.call("GET", f"/api/projects/{annotated['project']}")
    assert project["label_config"].strip() == label_config().strip()
    with_predictions = [t for t in tasks if "predictions" in t]
    run = json.loads((ws.predictions_dir / "default.json").read_text())["run"]
    assert with_predictions and all(t["predictions"][0]["model_version"] == run for t in with_predictions
                                    if t["data"]["clip_id"] in ws.predicted)  # fmt: skip
    predictions = label_studio.call("GET", f"/api/predictions?project={annotated['project']}")
    assert len(predictions) == len(with_predictions)
    boxes = [r for p in predictions for r in p["result"] if r["type"] == "videorectangle"]
    assert boxes and {label for r in boxes for label in r["value"]["labels"]} <= {"object", "target", "hand"}
    assert all(s["frame"] >= 1 and 0 <= s["x"] <= 100 for r in boxes for s in r["value"]["sequence"])


def test_v2c_export_format_label_studio_writes_the_same_tasks(annotated, capsys):
    from v2c_data.cli import main

    ws = annotated["ws"]
    main(["export", str(ws.root), "--format", "label-studio", "--name", "ls"])
    assert f"{len(annotated['tasks'])} tasks" in capsys.readouterr().out
    assert json.loads((ws.exports_dir / "ls" / TASKS_NAME).read_text()) == annotated["tasks"]
    assert (ws.exports_dir / "ls" / CONFIG_NAME).read_text() == label_config()


def test_the_journal_holds_exactly_what_was_annotated(annotated):
    ws, clips, made = annotated["ws"], annotated["clips"], annotated["made"]
    user = annotated["user"]
    report = import_label_studio(ws, annotated["export"], reviewers={str(user["id"]): "ana"})
    assert (report.stored, report.unchanged) == (4, 0)
    with ReviewStore.open(ws) as store:
        rows = {row["clip_id"]: row for row in store.to_table().to_pylist()}
    assert set(rows) == set(clips.values())
    accepted, corrected = rows[clips["accepted"]], rows[clips["corrected"]]
    label = {c["clip_id"]: c for c in ws.load_clips().to_pylist()}[clips["accepted"]]
    assert (accepted["status"], accepted["command"]) == ("accepted", label["command"])
    assert (corrected["status"], corrected["command"]) == ("corrected", "put apple into bowl")
    assert rows[clips["skipped"]]["status"] == "skipped" and rows[clips["rejected"]]["status"] == "rejected"
    assert {row["reviewer"] for row in rows.values()} == {"ana"}
    assert {row["decision_id"].split("@")[0] for row in rows.values()} == {
        f"label-studio:{made[c]['id']}" for c in clips.values()}  # fmt: skip
    again = import_label_studio(ws, annotated["export"], reviewers={str(user["id"]): "ana"})
    assert (again.stored, again.unchanged) == (0, 4)  # the same export twice stores nothing twice
    with ReviewStore.open(ws) as store:
        assert store.to_table().num_rows == 4


def test_an_export_of_another_project_names_the_task_and_field(label_studio, predicted_workspace, tmp_path, capsys):
    config = ('<View><Image name="image" value="$image"/><Choices name="kind" toName="image">'
              '<Choice value="cat"/><Choice value="dog"/></Choices></View>')  # fmt: skip
    project = label_studio.project("pets", config, [{"data": {"image": "/static/images/logo.png"}}])
    (task,) = label_studio.tasks(project)
    label_studio.annotate(task["id"], [{"from_name": "kind", "to_name": "image", "type": "choices",
                                        "value": {"choices": ["cat"]}}])  # fmt: skip
    path = label_studio.export(project, tmp_path / "pets.json")
    with pytest.raises(InteropError, match=f"task {task['id']}: data.clip_id missing"):
        read_label_studio(path)
    _assert_cli_refuses(predicted_workspace, path, capsys, f"task {task['id']}: data.clip_id missing")


def _assert_cli_refuses(ws, path: Path, capsys, said: str, lines: int = 1) -> None:
    from v2c_data.cli import main

    before = _journal_rows(ws)
    with pytest.raises(SystemExit) as exit_:
        main(["import", "label-studio", str(ws.root), str(path)])
    err = capsys.readouterr().err
    assert exit_.value.code == 1 and err.startswith("error: ") and said in err and "Traceback" not in err
    assert err.count("\n") == lines, err
    assert _journal_rows(ws) == before  # nothing stored from a file that failed


def _journal_rows(ws) -> int:
    with ReviewStore.open(ws) as store:
        return store.to_table().num_rows


def test_a_truncated_export_is_one_line_and_stores_nothing(annotated, tmp_path, capsys):
    text = annotated["export"].read_text()
    cut = tmp_path / "cut.json"
    cut.write_text(text[: len(text) // 2])
    _assert_cli_refuses(annotated["ws"], cut, capsys, "cut.json: not a Label Studio JSON export")


def test_one_refused_annotation_stores_none_of_the_file(annotated, label_studio, tmp_path, capsys):
    """A new object name typed in Label Studio is refused like on the page (unless --confirm-new), and the
    file's other, valid annotations are not stored either; each refusal names its task."""
    ws, stored = annotated["ws"], annotated["stored"]
    clip = annotated["clips"]["corrected"]
    other = next(c for c in stored if c not in annotated["clips"].values())
    zorblat = label_studio.annotate(stored[clip]["id"], _fields("pick", "zorblat"))
    label_studio.annotate(stored[other]["id"], _fields("pick", "cup"))
    path = label_studio.export(annotated["project"], tmp_path / "second.json")
    said = f"task {stored[clip]['id']} annotation {zorblat['id']}: clip {clip}: object 'zorblat' is not in"
    _assert_cli_refuses(ws, path, capsys, said, lines=2)
    report = import_label_studio(ws, path, confirm_new=True)
    assert (report.stored, report.unchanged) == (2, 4)


@pytest.mark.parametrize(
    ("task", "said"),
    [
        pytest.param({"id": 4, "data": {"clip_id": "ssv2:1"}, "annotations": [
            {"id": 1, "result": [{"from_name": "colour", "value": {"choices": ["red"]}}]}]},
            "task 4 annotation 1: result[0].from_name 'colour' is not a control", id="unknown-control"),
        pytest.param({"id": 5, "data": {"clip_id": "ssv2:1"}, "annotations": [
            {"id": 2, "result": [{"from_name": "verdict", "value": {"choices": ["maybe"]}}]}]},
            "task 5 annotation 2: verdict 'maybe' is not one of reject, flag", id="unknown-verdict"),
        pytest.param({"id": 6, "data": {"clip_id": "ssv2:1"}, "annotations": [{"result": []}]},
                     "task 6: an annotation without an id", id="no-annotation-id"),
    ],
)  # fmt: skip
def test_entries_that_are_not_v2c_fields_name_the_task_and_field(task, said):
    with pytest.raises(InteropError, match=said.replace("[", r"\[").replace("]", r"\]")):
        task_to_decisions(task)
