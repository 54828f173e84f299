"""The review UI's JSON API (``/v2c/api``) against a running app, over real HTTP, and its raw file routes.

Every test decides its own clips (``fresh``), so no test depends on another having run first.
"""

from __future__ import annotations

import http.client
import itertools
import json
import os
import shutil
import uuid
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest
from click.testing import CliRunner

from v2c_data.cli import cli
from v2c_data.export import load_export
from v2c_data.review.app import launch
from v2c_data.review.store import ReviewStore
from v2c_data.testing import free_port

_taken = itertools.count()



@pytest.fixture(scope="module")
def api(running_app):
    with httpx.Client(base_url=running_app[0].rstrip("/") + "/v2c/api", timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def unpredicted(review_workspace) -> list[str]:
    """Labelled, reviewable clips without a prediction, in id order (tests take them with ``fresh``)."""
    clips = review_workspace.load_clips().to_pylist()
    return [c["clip_id"] for c in clips if c["command"] and c["split"] in ("train", "test", "test_novel")
            and c["clip_id"] not in review_workspace.predicted]  # fmt: skip


def fresh(unpredicted) -> str:
    """A clip no other test decides."""
    return unpredicted[next(_taken)]


def post(api, path, **body):
    return api.post(path, json=body)


def view(api, clip, **body) -> dict:
    answer = post(api, "/view", clip_id=clip, step=0, **body)
    assert answer.status_code == 200, answer.text
    return answer.json()["view"]


def decide(api, kind, shown, reviewer="ana", **fields) -> httpx.Response:
    body = {"kind": kind, "clip_id": shown["clip"], "base_revision": shown["revision"], "reviewer": reviewer,
            "decision_id": str(uuid.uuid4()), **{k: shown["fields"].get(k) for k in ("action", "object", "preposition",
                                                                                      "target")}}  # fmt: skip
    return post(api, "/decide", **{**body, **fields})


def journal(ws) -> list:
    with ReviewStore(ws.review_db_path) as store:
        return store.to_table().to_pylist()


def get(url: str, path: str, method: str = "GET", body: bytes | None = None) -> tuple[int, bytes]:
    """``path`` exactly as written (no client-side ``..`` folding)."""
    parsed = urlparse(url)
    conn = http.client.HTTPConnection(parsed.hostname, parsed.port, timeout=10)
    conn.request(method, path, body=body, headers={"Content-Type": "multipart/form-data; boundary=x"} if body else {})
    response = conn.getresponse()
    return response.status, response.read()


@pytest.fixture
def own_api(review_workspace, tmp_path):
    """An app on a private copy of the workspace with an empty journal: its queue is the default one, whatever
    the other tests (sharing ``running_app``) decided before, in any order."""
    root = tmp_path / "ws"
    shutil.copytree(review_workspace.root, root, ignore=shutil.ignore_patterns("review.sqlite*", "exports"))
    port = free_port()
    demo, app = launch(root, port=port, block=False)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}/v2c/api", timeout=30) as client:
            yield client
    finally:
        demo.close()
        app.close()


def test_queue_orders_by_uncertainty_and_prefills_the_prediction(own_api, review_workspace):
    api = own_api
    first = post(api, "/view", clip_id=None, step=0).json()["view"]
    assert first["clip"] == review_workspace.predicted[-1]  # lowest top-1 model score
    assert first["fields"]["action"] == "touch" and first["fields"]["command"].startswith("touch ")
    assert first["predicted"]["score"] == pytest.approx(0.4) and first["predicted"]["score_source"] == "model"
    assert first["predicted"]["topk"][0]["score"] == pytest.approx(0.4) and len(first["predicted"]["topk"]) == 5
    assert first["selections"][0]["role"] == "object" and first["selections"][0]["crop"].endswith("crop_object.jpg")
    assert first["keyframes"][0]["frame"] == 3 and first["keyframes"][0]["url"].endswith("kf_3.jpg")
    assert first["order_note"] is None  # the run has model scores
    following = post(api, "/view", clip_id=first["clip"], step=1).json()["view"]
    assert following["clip"] == review_workspace.predicted[-2]
    assert post(api, "/view", clip_id=following["clip"], step=-1).json()["view"]["clip"] == first["clip"]
    page = post(api, "/queue", filters={"order": "id"}, page=1).json()
    ids = [row["clip_id"] for row in page["rows"]]
    default = [c for c in review_workspace.load_clips().to_pylist() if c["split"] != "excluded"]
    assert ids == sorted(ids) and len(ids) == 25 and page["total"] == len(default)


