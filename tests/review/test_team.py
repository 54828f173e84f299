"""Team review in the review UI (issue 14): blind double review, the adjudicate queue, the adjudicator role,
the export taking the adjudicated decision, and the agreement summary. Over real HTTP against running apps
(one without a login, one with an ``--auth`` users file with roles) and in Debian's chromium."""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from click.testing import CliRunner

from v2c_data import schema
from v2c_data.cli import cli
from v2c_data.export import export_workspace, load_export
from v2c_data.review.agreement import leaked_fields
from v2c_data.review.app import launch, load_roles, load_users
from v2c_data.review.queue import QueueFilter, ReviewQueue, TeamState
from v2c_data.review.store import ReviewStore
from v2c_data.testing import free_port
from v2c_data.workspace import Workspace, WorkspaceError

FIRST = "Ana Primera"  # a name that appears nowhere else in a view
SECRET_OBJECT = "kazoo"  # a confirmed new name: only the first decision has it
CHROMIUM = Path("/usr/bin/chromium")
_taken = itertools.count()



@pytest.fixture(scope="module")
def team_ws(review_workspace) -> Workspace:
    """This module's own copy of the sample workspace, with a prediction run (conftest's ``review_workspace``)."""
    return review_workspace


@pytest.fixture(scope="module")
def clips(team_ws) -> list[str]:
    """Labelled, reviewable clips without a prediction (tests take their own with ``fresh``)."""
    return [c["clip_id"] for c in team_ws.load_clips().to_pylist() if c["command"] and c["clip_id"] not in
            team_ws.predicted and c["split"] in ("train", "test", "test_novel")]  # fmt: skip


def fresh(clips) -> str:
    return clips[next(_taken)]


@pytest.fixture(scope="module")
def open_app(team_ws):
    """No login, every clip sampled for double review (share 1), no adjudicator: yields an API client."""
    port = free_port()
    demo, app = launch(team_ws.root, port=port, block=False, double_review=1.0)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}/v2c/api", timeout=30) as client:
            client.app_url = f"http://127.0.0.1:{port}/"
            yield client
    finally:
        demo.close()
        app.close()


@pytest.fixture(scope="module")
def users_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("users") / "users.json"
    path.write_text(json.dumps({
        "ana": "pw-ana",  # the old form
        "ben": "sha256:" + hashlib.sha256(b"pw-ben").hexdigest(),
        "cara": {"password": "pw-cara", "roles": ["adjudicator"]},
    }))  # fmt: skip
    return path


@pytest.fixture(scope="module")
def auth_url(team_ws, users_file):
    port = free_port()
    demo, app = launch(team_ws.root, port=port, auth_file=users_file, block=False, double_review=1.0)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        demo.close()
        app.close()


@contextlib.contextmanager
def login(url: str, name: str, password: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=url, timeout=30) as client:
        assert client.post("/login", data={"username": name, "password": password}).status_code == 200
        yield client


def view(client, clip, reviewer=None, prefix="", **filters) -> dict:
    answer = client.post(f"{prefix}/view", json={"clip_id": clip, "step": 0, "reviewer": reviewer, "filters": filters})
    assert answer.status_code == 200, answer.text
    return answer.json()["view"]


def decide(client, kind, shown, reviewer=None, prefix="", **fields) -> httpx.Response:
    body = {"kind": kind, "clip_id": shown["clip"], "base_revision": shown["revision"], "reviewer": reviewer,
            "decision_id": str(uuid.uuid4()),
            **{k: shown["fields"].get(k) for k in ("action", "object", "preposition", "target")}}  # fmt: skip
    return client.post(f"{prefix}/decide", json={**body, **fields})


def queue_ids(client, reviewer, status, prefix="") -> list[str]:
    answer = client.post(f"{prefix}/queue", json={"reviewer": reviewer, "filters": {"status": status, "order": "id"},
                                                  "page": 1})  # fmt: skip
    assert answer.status_code == 200, answer.text
    rows = answer.json()["rows"]
    assert answer.json()["pages"] == 1, "the test queue fits one page"
    return [r["clip_id"] for r in rows]


def exported(result, clip: str) -> list[dict]:
    """``clip``'s rows in every split of the export ``result``."""
    return [r for split in schema.EXPORT_SPLITS for r in load_export(result.path, split).to_pylist()
            if r["clip_id"] == clip]  # fmt: skip


def rows_of(ws, clip) -> list[dict]:
    with ReviewStore(ws.review_db_path) as store:
        return [d.to_dict() for d in store.history(clip)]


def first_decision(client, clip, reviewer=FIRST, note="hidden note 42") -> dict:
    """``reviewer`` corrects ``clip``'s object to :data:`SECRET_OBJECT` with a note; return the stored row."""
    shown = view(client, clip, reviewer)
    answer = decide(client, "correct", shown, reviewer, object=SECRET_OBJECT, confirm_new=True, note=note)
    assert answer.status_code == 200, answer.text
    return answer.json()["saved"]


