"""The review UI through its event API (gradio_client against a running app) and raw HTTP."""

from __future__ import annotations

import http.client
import json
import os
import re
import socket
from pathlib import Path
from urllib.parse import urlparse

import pytest
from click.testing import CliRunner
from gradio_client import Client

from v2c_data.cli import cli
from v2c_data.review.app import launch
from v2c_data.review.store import ReviewStore


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def video_source(ws, clip_id: str) -> Path:
    return ws.resolve_video(next(c for c in ws.load_clips().to_pylist() if c["clip_id"] == clip_id))


ANY = ["any", "any", "any", "any", False, "uncertainty"]
# view outputs: clip, base_revision, media, info, action, object, preposition, target, command, note, status, where
CLIP, BASE, MEDIA, INFO, ACTION, OBJECT, PREP, TARGET, COMMAND = range(9)


@pytest.fixture(scope="module")
def client(running_app) -> Client:
    return Client(running_app[0], verbose=False)


def fields_of(view, reviewer="ana", note=""):
    return (view[CLIP], view[BASE], view[ACTION], view[OBJECT], view[PREP], view[TARGET], note, reviewer)


def history_len(ws, clip_id) -> int:
    with ReviewStore(ws.review_db_path) as store:
        return len(store.history(clip_id))


def get(url: str, path: str) -> tuple[int, bytes]:
    """GET ``path`` exactly as written (no client-side ``..`` folding)."""
    parsed = urlparse(url)
    conn = http.client.HTTPConnection(parsed.hostname, parsed.port, timeout=10)
    conn.request("GET", path)
    response = conn.getresponse()
    return response.status, response.read()


def test_queue_orders_by_uncertainty_and_prefills_the_prediction(client, review_workspace):
    view = client.predict(*ANY, api_name="/first")
    assert view[CLIP] == review_workspace.predicted[-1]  # lowest top-1 score
    assert view[ACTION] == "touch" and view[COMMAND].startswith("touch ")
    assert "<table>" in view[INFO] and "0.400" in view[INFO]  # top-5 with scores
    assert 'class="v2c-box object"' in view[MEDIA] and "crop_object.jpg" in view[MEDIA]
    following = client.predict(view[CLIP], *ANY, api_name="/next")
    assert following[CLIP] == review_workspace.predicted[-2]
    assert client.predict(following[CLIP], *ANY, api_name="/previous")[CLIP] == view[CLIP]
    by_id = client.predict(1, *ANY[:5], "id", api_name="/queue")
    ids = [row[0] for row in by_id[0]["data"]]
    assert ids == sorted(ids) and len(ids) == 15 and "77 clips" in by_id[1]


def test_filters_split_primitive_and_disagreement(client, review_workspace):
    table, info = client.predict(1, "test", "any", "any", "any", False, "id", api_name="/queue")
    assert {row[1] for row in table["data"]} == {"test"}
    disagree = client.predict(1, "any", "any", "any", "any", True, "id", api_name="/queue")[0]["data"]
    assert [row[0] for row in disagree] == [review_workspace.predicted[-1]]
    first_put = client.predict("any", "put", "any", "any", False, "id", api_name="/first")
    assert first_put[ACTION] == "put"


def test_accept_saves_then_shows_saved_history_and_progress(client, running_app, review_workspace):
    clip = review_workspace.predicted[0]
    view = client.predict(clip, *ANY, api_name="/open")
    message, revision = client.predict(*fields_of(view, reviewer="ben"), api_name="/accept")
    assert message.startswith('<span class="v2c-status-ok" id="v2c-saved"') and f"revision {revision}" in message
    with ReviewStore(review_workspace.review_db_path) as store:
        assert store.latest_decision(clip).revision == revision  # committed before "Saved" came back
    again = client.predict(clip, *ANY, api_name="/open")
    assert again[BASE] == revision and "ben" in again[INFO] and "accepted" in again[INFO]
    accepted = client.predict(1, "any", "any", "any", "accepted", False, "id", api_name="/queue")[0]["data"]
    assert clip in [row[0] for row in accepted]
    assert "ben" in running_app[1].progress("ben")


def test_correction_normalises_free_text_and_composes_by_the_grammar(client, review_workspace):
    clip = review_workspace.predicted[1]
    view = client.predict(clip, *ANY, api_name="/open")
    assert (
        client.predict(clip, "pour", "Water Bottle", "into", "a glass", api_name="/compose") == "pour bottle into glass"
    )
    assert client.predict(clip, "pick", "", None, "", api_name="/compose").startswith("— (")
    message, _ = client.predict(clip, view[BASE], "pour", "Water Bottle", "into", "the cups", "", "ana",
                                api_name="/correct")  # fmt: skip
    assert "corrected pour bottle into cup" in message


@pytest.mark.parametrize(
    ("clip", "action", "match"),
    [
        pytest.param("ssv2:999999", "pick", "not in this workspace", id="unknown-clip"),
        pytest.param("../../etc/passwd", "pick", "not in this workspace", id="path-as-clip"),
        pytest.param(None, "pick", "not in this workspace", id="no-clip"),
        pytest.param("PREDICTED", "fly", "not in the list of choices", id="action-outside-the-ten"),
        pytest.param("PREDICTED", "undone", "not in the list of choices", id="status-as-action"),
    ],
)
def test_event_api_refuses_bad_decisions_and_stores_nothing(client, review_workspace, clip, action, match):
    clip = review_workspace.predicted[2] if clip == "PREDICTED" else clip
    before = history_len(review_workspace, review_workspace.predicted[2])
    with pytest.raises(Exception, match=match):
        client.predict(clip, None, action, "cup", None, "", "", "ana", api_name="/accept")
    assert history_len(review_workspace, review_workspace.predicted[2]) == before