def test_filters_split_primitive_and_disagreement(api, review_workspace):
    rows = post(api, "/queue", filters={"split": "test", "order": "id"}, page=1).json()["rows"]
    assert rows and {row["split"] for row in rows} == {"test"}
    disagree = post(api, "/queue", filters={"disagree": True}, page=1).json()["rows"]
    assert [row["clip_id"] for row in disagree] == [review_workspace.predicted[-1]]
    first_put = post(api, "/view", clip_id=None, step=0, filters={"primitive": "put", "order": "id"}).json()["view"]
    assert first_put["fields"]["action"] == "put"
    bad = post(api, "/queue", filters={"split": "nowhere"}, page=1)
    assert bad.status_code == 400 and "split filter 'nowhere' is not one of" in bad.json()["error"]


def test_accept_saves_then_shows_saved_history_and_progress(api, review_workspace, unpredicted):
    clip = fresh(unpredicted)
    shown = view(api, clip)
    answer = decide(api, "accept", shown, reviewer="ben")
    assert answer.status_code == 200, answer.text
    saved = answer.json()["saved"]
    assert saved["text"].startswith(f"Saved {clip}: accepted") and saved["status"] == "accepted"
    with ReviewStore(review_workspace.review_db_path) as store:
        assert store.latest_decision(clip).revision == saved["revision"]  # committed before "Saved" came back
    assert answer.json()["view"]["clip"] != clip  # moved on to the next clip
    again = view(api, clip)
    assert again["revision"] == saved["revision"] and again["status"] == "accepted"
    assert again["history"][0]["reviewer"] == "ben" and again["history"][0]["status"] == "accepted"
    accepted = post(api, "/queue", filters={"status": "accepted", "order": "id"}, page=1).json()["rows"]
    assert clip in [row["clip_id"] for row in accepted]
    assert answer.json()["progress"]["you"] >= 1 and "by_reviewer" not in answer.json()["progress"]  # never who


def test_correction_normalises_free_text_and_composes_by_the_grammar(api, unpredicted):
    clip = fresh(unpredicted)
    composed = post(api, "/compose", clip_id=clip, action="pour", object="Water Bottle", preposition="into",
                    target="a glass").json()  # fmt: skip
    assert composed == {"command": "pour bottle into glass", "error": None, "new_names": {},
                        "reduced": {"object": {"typed": "Water Bottle", "stored": "bottle", "dropped": ["water"]}},
                        "unused": {}, "preposition": "into", "target": "glass"}
    assert post(api, "/compose", clip_id=clip, action="pick", object="", preposition=None,
                target="").json()["error"].endswith("needs an object name, got ''")  # fmt: skip
    shown = view(api, clip)
    asked = decide(api, "correct", shown, action="pour", object="Water Bottle", preposition="into", target="the cups")
    assert asked.status_code == 409 and asked.json()["reduced"] == {  # words left out: the reviewer sees it first
        "object": {"typed": "Water Bottle", "stored": "bottle", "dropped": ["water"]}}
    assert "object 'Water Bottle' would be stored as 'bottle'" in asked.json()["error"]
    answer = decide(api, "correct", shown, action="pour", object="Water Bottle", preposition="into",
                    target="the cups", confirm_new=True)  # fmt: skip
    assert answer.json()["saved"]["text"] == f"Saved {clip}: corrected pour bottle into cup " \
        f"(revision {answer.json()['saved']['revision']})"  # fmt: skip


