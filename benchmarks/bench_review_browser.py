"""Review page in a real browser: 200 keyboard decisions (Enter) on a 150,000-clip workspace.

Targets (issue 18, on an otherwise idle machine, load < 2): key press to the next clip shown p50 <= 30 ms,
p99 <= 60 ms; key press to "Saved" p99 <= 100 ms. Then half as many more with the video paused (Space):
browser and server share this machine's cores, and the playing video's decoding and compositing takes
from the server's share.
Debian's chromium (headless, 1280x720) through Playwright presses Enter, then waits for the
page to show the next clip; the page itself records each key's event time, when "Saved" was written and
when the next clip was on screen (``window.v2c.timings``, ``performance.now()`` clock). Baseline, in the same
run and page: the page's own no-op round trip (``window.v2c.ping()``: ``fetch`` of ``/v2c/api/ping``).

    python benchmarks/bench_review_browser.py [--clips 150000] [--decisions 200] [--smoke] [--json PATH]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import Report, make_parser  # noqa: E402
from bench_review import free_port, make_workspace  # noqa: E402

from v2c_data.review.store import ReviewStore  # noqa: E402

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]


def main() -> None:
    parser = make_parser(__doc__)
    parser.add_argument("--clips", type=int, default=150_000)
    parser.add_argument("--decisions", type=int, default=200, help="keyboard decisions (Enter presses)")
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.decisions = 200, 4
    if not Path(CHROMIUM).exists():
        raise SystemExit(f"{CHROMIUM} not found: install Debian's chromium (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    from v2c_data.review.app import launch  # Gradio: imported after the arguments, so --help is quick

    report = Report("review_browser", args)
    with tempfile.TemporaryDirectory(prefix="v2c-bench-browser-") as tmp:
        ws = make_workspace(Path(tmp) / "ws", args.clips, 0)
        demo, app = launch(ws.root, port=free_port(), block=False)
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
                page = browser.new_page(viewport={"width": 1280, "height": 720})
                page.goto(f"http://127.0.0.1:{demo.server_port}/")
                page.wait_for_selector("#v2c-root[data-ready]", timeout=60_000)
                page.keyboard.type("bench")
                page.keyboard.press("Enter")
                page.wait_for_function("() => window.v2c.state.view && !window.v2c.state.busy", timeout=60_000)
                ping = [page.evaluate("window.v2c.ping()") for _ in range(args.decisions)]
                for i in range(args.decisions):
                    page.keyboard.press("Enter")
                    page.wait_for_function(f"() => window.v2c.timings.length > {i} && !window.v2c.state.busy",
                                           timeout=30_000)  # fmt: skip
                timings = page.evaluate("window.v2c.timings")
                # The same with the video paused (Space): what the playing video costs this machine's cores,
                # which the browser shares with the server here.
                page.keyboard.press("Space")
                paused_from = len(timings)
                for i in range(paused_from, paused_from + args.decisions // 2):
                    page.keyboard.press("Enter")
                    page.wait_for_function(f"() => window.v2c.timings.length > {i} && !window.v2c.state.busy",
                                           timeout=30_000)  # fmt: skip
                paused = page.evaluate("window.v2c.timings")[paused_from:]
                browser.close()
        finally:
            demo.close()
            app.close()
        with ReviewStore(ws.review_db_path) as store:
            decided = store.progress()["reviewed"]
    expected = args.decisions + args.decisions // 2
    if decided != expected or len(timings) + len(paused) != expected:
        raise SystemExit(f"expected {expected} decisions, the journal has {decided}, "
                         f"page recorded {len(timings) + len(paused)}")  # fmt: skip
    shown = [t["shown"] - t["key"] for t in timings]
    saved = [t["saved"] - t["key"] for t in timings]
    trip = [t["saved"] - t["sent"] for t in timings]  # the decision's request alone, as the page saw it
    paused_shown = [t["shown"] - t["key"] for t in paused]
    p = {name: (float(np.percentile(v, 50)), float(np.percentile(v, 99))) for name, v in
         (("ping", ping), ("shown", shown), ("saved", saved), ("trip", trip), ("paused", paused_shown))}  # fmt: skip
    report.add("key press -> next clip shown p50", p["shown"][0], "ms", baseline=p["ping"][0],
               baseline_name="page no-op round trip p50", target="<= 30 ms")  # fmt: skip
    report.add("key press -> next clip shown p99", p["shown"][1], "ms", baseline=p["ping"][1],
               baseline_name="page no-op round trip p99", target="<= 60 ms")  # fmt: skip
    report.add("key press -> \"Saved\" p50", p["saved"][0], "ms", baseline=p["ping"][0],
               baseline_name="page no-op round trip p50")  # fmt: skip
    report.add("key press -> \"Saved\" p99", p["saved"][1], "ms", baseline=p["ping"][1],
               baseline_name="page no-op round trip p99", target="<= 100 ms")  # fmt: skip
    report.add("of which the /decide request p50", p["trip"][0], "ms", baseline=p["ping"][0],
               baseline_name="page no-op round trip p50")  # fmt: skip
    report.add("next clip shown p50, video paused", p["paused"][0], "ms", baseline=p["ping"][0],
               baseline_name="page no-op round trip p50", note=f"{len(paused)} more decisions after Space")
    report.add("next clip shown p99, video paused", p["paused"][1], "ms", baseline=p["ping"][1],
               baseline_name="page no-op round trip p99")
    report.finish()


if __name__ == "__main__":
    main()