def test_server_checks_the_action_even_past_the_component(running_app, review_workspace):
    import gradio as gr

    app = running_app[1]
    with pytest.raises(gr.Error, match="not one of the ten"):
        app.decide("accepted", review_workspace.predicted[2], None, "fly", "kite", None, "", "", "ana", None)
    with pytest.raises(gr.Error, match="not in this workspace"):
        app.decide("rejected", "self:../../x", None, None, "", None, "", "", "ana", None)


def test_reviewer_text_is_escaped_where_shown(client, review_workspace):
    clip = review_workspace.predicted[3]
    view = client.predict(clip, *ANY, api_name="/open")
    evil = "<img src=x onerror=alert(1)>"
    client.predict(*fields_of(view, reviewer="<script>x</script>", note=evil), api_name="/flag")
    info = client.predict(clip, *ANY, api_name="/open")[INFO]
    assert "<script>x" not in info and "&lt;script&gt;x&lt;/script&gt;" in info
    assert "<img src=x" not in info and "&lt;img src=x onerror=alert(1)&gt;" in info
    table = client.predict(1, "any", "any", "any", "flagged", False, "id", api_name="/queue")[0]["data"]
    assert [row[5] for row in table if row[0] == clip] == ["<script>x</script>"]  # a Dataframe shows text, not HTML


def test_stale_save_is_kept_and_shown_as_a_conflict(client, running_app, review_workspace):
    clip = review_workspace.predicted[4]
    seen_by_ana = client.predict(clip, *ANY, api_name="/open")
    other = Client(running_app[0], verbose=False)
    other.predict(*fields_of(other.predict(clip, *ANY, api_name="/open"), reviewer="ben"), api_name="/reject")
    message, _ = client.predict(*fields_of(seen_by_ana, reviewer="ana"), api_name="/accept")
    assert "conflict" in message
    info = client.predict(clip, *ANY, api_name="/open")[INFO]
    assert "conflict: saved from a stale view" in info and "rejected" in info


def test_undo_reopens_the_clip_as_it_was(client, review_workspace):
    clip = review_workspace.predicted[5] if len(review_workspace.predicted) > 5 else review_workspace.predicted[0]
    view = client.predict(clip, *ANY, api_name="/open")
    client.predict(*fields_of(view, reviewer="carl"), api_name="/reject")
    undone = client.predict("carl", *ANY, api_name="/undo")
    assert undone[CLIP] == clip and "Undone" in undone[10]
    with ReviewStore(review_workspace.review_db_path) as store:
        assert store.latest_decision(clip).status in ("undone", "accepted", "corrected", "flagged", "rejected")
        assert store.history(clip)[-1].undoes is not None


def test_skip_does_not_change_the_status(client, review_workspace):
    clip = review_workspace.predicted[0]
    status_before = client.predict(clip, *ANY, api_name="/open")
    message, _ = client.predict(*fields_of(status_before, reviewer="ana"), api_name="/skip")
    assert "skipped" in message
    accepted = client.predict(1, "any", "any", "any", "accepted", False, "id", api_name="/queue")[0]["data"]
    assert clip in [row[0] for row in accepted]


def test_only_media_is_served(client, running_app, review_workspace):
    url, _ = running_app
    clip = review_workspace.predicted[0]
    media = client.predict(clip, *ANY, api_name="/open")[MEDIA]
    video_url = re.search(r'<video id="v2c-video" src="([^"]+)"', media).group(1)
    status, body = get(url, video_url)
    linked = review_workspace.clip_media_dir(clip) / "video.webm"
    assert status == 200 and body == video_source(review_workspace, clip).read_bytes()
    assert os.stat(linked).st_ino == os.stat(video_source(review_workspace, clip)).st_ino  # hard link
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
    status, body = get(url, "/file=/etc/passwd")  # Gradio 6 has no such route: nothing is served
    assert status in (403, 404) and b"root:" not in body


def test_export_endpoint_writes_the_ground_truth(client, review_workspace):
    message = client.predict("ui-export", api_name="/export")
    assert "Exported" in message
    manifest = json.loads((review_workspace.exports_dir / "ui-export" / "manifest.json").read_text())
    assert set(manifest["rows"]) == {"train", "test", "test_novel", "self"}


def test_auth_requires_a_login_and_names_the_reviewer(review_workspace, tmp_path):
    users = tmp_path / "users.json"
    users.write_text(json.dumps({"dana": "s3cret"}))
    port = free_port()
    demo, app = launch(review_workspace.root, port=port, auth_file=users, block=False)
    url = f"http://127.0.0.1:{port}/"
    try:
        assert demo.server_name == "127.0.0.1"
        with pytest.raises(Exception):  # noqa: B017 - the client raises different types per version
            Client(url, verbose=False)
        assert get(url, "/gradio_api/info")[0] == 401
        with pytest.raises(Exception):  # noqa: B017
            Client(url, auth=("dana", "wrong"), verbose=False)
        logged_in = Client(url, auth=("dana", "s3cret"), verbose=False)
        clip = review_workspace.predicted[2]
        view = logged_in.predict(clip, *ANY, api_name="/open")
        message, revision = logged_in.predict(*fields_of(view, reviewer="mallory"), api_name="/reject")
        assert "Saved" in message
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