@pytest.mark.parametrize(
    ("clip", "fields", "status", "match"),
    [
        pytest.param("ssv2:999999", {}, 404, "'ssv2:999999' is not in this workspace", id="unknown-clip"),
        pytest.param("../../etc/passwd", {}, 404, "is not in this workspace", id="path-as-clip"),
        pytest.param(None, {}, 404, "None' is not in this workspace", id="no-clip"),
        pytest.param("FRESH", {"action": "fly"}, 400, "action 'fly' is not one of the ten", id="action-outside-ten"),
        pytest.param("FRESH", {"action": "undone"}, 400, "action 'undone' is not one of the ten",
                     id="status-as-action"),
        pytest.param("FRESH", {"kind": "undone"}, 400, "kind 'undone' is not one of", id="status-as-kind"),
        pytest.param("FRESH", {"reviewer": " "}, 400, "type your name in the Reviewer field", id="no-reviewer"),
        pytest.param("FRESH", {"object": "x" * 61}, 400, "at most 60 allowed", id="object-too-long"),
        pytest.param("FRESH", {"object": "<img src=x onerror=alert(1)>"}, 400,
                     "object '<img src=x onerror=alert(1)>' has '<', '=', '(', '1', ')': use letters, spaces, "
                     "hyphens and apostrophes only", id="html-object"),
        pytest.param("FRESH", {"action": "put", "object": "cup", "target": "<i>bowl</i>"}, 400,
                     "target '<i>bowl</i>' has '<', '>', '/'", id="html-target"),
        pytest.param("FRESH", {"object": "apple\nbanana"}, 400, "object 'apple\\nbanana' has '\\n'", id="newline"),
        pytest.param("FRESH", {"object": "one two three four five six"}, 400, "has 6 words; at most 5", id="6-words"),
        pytest.param("FRESH", {"base_revision": 10**30}, 400, "base_revision must be a revision number", id="huge"),
        pytest.param("FRESH", {"base_revision": "3"}, 400, "base_revision must be a revision number", id="text-base"),
        pytest.param("FRESH", {"decision_id": None}, 400, "decision_id is missing", id="no-decision-id"),
        pytest.param("FRESH", {"kind": "flag", "note": None}, 400, "a flag needs a note", id="flag-without-note"),
    ],
)
def test_api_refuses_bad_decisions_visibly_and_stores_nothing(api, review_workspace, unpredicted, clip, fields,
                                                               status, match):  # fmt: skip
    target = fresh(unpredicted)
    shown = view(api, target)
    before = len(journal(review_workspace))
    body = {**shown, "clip": target if clip == "FRESH" else clip}
    answer = decide(api, fields.pop("kind", "correct"), body, **fields)
    assert answer.status_code == status and match in answer.json()["error"]
    assert len(journal(review_workspace)) == before


def test_a_name_outside_the_vocabulary_needs_a_confirmation_and_is_recorded_as_new(api, review_workspace, unpredicted):
    clip = fresh(unpredicted)
    shown = view(api, clip)
    refused = decide(api, "correct", shown, action="pick", object="zorblat", target=None, preposition=None)
    assert refused.status_code == 409 and refused.json()["new_names"] == {"object": "zorblat"}
    assert "not in annotations/objects.yaml: confirm it as a new name" in refused.json()["error"]
    saved = decide(api, "correct", shown, action="pick", object="zorblat", target=None, preposition=None,
                   confirm_new=True)  # fmt: skip
    assert saved.status_code == 200 and saved.json()["saved"]["new_names"] == "zorblat"
    assert journal(review_workspace)[-1]["new_names"] == "zorblat"


def test_a_repeated_decision_id_is_answered_with_the_first_answer(api, review_workspace, unpredicted):
    clip = fresh(unpredicted)
    shown = view(api, clip)
    decision_id = str(uuid.uuid4())
    first = decide(api, "reject", shown, decision_id=decision_id).json()["saved"]
    again = decide(api, "reject", shown, decision_id=decision_id).json()["saved"]
    assert again["revision"] == first["revision"]
    assert [row["revision"] for row in journal(review_workspace) if row["clip_id"] == clip] == [first["revision"]]


