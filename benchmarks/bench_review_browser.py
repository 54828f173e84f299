"""Review page in a real browser: 200 keyboard decisions (Enter) on a 150,000-clip workspace.

Targets (issue 18, on an otherwise idle machine, load < 2): key press to the next clip shown p50 <= 30 ms,
p99 <= 60 ms; key press to "Saved" p99 <= 100 ms. Then half as many more with the video paused (Space):
browser and server share this machine's cores, and the playing video's decoding and compositing takes
from the server's share.
Debian's chromium (headless, 1280x720) through Playwright presses Enter, then waits for the
page to show the next clip; the page itself records each key's event time, when "Saved" was written and
when the next clip was on screen (``window.v2c.timings``, ``performance.now()`` clock). Baseline, in the same
run and page: the page's own no-op round trip (``window.v2c.ping()``: ``fetch`` of ``/v2c/api/ping``).

``--retrain`` (issue 34: no save over 300 ms while a retrain runs): a small sample, pre-annotated (``v2c
predict``, the base run with crops) and half reviewed, served with ``--learn-every 1``; Enter is pressed until
the background retrain (``v2c learn`` in a child process) has ended, and the saves made while it ran are
reported; ``--learn-nice 0`` runs the child at the server's own priority, for comparison with the default.

    python benchmarks/bench_review_browser.py [--clips 150000] [--decisions 200] [--smoke] [--json PATH]
    python benchmarks/bench_review_browser.py --retrain [--learn-nice 15] [--json PATH]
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
    parser.add_argument("--retrain", action="store_true", help="saves while a background retrain runs (see above)")
    parser.add_argument("--learn-nice", type=int, default=None, help="the retrain's niceness (default: the app's)")
    args = parser.parse_args()
    if args.smoke:
        args.clips, args.decisions = 200, 4
    if not Path(CHROMIUM).exists():
        raise SystemExit(f"{CHROMIUM} not found: install Debian's chromium (apt-get install chromium)")
    if args.retrain:
        return retrain(args)
    from playwright.sync_api import sync_playwright

    from v2c_data.review.app import launch  # Gradio: imported after the arguments, so --help is quick

    report = Report("review_browser", args)
    with tempfile.TemporaryDirectory(prefix="v2c-bench-browser-") as tmp:
        ws = make_workspace(Path(tmp) / "ws", args.clips, 0)
        demo, app = launch(ws.root, port=free_port(), block=False)
        try:
            with sync_playwright() as pw:
                browser, page = open_review(pw, demo.server_port)
                ping = [page.evaluate("window.v2c.ping()") for _ in range(args.decisions)]
                for i in range(args.decisions):
                    page.keyboard.press("Enter")
                    page.wait_for_function(f"() => window.v2c.timings.length > {i} && !window.v2c.state.busy",
                                           timeout=30_000)  # fmt: skip
                timings = page.evaluate("window.v2c.timings")
                entries = page.evaluate("performance.getEntriesByType('resource').filter(e => e.name.endsWith("
                                        "'/v2c/api/decide')).map(e => [(e.serverTiming[0] || {}).duration, "
                                        "e.responseEnd - e.startTime])")  # fmt: skip
                server = [e[0] for e in entries]
                network = [e[1] for e in entries]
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
    server = [v for v in server if v is not None]
    if server:
        report.add("of which the server's handler p50", float(np.percentile(server, 50)), "ms",
                   note="Server-Timing of /decide: record, fsync, next views")  # fmt: skip
        report.add("of which the server's handler p99", float(np.percentile(server, 99)), "ms")
        report.add("/decide as the network saw it p50", float(np.percentile(network, 50)), "ms",
                   note="Resource Timing: request start to response end; the rest of the request waited for the "
                        "page's main thread")  # fmt: skip
    report.add("next clip shown p50, video paused", p["paused"][0], "ms", baseline=p["ping"][0],
               baseline_name="page no-op round trip p50", note=f"{len(paused)} more decisions after Space")
    report.add("next clip shown p99, video paused", p["paused"][1], "ms", baseline=p["ping"][1],
               baseline_name="page no-op round trip p99")
    report.finish()


def open_review(pw, port: int):
    """Chromium on the review page at ``port``, as reviewer "bench", a clip in view."""
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    page.goto(f"http://127.0.0.1:{port}/")
    page.wait_for_selector("#v2c-root[data-ready]", timeout=60_000)
    page.keyboard.type("bench")
    page.keyboard.press("Enter")
    page.wait_for_function("() => window.v2c.state.view && !window.v2c.state.busy", timeout=60_000)
    page.evaluate("performance.setResourceTimingBufferSize(100000)")  # every request's timing is kept
    return browser, page


def retrain_workspace(root: Path):
    """The sample (24 train clips), pre-annotated with crops, its first half of labelled clips reviewed."""
    from v2c_data.pipeline.predict import PredictSettings, predict
    from v2c_data.sample import write_sample
    from v2c_data.ssv2 import build_ssv2
    from v2c_data.workspace import Workspace

    paths = write_sample(root, num_train=24, num_validation=6, num_test=2)
    build_ssv2(labels=paths.labels, train=paths.train, validation=paths.validation, test=paths.test,
               videos=paths.videos, workspace=root)  # fmt: skip
    predict(root, PredictSettings(run="default", jobs=1), progress=False)
    ws = Workspace.open(root)
    labelled = [c for c in ws.load_clips().sort_by("clip_id").to_pylist() if c["command"] and c["split"] != "excluded"]
    with ReviewStore.open(ws) as store:
        for clip in labelled[len(labelled) // 2 :]:
            store.record(clip["clip_id"], "seed", "corrected", action=clip["primitive"], object=clip["object"],
                         preposition=clip["preposition"], target=clip["target"], confirm_new=True)  # fmt: skip
    return ws


def retrain(args) -> None:
    import time

    from playwright.sync_api import sync_playwright

    from v2c_data.review import api
    from v2c_data.review.app import launch

    if args.learn_nice is not None:
        api.LEARN_NICENESS = args.learn_nice
    report = Report("review_browser_retrain", args)
    with tempfile.TemporaryDirectory(prefix="v2c-bench-retrain-") as tmp:
        ws = retrain_workspace(Path(tmp) / "ws")
        demo, app = launch(ws.root, port=free_port(), block=False, learn_every=1)
        during, outside = [], []
        try:
            with sync_playwright() as pw:
                browser, page = open_review(pw, demo.server_port)
                deadline = time.monotonic() + (60 if args.smoke else 900)
                i, began, ended = 0, None, None
                while time.monotonic() < deadline:
                    training = app.learner.status()["state"] == "training"
                    began = began or (time.monotonic() if training else None)
                    # Enter accepts; a clip with nothing to accept (unlabelled, no action) is rejected: a save too
                    page.keyboard.press(page.evaluate("(() => { const f = window.v2c.state.view.fields; "
                                                      "return f.action && f.object ? 'Enter' : 'r'; })()"))
                    page.wait_for_function(f"() => window.v2c.timings.length > {i} && !window.v2c.state.busy",
                                           timeout=60_000)  # fmt: skip
                    t = page.evaluate(f"window.v2c.timings[{i}]")
                    (during if training and app.learner.status()["state"] == "training" else outside).append(
                        t["saved"] - t["key"])
                    i += 1
                    if app.learner.runs >= 1:  # the first retrain ended (another may start on the saves since)
                        ended = time.monotonic()
                        break
                    page.wait_for_timeout(150)  # a reviewer's pace, not a tight loop
                status = app.learner.status()
                browser.close()
        finally:
            demo.close()
            app.close()
    if not during:
        raise SystemExit(f"no save was made while the retrain ran ({status})")
    nice = api.LEARN_NICENESS
    took = f"{ended - began:.0f} s" if began and ended else "did not end"
    report.add("key press -> \"Saved\" max while retraining", max(during), "ms", target="<= 300 ms",
               note=f"{len(during)} saves during the retrain ({took}, niceness {nice}; {status['runs']} run(s), "
                    f"{status['failures']} failed)")  # fmt: skip
    report.add("key press -> \"Saved\" p99 while retraining", float(np.percentile(during, 99)), "ms",
               baseline=float(np.percentile(outside, 99)) if outside else None,
               baseline_name="p99 of the saves before and after it")  # fmt: skip
    report.add("key press -> \"Saved\" p50 while retraining", float(np.percentile(during, 50)), "ms",
               baseline=float(np.percentile(outside, 50)) if outside else None,
               baseline_name="p50 of the saves before and after it")  # fmt: skip
    report.finish()


if __name__ == "__main__":
    main()
