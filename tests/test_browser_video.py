"""The playable copies play in a real browser: Debian's chromium (headless, no HEVC decoder) plays the
remuxed H.264 phone video (upright, from its display matrix) and the H.264 transcoded from an HEVC file,
served over HTTP (with byte ranges, as the review app serves media) in a ``<video>`` element."""

from __future__ import annotations

import functools
import http.server
import re
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

from v2c_data.ingest import ingest_recorded
from v2c_data.video import encode_video
from v2c_data.workspace import Workspace

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian chromium not installed (apt-get install chromium)"),
]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--autoplay-policy=no-user-gesture-required"]  # fmt: skip


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with ``Range: bytes=a-b`` support (what browsers ask media servers for)."""

    def log_message(self, *args) -> None:
        pass

    def send_head(self):
        match = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", ""))
        path = Path(self.translate_path(self.path))
        if match is None or not path.is_file():
            return super().send_head()
        size = path.stat().st_size
        start = int(match.group(1) or 0)
        end = min(int(match.group(2)) if match.group(2) else size - 1, size - 1)
        handle = open(path, "rb")  # noqa: SIM115 - closed by copyfile's caller
        handle.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(str(path)))
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self.range_left = end - start + 1
        return handle

    def copyfile(self, source, outputfile) -> None:
        left = getattr(self, "range_left", None)
        if left is None:
            return super().copyfile(source, outputfile)
        while left > 0 and (chunk := source.read(min(left, 1 << 16))):
            outputfile.write(chunk)
            left -= len(chunk)


@pytest.fixture(scope="module")
def served_media(tmp_path_factory):
    """Ingest a portrait H.264 phone video (remuxed) and an HEVC one (transcoded); serve WS/media."""
    src = tmp_path_factory.mktemp("recordings")
    frames = np.full((36, 180, 320, 3), 50, np.uint8)
    for i, frame in enumerate(frames):
        frame[:, :40] = 255
        frame[60:120, 80 + 4 * i : 140 + 4 * i] = (20, 120, 220)
    encode_video(src / "IMG_0001.MP4", frames, 30, "libx264", rotation=90, audio=True)
    encode_video(src / "IMG_0002.MOV", frames, 30, "libx265")
    ws_root = tmp_path_factory.mktemp("ws") / "ws"
    report = ingest_recorded(src, ws_root, progress=False)
    assert report["playable_copies"] == {"keep": 0, "remux": 1, "transcode": 1}
    ws = Workspace.open(ws_root)
    rows = {Path(r["video_path"]).name: r for r in ws.load_clips().to_pylist()}
    handler = functools.partial(RangeHandler, directory=str(ws.media_dir))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        base = f"http://127.0.0.1:{server.server_address[1]}"
        (ws.media_dir / "original-hevc.mp4").write_bytes((src / "IMG_0002.MOV").read_bytes())  # for the control
        yield {name: (f"{base}/{row['media_path']}", row) for name, row in rows.items()}, base
    finally:
        server.shutdown()


@pytest.fixture(scope="module")
def page():
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="v2c-chromium-") as profile, sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), headless=True, args=ARGS, viewport={"width": 1280, "height": 720}
        )
        try:
            yield context.new_page()
        finally:
            context.close()


def play(page, base: str, url: str) -> dict:
    """Load ``url`` in a muted autoplaying ``<video>``; return its state once it has played a while (or failed)."""
    page.goto(base + "/")  # same origin as the media
    page.set_content(f'<video id="v" src="{url}" muted autoplay playsinline></video>')
    page.wait_for_function(
        "() => { const v = document.getElementById('v');"
        " return v.error || (v.readyState >= 2 && v.currentTime > 0.2); }",
        timeout=20_000,
    )
    return page.evaluate(
        "() => { const v = document.getElementById('v'); return {error: v.error && v.error.code, ready: v.readyState,"
        " time: v.currentTime, width: v.videoWidth, height: v.videoHeight, duration: v.duration}; }"
    )


def test_remuxed_h264_phone_video_plays_upright(page, served_media):
    copies, base = served_media
    url, row = copies["IMG_0001.MP4"]
    assert url.endswith("/video.mp4") and row["codec"] == "h264"
    state = play(page, base, url)
    assert state["error"] is None and state["ready"] >= 2 and state["time"] > 0.2
    assert (state["width"], state["height"]) == (180, 320)  # the display matrix turns it to portrait
    assert state["duration"] == pytest.approx(36 / 30, abs=0.05)


def test_hevc_transcoded_to_h264_plays(page, served_media):
    copies, base = served_media
    url, row = copies["IMG_0002.MOV"]
    assert url.endswith("/video.mp4") and row["codec"] == "hevc"
    state = play(page, base, url)
    assert state["error"] is None and state["ready"] >= 2 and state["time"] > 0.2
    assert (state["width"], state["height"]) == (426, 240)
    assert state["duration"] == pytest.approx(36 / 30, abs=0.1)


def test_time_advances_while_playing(page, served_media):
    copies, base = served_media
    url, _ = copies["IMG_0002.MOV"]
    first = play(page, base, url)["time"]
    page.wait_for_function(f"() => document.getElementById('v').currentTime > {first + 0.2}", timeout=10_000)


def test_the_original_hevc_does_not_play_here(page, served_media):
    """Why HEVC is transcoded: this Chromium has no HEVC decoder (checks that the premise holds)."""
    _, base = served_media
    state = play(page, base, f"{base}/original-hevc.mp4")
    assert state["error"] is not None or state["width"] == 0