def test_a_stale_save_is_shown_to_both_reviewers_and_waits_for_adjudication(api, review_workspace, unpredicted):
    clip = fresh(unpredicted)
    seen_by_ana = view(api, clip)
    ben = decide(api, "reject", view(api, clip), reviewer="ben").json()
    ana = decide(api, "accept", seen_by_ana, reviewer="ana").json()
    assert ana["saved"]["conflict"].startswith(f"conflict on {clip}: ben saved it (rejected, revision "
                                               f"{ben['saved']['revision']}) after you opened it")  # fmt: skip
    told = post(api, "/view", clip_id=None, step=0, reviewer="ben", seen_notice=ben["saved"]["revision"]).json()
    assert [n["clip"] for n in told["notices"]] == [clip]
    assert "ana saved" in told["notices"][0]["text"] and "over your rejected" in told["notices"][0]["text"]
    seen = post(api, "/view", clip_id=None, step=0, reviewer="ben", seen_notice=told["notices"][0]["revision"]).json()
    assert seen["notices"] == []  # told once
    adjudicate = post(api, "/queue", filters={"status": "conflict", "order": "id"}, page=1).json()["rows"]
    assert clip in [row["clip_id"] for row in adjudicate]
    history = view(api, clip)["history"]
    assert history[0]["conflict"] and history[0]["overrides"] == ben["saved"]["revision"]


def test_two_reviewers_do_not_start_on_the_same_clip(api):
    filters = {"split": "test", "order": "id"}
    first = post(api, "/view", clip_id=None, step=0, reviewer="eve", filters=filters).json()["view"]["clip"]
    other = post(api, "/view", clip_id=None, step=0, reviewer="fay", filters=filters).json()["view"]["clip"]
    assert first != other
    assert post(api, "/view", clip_id=None, step=0, reviewer="eve", filters=filters).json()["view"]["clip"] == first


def test_undo_records_the_undoer_and_keeps_the_restored_decisions_author(api, review_workspace, unpredicted):
    clip = fresh(unpredicted)
    by_dan = decide(api, "accept", view(api, clip), reviewer="dan").json()["saved"]
    decide(api, "reject", view(api, clip), reviewer="carl")
    undone = post(api, "/undo", reviewer="carl", decision_id=str(uuid.uuid4())).json()
    assert undone["view"]["clip"] == clip and undone["saved"]["text"].startswith("Undone revision")
    row = journal(review_workspace)[-1]
    assert (row["clip_id"], row["reviewer"], row["author"], row["status"]) == (clip, "carl", "dan", "accepted")
    refused = post(api, "/undo", reviewer="nobody-here", decision_id=str(uuid.uuid4()))
    assert refused.status_code == 400 and "no decision left to undo" in refused.json()["error"]
    assert by_dan["status"] == "accepted"


def test_skip_does_not_change_the_status(api, unpredicted):
    clip = fresh(unpredicted)
    decide(api, "accept", view(api, clip))
    skipped = decide(api, "skip", view(api, clip)).json()["saved"]
    assert skipped["status"] == "skipped"
    assert view(api, clip)["status"] == "accepted"


def test_excluded_clips_are_reviewed_only_on_purpose_and_then_exported(api, review_workspace):
    excluded = [c["clip_id"] for c in review_workspace.load_clips().to_pylist() if c["split"] == "excluded"]
    assert excluded
    default = {row["clip_id"] for p in (1, 2, 3, 4) for row in
               post(api, "/queue", filters={"order": "id"}, page=p).json()["rows"]}  # fmt: skip
    assert not default & set(excluded)
    on_purpose = post(api, "/view", clip_id=None, step=0, filters={"split": "excluded"}).json()["view"]
    assert on_purpose["clip"] in excluded and on_purpose["excluded_reason"]
    saved = decide(api, "correct", on_purpose, action="pick", object="cup", preposition=None, target=None,
                   filters={"split": "excluded"})  # fmt: skip
    assert saved.status_code == 200, saved.text
    exported = post(api, "/export", reviewer="ana", name="with-excluded").json()
    rows = {r["clip_id"]: r for split in ("train", "test", "test_novel", "self")
            for r in load_export(exported["path"], split).to_pylist()}  # fmt: skip
    assert rows[on_purpose["clip"]]["command"] == "pick cup" and rows[on_purpose["clip"]]["provenance"] == "reviewed"
    card = (Path(exported["path"]) / "README.md").read_text(encoding="utf-8")
    assert f"| **all** | {' | '.join(str(n) for n in exported['rows'].values())} | {len(rows)} |" in card