def test_second_review_is_blind_queued_to_others_and_not_a_conflict(open_app, team_ws, clips):
    clip = fresh(clips)
    first_decision(open_app, clip)
    first = rows_of(team_ws, clip)[-1]
    assert first["object"] == SECRET_OBJECT and first["reviewer"] == FIRST
    assert clip in queue_ids(open_app, "ben", "second_review")
    assert clip not in queue_ids(open_app, FIRST, "second_review")  # never the one who decided first
    row = next(r for r in open_app.post("/queue", json={"reviewer": "ben", "filters": {"status": "second_review"},
                                                        "page": 1}).json()["rows"] if r["clip_id"] == clip)
    assert row["status"] == "second_review" and row["reviewer"] is None  # the list does not tell either

    answer = open_app.post("/view", json={"clip_id": clip, "step": 0, "reviewer": "ben",
                                          "filters": {"status": "second_review"}})  # fmt: skip
    shown = answer.json()["view"]
    label = shown["label"]["command"]
    assert shown["blind"] is True and shown["history"] == [] and shown["revision"] is None
    assert leaked_fields(shown, first, shown={label}) == []
    text = json.dumps(shown)
    for secret in (SECRET_OBJECT, FIRST, "hidden note 42", first["command"], first["created_at"]):
        assert secret not in text, secret
    assert shown["fields"]["source"] == "label" and shown["fields"]["command"] == label
    assert view(open_app, clip, FIRST)["history"][0]["object"] == SECRET_OBJECT  # the first reviewer sees theirs

    saved = decide(open_app, "accept", shown, "ben", filters={"status": "second_review"})
    assert saved.status_code == 200, saved.text
    assert saved.json()["saved"]["conflict"] is None
    second = rows_of(team_ws, clip)[-1]
    assert (second["reviewer"], second["conflict"], second["base_revision"]) == ("ben", False, first["revision"])
    assert clip not in queue_ids(open_app, "ben", "second_review")  # judged twice: out of every second-review queue
    assert clip not in queue_ids(open_app, "dan", "second_review")


def test_adjudicate_queue_lists_a_conflict_and_a_disagreement(open_app, team_ws, clips):
    disagreement, conflict, agreed = fresh(clips), fresh(clips), fresh(clips)
    for clip, second in ((disagreement, "reject"), (agreed, "accept")):
        shown = view(open_app, clip, "ana")
        assert decide(open_app, "accept", shown, "ana").status_code == 200
        assert decide(open_app, second, view(open_app, clip, "ben"), "ben").status_code == 200
    stale = view(open_app, conflict, "ana")
    assert decide(open_app, "accept", view(open_app, conflict, "ben"), "ben").status_code == 200
    assert decide(open_app, "reject", stale, "ana").json()["saved"]["conflict"]  # saved from a stale view
    listed = queue_ids(open_app, "cara", "adjudicate")
    assert disagreement in listed and conflict in listed and agreed not in listed


def test_only_an_adjudicator_records_the_final_decision_and_the_export_takes_it(open_app, auth_url, team_ws, clips):
    clip = fresh(clips)
    assert decide(open_app, "accept", view(open_app, clip, "ana"), "ana").status_code == 200
    assert decide(open_app, "reject", view(open_app, clip, "ben"), "ben").status_code == 200
    refused = decide(open_app, "adjudicate", view(open_app, clip, "ben"), "ben")
    assert refused.status_code == 403
    assert "not an adjudicator" in refused.json()["error"] and "--adjudicator" in refused.json()["error"]
    assert view(open_app, clip, "ben")["adjudicate"] is None  # no side-by-side view for non-adjudicators

    with login(auth_url, "ana", "pw-ana") as ana:  # the old "name": "password" form still logs in
        assert ana.get("/v2c/api/config").json()["adjudicator"] is False
        shown = view(ana, clip, prefix="/v2c/api")
        refused = decide(ana, "adjudicate", shown, prefix="/v2c/api")
        assert refused.status_code == 403 and '"roles"' in refused.json()["error"]
    with login(auth_url, "cara", "pw-cara") as cara:
        assert cara.get("/v2c/api/config").json()["adjudicator"] is True
        assert clip in queue_ids(cara, None, "adjudicate", prefix="/v2c/api")
        shown = view(cara, clip, prefix="/v2c/api", status="adjudicate")
        side_by_side = shown["adjudicate"]
        assert side_by_side["reasons"] == ["disagreement"]
        assert [(j["reviewer"], j["status"]) for j in side_by_side["judgements"]] == [("ana", "accepted"),
                                                                                      ("ben", "rejected")]
        final = decide(cara, "adjudicate", shown, prefix="/v2c/api", object="bottle")
        assert final.status_code == 200, final.text
        assert clip not in queue_ids(cara, None, "adjudicate", prefix="/v2c/api")
    adjudicated = rows_of(team_ws, clip)[-1]
    assert (adjudicated["status"], adjudicated["reviewer"], adjudicated["object"]) == ("adjudicated", "cara", "bottle")
    # a later row does not undo an adjudication: the export keeps the adjudicator's decision
    assert decide(open_app, "reject", view(open_app, clip, "ben"), "ben").status_code == 200
    after = view(open_app, clip, "dan")  # the fields start from what the export takes
    assert (after["fields"]["object"], after["fields"]["source"]) == ("bottle", f"decision {adjudicated['revision']}")
    result = export_workspace(team_ws, "adjudicated", force=True)
    rows = exported(result, clip)
    assert len(rows) == 1
    assert (rows[0]["provenance"], rows[0]["reviewer"], rows[0]["object"], rows[0]["revision"]) == (
        "reviewed", "cara", "bottle", adjudicated["revision"])
    assert rows[0]["reviewed_at"] == adjudicated["created_at"]


