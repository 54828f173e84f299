"""Check a demo workspace the way a newcomer uses it: `make demo-check` runs this after the demo's steps.

``python tests/demo_check.py WS [--port P]`` checks that no clip of the default run failed with
``no_video``, starts ``v2c review WS`` (the same command `make demo` ends with) on a free port, fetches the
page and the first clip's video over HTTP (both must answer 200, the video with WebM or MP4 bytes: the sample's
clips are WebM, opencv-doc's real clips beside them are remuxed H.264 MP4), and stops
the server. Exit 0 when all is well, else 1 with one line saying what failed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from v2c_data.testing import free_port

WEBM_MAGIC = b"\x1a\x45\xdf\xa3"
MP4_BOX = b"ftyp"  # an MP4 file opens with its ftyp box: 4 bytes of size, then these


def is_video(data: bytes) -> bool:
    """Whether ``data`` opens like a WebM or an MP4 file."""
    return data.startswith(WEBM_MAGIC) or data[4:8] == MP4_BOX


class DemoCheckError(Exception):
    """What a newcomer would see go wrong."""



def http_get(url: str, timeout: float = 30) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()


def check_predictions(workspace: Path, run: str = "default") -> int:
    """The number of clips predicted; raise if any has ``no_video`` or the run is missing."""
    from v2c_data.pipeline.runs import load_predictions, run_info

    info = run_info(workspace, run)
    if info is None or info.in_progress:
        raise DemoCheckError(f"{workspace}: run {run!r} is {'missing' if info is None else 'not finished'}")
    table = load_predictions(workspace, run)
    no_video = [row["clip_id"] for row in table.select(["clip_id", "reason"]).to_pylist()
                if row["reason"] == "no_video"]  # fmt: skip
    if no_video:
        raise DemoCheckError(f"{workspace}: {len(no_video)} of {table.num_rows} clips failed with no_video "
                             f"(first: {no_video[0]})")  # fmt: skip
    return table.num_rows


def start_review(workspace: Path, port: int, v2c: list[str]) -> subprocess.Popen:
    """``v2c review WS --port PORT`` in its own process group."""
    return subprocess.Popen([*v2c, "review", str(workspace), "--port", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)  # fmt: skip


def stop(server: subprocess.Popen) -> None:
    if server.poll() is None:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()


def check_review(url: str, server: subprocess.Popen, timeout_s: float = 180) -> dict:
    """Wait for the page, open the first clip through the app's API and fetch its video; return what was seen."""
    deadline = time.monotonic() + timeout_s
    status = None
    while time.monotonic() < deadline:
        if server.poll() is not None:
            detail = server.stderr.read().decode()[-500:]
            raise DemoCheckError(f"`v2c review` exited with {server.returncode}: {detail}")
        try:
            status, page = http_get(url + "/", timeout=5)
            # the page's JSON API is mounted right after Gradio starts serving: wait for it too
            if status == 200 and http_get(url + "/v2c/api/config", timeout=5)[0] == 200:
                break
        except OSError:
            pass
        time.sleep(0.5)
    if status != 200:
        raise DemoCheckError(f"{url}/: no page after {timeout_s:.0f} s (last status {status})")
    request = urllib.request.Request(url + "/v2c/api/view", data=json.dumps({"clip_id": None, "step": 0}).encode(),
                                     headers={"Content-Type": "application/json"})  # fmt: skip
    with urllib.request.urlopen(request, timeout=60) as response:
        view = json.loads(response.read())["view"]
    if not view.get("clip"):
        raise DemoCheckError(f"{url}: the review queue shows no clip ({view.get('message')})")
    if not view.get("video"):
        raise DemoCheckError(f"first clip {view['clip']}: no playable video on its page")
    video_url = url + view["video"]
    status, data = http_get(video_url)
    if status != 200 or not is_video(data):
        raise DemoCheckError(f"first clip {view['clip']}: GET {video_url} answered {status} ({len(data)} bytes)")
    return {"clip_id": view["clip"], "page_bytes": len(page), "video_url": video_url, "video_bytes": len(data)}


def demo_check(workspace: Path, port: int | None = None, v2c: list[str] | None = None) -> dict:
    """Every check above; the server is stopped whatever happens."""
    workspace = Path(workspace)
    predicted = check_predictions(workspace)
    port = port or free_port()
    server = start_review(workspace, port, v2c or [sys.executable, "-m", "v2c_data.cli"])
    try:
        return {"predicted": predicted, **check_review(f"http://127.0.0.1:{port}", server)}
    finally:
        stop(server)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workspace", type=Path)
    parser.add_argument("--port", type=int)
    args = parser.parse_args()
    try:
        seen = demo_check(args.workspace, args.port)
    except DemoCheckError as err:
        print(f"demo check failed: {err}", file=sys.stderr)
        sys.exit(1)
    print(f"demo check passed: {seen['predicted']} clips predicted, none without a video; page 200; first clip "
          f"{seen['clip_id']}'s video 200 ({seen['video_bytes']:,} bytes)")


if __name__ == "__main__":
    main()