def test_export_never_replaces_an_existing_export_silently(api, review_workspace):
    first = post(api, "/export", reviewer="ana", name="ui-export")
    assert first.status_code == 200 and first.json()["text"].startswith("Exported")
    manifest = review_workspace.exports_dir / "ui-export" / "manifest.json"
    assert set(json.loads(manifest.read_text())["rows"]) == {"train", "test", "test_novel", "self"}
    before = manifest.stat().st_mtime_ns
    again = post(api, "/export", reviewer="ana", name="ui-export")
    assert again.status_code == 409 and again.json()["exists"] and "type another name" in again.json()["error"]
    assert manifest.stat().st_mtime_ns == before
    replaced = post(api, "/export", reviewer="ana", name="ui-export", replace=True)
    assert replaced.status_code == 200 and "replaced the old one" in replaced.json()["text"]


def test_only_media_is_served_and_uploads_are_closed(api, running_app, review_workspace):
    url, _ = running_app
    clip = review_workspace.predicted[0]
    video_url = view(api, clip)["video"]
    status, body = get(url, video_url)
    source = review_workspace.resolve_video(next(c for c in review_workspace.load_clips().to_pylist()
                                                 if c["clip_id"] == clip))  # fmt: skip
    linked = review_workspace.clip_media_dir(clip) / "video.webm"
    assert status == 200 and body == source.read_bytes()
    assert os.stat(linked).st_ino == os.stat(source).st_ino  # hard link
    root = review_workspace.root
    for path in [
        "/gradio_api/file=../../etc/passwd",
        "/gradio_api/file=/etc/passwd",
        "/gradio_api/file=%2Fetc%2Fpasswd",
        "/gradio_api/file=..%2f..%2f..%2fetc%2fpasswd",
        "/gradio_api/file/%2E%2E/%2E%2E/etc/passwd",
        f"/gradio_api/file={root}/clips.parquet",
        f"/gradio_api/file={root}/review.sqlite",
        f"/gradio_api/file={root}/media/../clips.parquet",
        f"/gradio_api/file={root}/media/..%2fclips.parquet",
        f"/gradio_api/file={root}/sources/ssv2/videos/{clip.partition(':')[2]}.webm",
        "/gradio_api/file=.gradio/cached_examples/x",
        "/static/../../../etc/passwd",
    ]:
        status, body = get(url, path)
        assert status == 403, path
        assert b"root:" not in body and b"SQLite" not in body
    assert get(url, "/v2c/static/../app.py")[0] == 404 and get(url, "/v2c/static/app.py")[0] == 404
    upload = b'--x\r\nContent-Disposition: form-data; name="files"; filename="a.txt"\r\n\r\nhello\r\n--x--\r\n'
    status, _ = get(url, "/gradio_api/upload", "POST", upload)
    assert status in (404, 405)


def test_auth_requires_a_login_and_names_the_reviewer(review_workspace, tmp_path, unpredicted):
    users = tmp_path / "users.json"
    users.write_text(json.dumps({"dana": "s3cret"}))
    port = free_port()
    demo, app = launch(review_workspace.root, port=port, auth_file=users, block=False)
    url = f"http://127.0.0.1:{port}"
    try:
        assert demo.server_name == "127.0.0.1"
        with httpx.Client(base_url=url, timeout=30) as client:
            refused = client.post("/v2c/api/view", json={"clip_id": None})
            assert refused.status_code == 401 and "log in" in refused.json()["error"]
            assert client.get("/gradio_api/info").status_code == 401
            form = client.get("/")  # a page load without a login: the login form, not the review page
            assert form.status_code == 200 and 'id="v2c-login"' in form.text and "v2c-root" not in form.text
            assert client.post("/login", data={"username": "dana", "password": "wrong"}).status_code == 400
            assert client.post("/login", data={"username": "dana", "password": "s3cret"}).status_code == 200
            assert client.get("/v2c/api/config").json()["reviewer"] == "dana"
            assert "v2c-login" not in client.get("/").text and "v2c-root" in client.get("/").text
            clip = fresh(unpredicted)
            shown = client.post("/v2c/api/view", json={"clip_id": clip}).json()["view"]
            saved = client.post("/v2c/api/decide", json={"kind": "reject", "clip_id": clip, "reviewer": "mallory",
                                                         "base_revision": shown["revision"],
                                                         "decision_id": str(uuid.uuid4())})  # fmt: skip
            assert saved.status_code == 200, saved.text
        with ReviewStore(review_workspace.review_db_path) as store:
            assert store.latest_decision(clip).reviewer == "dana"  # from the login, not the field
    finally:
        demo.close()
        app.close()