def test_an_adjudication_changes_the_export_and_wins_over_later_rows(sample_workspace):
    clip = next(c["clip_id"] for c in sample_workspace.load_clips().to_pylist() if c["command"]
                and c["split"] == "train")  # fmt: skip
    with ReviewStore.open(sample_workspace) as store:
        store.record(clip, "ana", "accepted", action="pick", object="bottle")
        store.record(clip, "ben", "corrected", action="pick", object="ball", base_revision=1)
        before = export_workspace(sample_workspace, "before")
        store.record(clip, "cara", "adjudicated", action="pick", object="apple", base_revision=2)
        store.record(clip, "ben", "corrected", action="pick", object="ball", base_revision=3)
        after = export_workspace(sample_workspace, "after")
    pick = {name: exported(result, clip)[0] for name, result in (("before", before), ("after", after))}
    assert (pick["before"]["command"], pick["before"]["reviewer"]) == ("pick ball", "ben")
    assert (pick["after"]["command"], pick["after"]["reviewer"], pick["after"]["provenance"]) == (
        "pick apple", "cara", "reviewed")


def test_agreement_summary_for_the_progress_panel(open_app):
    summary = open_app.get("/agreement").json()
    assert summary["double_reviewed"] >= 1 and summary["double_review_share"] == 1.0
    assert set(summary) >= {"kappa", "kappa_low", "kappa_high", "exact_match", "adjudicate", "revision"}
    assert open_app.get("/agreement").json() == summary  # cached per journal revision


@pytest.mark.parametrize(("users", "match"), [
    ({"ana": {"password": "pw", "roles": ["boss"]}}, "roles must be a list of adjudicator"),
    ({"ana": {"password": "pw", "role": ["adjudicator"]}}, "unknown key 'role'"),
    ({"ana": {"roles": ["adjudicator"]}}, "password a non-empty string"),
])  # fmt: skip
def test_a_bad_roles_entry_is_refused_naming_the_user(tmp_path, users, match):
    path = tmp_path / "users.json"
    path.write_text(json.dumps(users))
    with pytest.raises(WorkspaceError, match=match) as err:
        load_users(path)
    assert str(path) in str(err.value) and "'ana'" in str(err.value)


def test_roles_and_old_passwords_read_from_one_file(users_file):
    assert load_users(users_file)["ana"] == "pw-ana" and load_users(users_file)["cara"] == "pw-cara"
    assert load_roles(users_file) == {"ana": frozenset(), "ben": frozenset(), "cara": frozenset({"adjudicator"})}


def test_review_command_options_for_team_review(team_ws, users_file, tmp_path):
    result = CliRunner().invoke(cli, ["review", "--help"])
    assert "--double-review" in result.output and "--adjudicator" in result.output
    bad = CliRunner().invoke(cli, ["review", str(team_ws.root), "--double-review", "2"])
    assert bad.exit_code == 2 and "--double-review" in bad.output
    both = CliRunner().invoke(cli, ["review", str(team_ws.root), "--auth", str(users_file), "--adjudicator"])
    assert both.exit_code == 2 and "roles" in both.output
    root = tmp_path / "ws"
    shutil.copytree(team_ws.root, root)
    ws = Workspace.open(root)
    ws.update_meta(review={"double_review": "lots"})
    with pytest.raises(WorkspaceError, match="review.double_review 'lots': expected a share from 0 to 1"):
        launch(root, port=free_port(), block=False)