@pytest.mark.parametrize(
    ("content", "match"),
    [
        pytest.param("{not json", "unreadable users file", id="not-json"),
        pytest.param("[]", "expected a JSON object", id="not-an-object"),
        pytest.param('{"ana": ""}', "password a non-empty string", id="empty-password"),
    ],
)
def test_review_command_rejects_a_bad_users_file(review_workspace, tmp_path, content, match):
    users = tmp_path / "users.json"
    users.write_text(content)
    result = CliRunner().invoke(cli, ["review", str(review_workspace.root), "--auth", str(users)])
    assert result.exit_code != 0 and match in str(result.exception)
    assert str(users) in str(result.exception)


def test_review_command_help_lists_the_options():
    result = CliRunner().invoke(cli, ["review", "--help"])
    assert result.exit_code == 0 and "--host" in result.output and "127.0.0.1" in result.output
    assert "--reviewer" in result.output


def test_a_login_survives_a_server_restart_and_a_pending_decision_is_found_by_its_id(review_workspace, tmp_path,
                                                                                     unpredicted):  # fmt: skip
    users = tmp_path / "users.json"
    users.write_text(json.dumps({"eve": "pw-eve", "fay": "pw-fay"}))
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    clip = fresh(unpredicted)
    demo, app = launch(review_workspace.root, port=port, auth_file=users, block=False)
    with httpx.Client(base_url=url, timeout=30) as client:
        try:
            assert client.post("/login", data={"username": "eve", "password": "pw-eve"}).status_code == 200
            shown = client.post("/v2c/api/view", json={"clip_id": clip, "step": 0}).json()["view"]
            body = {"kind": "reject", "clip_id": clip, "base_revision": shown["revision"], "decision_id": "eve-1"}
            first = client.post("/v2c/api/decide", json=body).json()["saved"]
        finally:
            demo.close()
            app.close()
        assert (review_workspace.root / ".review-secret").stat().st_mode & 0o077 == 0  # the key: owner only
        demo, app = launch(review_workspace.root, port=port, auth_file=users, block=False)  # a new process's state
        try:  # the same cookie still logs eve in; the page asks whether its decision id was stored
            asked = client.post("/v2c/api/decision", json={"decision_id": "eve-1"})
            assert asked.status_code == 200 and asked.json()["saved"]["revision"] == first["revision"]
            again = client.post("/v2c/api/decide", json=body).json()["saved"]  # a resend: the first answer
            assert again["revision"] == first["revision"]
            assert client.post("/v2c/api/decision", json={"decision_id": "eve-404"}).json() == {"saved": None}
            with httpx.Client(base_url=url, timeout=30) as other:  # fay may not learn of eve's ids
                assert other.post("/login", data={"username": "fay", "password": "pw-fay"}).status_code == 200
                assert other.post("/v2c/api/decision", json={"decision_id": "eve-1"}).json() == {"saved": None}
            forged = httpx.post(f"{url}/v2c/api/config", cookies={k: v[:-3] + "abc" for k, v in client.cookies.items()})
            assert forged.status_code in (401, 405)
            assert httpx.get(f"{url}/v2c/api/config", cookies={k: v[:-3] + "abc" for k, v in
                                                                client.cookies.items()}).status_code == 401  # fmt: skip
        finally:
            demo.close()
            app.close()
    assert [r["decision_id"] for r in journal(review_workspace)].count("eve-1") == 1


def test_a_busy_port_says_to_pick_another_with_port(review_workspace, capsys):
    import socket

    from v2c_data.cli import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(SystemExit) as exited:
            main(["review", str(review_workspace.root), "--port", str(port)])
    said = capsys.readouterr()
    output = said.out + said.err
    assert exited.value.code == 1 and f"pick a free port with --port, e.g. --port {port + 1}" in output, output
    assert "GRADIO_SERVER_PORT" not in output and "Traceback" not in output and "share=True" not in output