@pytest.mark.browser
@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)")
def test_the_blind_page_shows_nothing_of_the_first_decision(open_app, team_ws, clips):
    from playwright.sync_api import sync_playwright

    clip = fresh(clips)
    first_decision(open_app, clip, reviewer="Olga Blindtest", note="olga says check the lid")
    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=args)
        try:
            page = browser.new_context(viewport={"width": 1280, "height": 720}).new_page()
            answers = []  # every JSON answer the page gets (issue 18 item 9: none may identify the first judgement)
            page.on("response", lambda r: answers.append(r) if "/v2c/api/" in r.url else None)
            page.goto(f"{open_app.app_url}?clip={clip}")
            page.wait_for_selector("#v2c-root[data-ready]", timeout=30_000)
            assert page.evaluate("document.activeElement.id") == "v2c-reviewer"
            page.keyboard.type("ben")
            page.keyboard.press("Enter")
            page.wait_for_function("() => window.v2c.state.view && !window.v2c.state.busy", timeout=15_000)
            page.wait_for_selector("#v2c-queue tbody tr")
            page.wait_for_function("() => document.getElementById('v2c-agreement').innerText.includes('Team:')")
            assert page.locator("#v2c-clip").inner_text() == clip
            body = page.locator("body").inner_text()
            for secret in (SECRET_OBJECT, "Olga", "check the lid"):
                assert secret not in body, secret
            assert "Second review (blind)" in page.locator("#v2c-team").inner_text()
            assert page.locator("#v2c-clip-status").inner_text() == "second review (blind)"
            assert "double-reviewed" in page.locator("#v2c-agreement").inner_text()
            page.keyboard.press("a")  # adjudicate: refused for a reviewer without the role, visibly
            page.wait_for_function("() => document.getElementById('v2c-status').innerText.includes('Refused')")
            assert "not an adjudicator" in page.locator("#v2c-status").inner_text()
            page.keyboard.press("Enter")  # the blind second judgement, from the keyboard
            page.wait_for_function("c => !window.v2c.state.busy && window.v2c.state.view.clip !== c", arg=clip,
                                   timeout=15_000)
            page.wait_for_timeout(300)
            bodies = [r.text() for r in answers]
            progress = [json.loads(b)["progress"] for b in bodies if '"progress"' in b]
            assert progress and all(set(p) <= {"total", "reviewed", "you"} for p in progress), progress
            assert not [b for b in bodies if "Olga" in b or "check the lid" in b or "by_reviewer" in b]
            assert len({(p["total"], p["reviewed"]) for p in progress}) == 1  # the second save moves no count
        finally:
            browser.close()
    second = rows_of(team_ws, clip)[-1]
    assert (second["reviewer"], second["status"], second["conflict"]) == ("ben", "accepted", False)


def test_team_state_kept_up_to_date_per_save_equals_reading_the_whole_journal(sample_workspace):
    clips = [c["clip_id"] for c in sample_workspace.load_clips().to_pylist() if c["command"]][:4]
    a, b, c, d = clips
    steps = [
        lambda s: s.record(a, "ana", "accepted", action="pick", object="bottle"),
        lambda s: s.record(a, "ben", "rejected", base_revision=1),  # a disagreement
        lambda s: s.record(b, "ana", "accepted", action="pick", object="ball"),
        lambda s: s.record(b, "ben", "accepted", action="pick", object="apple"),  # stale view: a conflict
        lambda s: s.record(c, "ana", "flagged", note="lid?"),
        lambda s: s.undo_last("ana", clip_id=c),  # c unjudged again: out of the second-review queues
        lambda s: s.record(a, "cara", "adjudicated", action="pick", object="bottle", base_revision=2),
        lambda s: s.record(d, "ben", "accepted", action="pick", object="ball"),
        lambda s: s.undo_last("cara", clip_id=a),  # a waits for adjudication again
    ]
    with ReviewStore.open(sample_workspace) as store:
        queue = ReviewQueue(sample_workspace, store, double_review=1.0)
        for i, step in enumerate(steps):
            step(store)
            kept = queue.team()
            full = TeamState.of(store, store.head_revision(), queue._sampled, queue.clip_ids, queue._row_of)
            assert kept.head == full.head, i
            assert list(kept.first) == list(full.first) and list(kept.to_adjudicate) == list(full.to_adjudicate), i
            assert kept.adjudicate == full.adjudicate, i
            assert kept.judges == full.judges, i
        assert queue.team().judges[queue._row_of[a]] == ("ana", "ben")  # ben judged it after ana: blind
        assert queue.hidden_from(a, "ben") and not queue.hidden_from(a, "ana") and not queue.hidden_from(a, "dan")
        assert queue.ids(QueueFilter(status="adjudicate", order="id")) == sorted([a, b])
        assert queue.ids(QueueFilter(status="second_review", reviewer="ana", order="id")) == [d]
        assert queue.ids(QueueFilter(status="second_review", reviewer="ben", order="id")) == []
