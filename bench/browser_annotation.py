"""The annotation page as a person feels it: real Chromium (Playwright) against the served app
(waitress, as ``foldloop web`` serves it) and its viser 3D view, on a seeded queue of samples of
20k points.

For each sample it annotates a fold1 with the keyboard and four clicks in the 3D view, and
times what a person waits for:

- lease -> cloud on screen: from the page's ``POST /api/lease`` (as Playwright reports the
  request) to the iframe having received the cloud over viser's websocket and painted two
  frames after it;
- key -> page updated: a key press to the page showing the step it leads to (as Playwright sees
  it, at the browser's next frame), and to the DOM changing (a MutationObserver's time);
- click -> point registered: a click in the 3D view to the page listing the picked point, split
  at the moment the server's click callback runs (click -> server: the browser and viser's
  websocket; server -> DOM: the long poll's answer and the page's update); click -> server is
  split again where the viser iframe's script sees the pointerup (the browser delivering the
  input to the iframe's renderer) and where its websocket sends the click (viser's client),
  beside the time the iframe's main thread spent in long tasks (over 50 ms: rendering, with
  software WebGL) during that click;
- bytes per sample: what the browser receives for one sample (the viser websocket frames
  from its lease to its review step, and the ``/api/sample`` JSON), and the websocket's share
  per point of the cloud.

The first sample warms the browser up (its first markers) and is reported apart. The baseline
is a page load (``/auth/login``) in the same browser and run.

    .venv/bin/python -m bench.browser_annotation [--samples 10] [--points 20000]
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from waitress.server import create_server

ROOT = Path(__file__).resolve().parent.parent
sys.path.append(str(ROOT / "tests"))  # after the root, so tests/app never shadows app
from factories import PASSWORD, make_accounts, make_samples  # noqa: E402
from tests.app.browsing import CHROMIUM, CHROMIUM_ARGS  # noqa: E402  (the browser the tests drive)

from app import create_app  # noqa: E402
from app.viewer import start_viewer  # noqa: E402
from store.db import Database  # noqa: E402
from store.migrate import upgrade  # noqa: E402

# the cloud has arrived once the viser websocket brought this many bytes a point since the lease
# (app.viewer sends a cloud as 6 bytes a point, in one frame or several)
CLOUD_BYTES_PER_POINT = 5
# left pick, right pick (on the cloth), left place, right place (on the table), pixels from the view's centre
CLICKS = [(-70, -40), (70, -40), (-70, 60), (70, 60)]
# software WebGL (no GPU) stalls the whole browser for tens of seconds the first time it draws a
# kind of marker, under load; the first sample warms it up and is not counted
TIMEOUT_MS = 120_000
# records, on every change of the page's question, when it happened, the step and the points
# listed: when the DOM changed, apart from when the browser painted it (software WebGL makes
# frames slow here, and Playwright sees a change only at a frame)
WATCH_DOM = """() => {
  window.__marks = [];
  new MutationObserver(() => window.__marks.push([Date.now() / 1000, document.querySelector('#annotate').dataset.step,
    document.querySelectorAll('#step-body .swatch.pick').length])).observe(document.querySelector('#annotate'),
    { attributes: true, childList: true, subtree: true });
  window.__polls = [];  // when the headers of each answer of the 3D view's long poll reached the page's script
  window.__bodies = [];  // ... and when its body (the view's state) had
  const fetch = window.fetch;
  window.fetch = (url, options) => fetch(url, options).then((response) => {
    if (String(url).includes('/annotate/view/')) {
      window.__polls.push(Date.now() / 1000);
      response.clone().text().then(() => window.__bodies.push(Date.now() / 1000));
    }
    return response;
  });
}"""
# in the viser iframe: when each pointerup reached its script, and its long tasks (start, end)
WATCH_VIEW = """() => {
  window.__pointerups = [];
  window.addEventListener('pointerup', () => window.__pointerups.push(Date.now() / 1000), { capture: true });
  window.__long = [];
  new PerformanceObserver((list) => list.getEntries().forEach((task) => window.__long.push(
    [(performance.timeOrigin + task.startTime) / 1000, (performance.timeOrigin + task.startTime + task.duration) / 1000]
  ))).observe({ type: 'longtask' });
}"""
TWO_FRAMES = "() => new Promise(done => requestAnimationFrame(() => requestAnimationFrame(() => done(1))))"


class Wire:
    """What the browser receives: viser websocket frames and /api/sample bodies, with the
    time (``time.time()``, the browser's clock too) each was seen."""

    def __init__(self, page, viser_url: str) -> None:
        self.frames: list[tuple[float, int]] = []
        self.sent: list[float] = []  # when the browser sent a frame on viser's websocket (a click, the camera)
        self.sample_bytes: list[int] = []
        self.lease_starts: list[float] = []
        page.on("websocket", lambda ws: self._watch(ws) if ws.url.startswith(viser_url.replace("http", "ws")) else None)
        page.on("request", self._request)
        page.on("response", self._response)

    def _watch(self, websocket) -> None:
        websocket.on("framereceived", self._frame)
        websocket.on("framesent", lambda payload: self.sent.append(time.time()))

    def _frame(self, payload: bytes | str) -> None:
        self.frames.append((time.time(), len(payload)))

    def _request(self, request) -> None:
        if request.url.endswith("/api/lease"):
            self.lease_starts.append(time.time())

    def _response(self, response) -> None:
        if "/api/sample" in response.url:
            self.sample_bytes.append(int(response.headers.get("content-length", 0)))

    def bytes_since(self, since: float) -> int:
        return sum(size for at, size in self.frames if at >= since)

    def cloud_arrived(self, since: float, points: int) -> float | None:
        """When the frames since ``since`` added up to the cloud's bytes; None if they have not yet."""
        total = 0
        for at, size in self.frames:
            total += size if at >= since else 0
            if total >= CLOUD_BYTES_PER_POINT * points:
                return at
        return None


def serve(samples: int, points: int, clicks: list[float], answers: list[float]) -> tuple[str, str, Database]:
    """The app (CSRF on, as a browser meets it) under waitress with its 3D view, one annotator
    and ``samples`` fling samples of ``points`` points; (app URL, viser URL, database). The
    times the viewer's click callback runs are appended to ``clicks``, those its long poll
    answers to ``answers``."""
    folder = Path(tempfile.mkdtemp(prefix="foldloop-bench-browser-"))
    url = f"sqlite:///{folder / 'foldloop.db'}"
    upgrade(url)
    db = Database(url)
    app = create_app({"DATABASE_URL": url, "BLOB_DIR": str(folder / "blobs"), "SECRET_KEY": "bench",
                      "GOLD_RATE": 0.0})
    make_accounts(db, annotators=1)
    # a warm-up, the samples timed, and one more, so the last submit leases a sample as the others do
    make_samples(db, app.extensions["foldloop.store"][1], samples + 2, points=points)
    viewer = start_viewer(app, "127.0.0.1", 0)
    scene_click = viewer._scene_click  # the callback viser runs on a click in the view

    def timed_click(view, event) -> None:
        clicks.append(time.time())
        scene_click(view, event)

    viewer._scene_click = timed_click  # type: ignore[method-assign]
    wait_state = viewer.wait_state

    def timed_wait(*args, **kwargs) -> dict:
        state = wait_state(*args, **kwargs)
        answers.append(time.time())
        return state

    viewer.wait_state = timed_wait  # type: ignore[method-assign]
    server = create_server(app, host="127.0.0.1", port=0, threads=8)
    threading.Thread(target=server.run, daemon=True).start()
    return f"http://127.0.0.1:{server.effective_port}", f"http://127.0.0.1:{viewer.port}", db


def wait_step(page, step: str) -> None:
    # selectors, not wait_for_function: the page's CSP (no 'unsafe-eval') stops a function's re-polls
    page.wait_for_selector(f"#annotate[data-step={step}]", timeout=TIMEOUT_MS)


def dom_changed(page, since: float, step: str, picked: int = 0) -> float:
    """When the page's DOM first showed ``step`` (and at least ``picked`` points, or review) after ``since``."""
    marks = page.evaluate("() => window.__marks")
    return next(at for at, shown, points in marks
                if at >= since and (shown == "review" or (shown == step and points >= picked)))


def timed_key(page, key: str, step: str, stats: dict[str, list[float]]) -> None:
    start = time.time()
    page.keyboard.press(key)
    wait_step(page, step)
    stats["key"].append(time.time() - start)
    stats["key_dom"].append(dom_changed(page, start, step) - start)


def on_screen(page, wire: Wire, viser_url: str, since: float, points: int, timeout_s: float = 60) -> float:
    """Seconds from ``since`` until the cloud's frame arrived and the 3D view painted after it."""
    frame = next(f for f in page.frames if f.url.startswith(viser_url))
    deadline = time.time() + timeout_s
    while wire.cloud_arrived(since, points) is None:
        if time.time() > deadline:
            raise TimeoutError("the cloud never reached the 3D view")
        page.wait_for_timeout(2)
    frame.evaluate(TWO_FRAMES)
    return time.time() - since


def annotate(page, wire: Wire, viser_url: str, samples: int, points: int,
             server_clicks: list[float], answers: list[float]) -> list[dict[str, list[float]]]:
    """Per sample (the warm-up first), what was timed and counted."""
    per_sample = []
    page.wait_for_selector("#view-status[data-connected=yes]", timeout=TIMEOUT_MS)  # the iframe's page is loaded
    view = next(frame for frame in page.frames if frame.url.startswith(viser_url))
    view.evaluate(WATCH_VIEW)
    box = page.locator("#viewer").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    for n in range(samples + 2):
        stats: dict[str, list[float]] = {key: [] for key in ("cloud", "key", "key_dom", "click", "to_server",
                                                             "to_pointerup", "to_sent", "to_callback", "long_tasks",
                                                             "to_dom", "to_answer", "to_script", "to_body", "bytes", "view_bytes")}
        per_sample.append(stats)
        lease_at = wire.lease_starts[-1]
        wait_step(page, "action")
        stats["cloud"].append(on_screen(page, wire, viser_url, lease_at, points))
        page.wait_for_selector("#view-status[data-connected=yes]", timeout=TIMEOUT_MS)
        if n == samples + 1:
            break  # the last lease is only timed: its sample is the one after the last submit
        timed_key(page, "f", "points", stats)
        timed_key(page, "Backspace", "action", stats)
        timed_key(page, "1", "points", stats)
        for count, (dx, dy) in enumerate(CLICKS, start=1):
            seen = len(server_clicks)
            start = time.time()
            page.mouse.click(cx + dx, cy + dy)
            page.wait_for_selector(f"#step-body li:nth-child({count}) .swatch.pick, #annotate[data-step=review]",
                                   timeout=TIMEOUT_MS)
            end = time.time()
            stats["click"].append(end - start)
            stats["to_server"].append(server_clicks[seen] - start)
            pointerup = next(at for at in view.evaluate("() => window.__pointerups") if at >= start)
            sent = next(at for at in wire.sent if at >= pointerup)
            stats["to_pointerup"].append(pointerup - start)
            stats["to_sent"].append(sent - pointerup)
            stats["to_callback"].append(server_clicks[seen] - sent)
            stats["long_tasks"].append(sum(min(stop, end) - max(begin, start) for begin, stop
                                           in view.evaluate("() => window.__long") if stop > start and begin < end))
            stats["to_dom"].append(dom_changed(page, start, "points", count) - server_clicks[seen])
            answered = next(at for at in answers if at >= server_clicks[seen])
            stats["to_answer"].append(answered - server_clicks[seen])
            polls = page.evaluate("() => window.__polls")
            heard = next(at for at in polls if at >= answered - 0.005)
            stats["to_script"].append(heard - answered)
            stats["to_body"].append(next(at for at in page.evaluate("() => window.__bodies") if at >= heard) - heard)
        wait_step(page, "review")
        stats["view_bytes"].append(wire.bytes_since(lease_at))
        stats["bytes"].append(wire.bytes_since(lease_at) + wire.sample_bytes[-1])
        before = len(wire.lease_starts)
        page.keyboard.press("Enter")
        while len(wire.lease_starts) == before:
            page.wait_for_timeout(2)
    return per_sample


def page_load(page, url: str, repeats: int = 10) -> float:
    """Median seconds to load the login page: the baseline."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        page.goto(f"{url}/auth/login", wait_until="load")
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def figure(name: str, seconds: list[float], baseline: float) -> str:
    ms = np.asarray(seconds) * 1000
    return (f"{name:<28} p50 {np.median(ms):7.1f} ms  p99 {np.percentile(ms, 99):7.1f} ms  "
            f"(x{np.median(ms) / 1000 / baseline:.2f} page load, n={len(ms)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=10)
    parser.add_argument("--points", type=int, default=20_000)
    args = parser.parse_args()
    logging.getLogger("waitress.queue").setLevel(logging.ERROR)
    print(f"seeding {args.samples + 2} samples of {args.points} points ...", flush=True)
    server_clicks: list[float] = []
    answers: list[float] = []
    url, viser_url, db = serve(args.samples, args.points, server_clicks, answers)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM,
                                             args=[*CHROMIUM_ARGS, f"--isolate-origins={viser_url}"])
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        baseline = page_load(page, url)
        wire = Wire(page, viser_url)
        page.fill("#username", "annotator0")
        page.fill("#password", PASSWORD)
        page.click("button[type=submit]")
        page.wait_for_url(re.compile(r".*/annotate/$"))
        page.evaluate(WATCH_DOM)
        warm_up, *timed = annotate(page, wire, viser_url, args.samples, args.points, server_clicks, answers)
        browser.close()
    db.dispose()
    print(f"baseline: page load (/auth/login) p50 {1000 * baseline:.1f} ms")
    stats = {key: [value for sample in timed for value in sample[key]] for key in warm_up}
    print(f"warm-up sample (page load, the view's connection, the first markers drawn): cloud on screen after "
          f"{1000 * warm_up['cloud'][0]:.0f} ms, slowest key {1000 * max(warm_up['key']):.0f} ms, "
          f"slowest click {1000 * max(warm_up['click']):.0f} ms")
    print(figure("lease -> cloud on screen", stats["cloud"], baseline))
    print(figure("key -> page updated", stats["key"], baseline))
    print(figure("  key -> DOM changed", stats["key_dom"], baseline))
    print(figure("click -> point registered", stats["click"], baseline))
    print(figure("  click -> server callback", stats["to_server"], baseline))
    print(figure("    click -> iframe's pointerup", stats["to_pointerup"], baseline))
    print(figure("    pointerup -> websocket send", stats["to_sent"], baseline))
    print(figure("    send -> server callback", stats["to_callback"], baseline))
    print(figure("    (iframe long tasks in it)", stats["long_tasks"], baseline))
    print(figure("  server callback -> DOM lists it", stats["to_dom"], baseline))
    print(figure("    callback -> long poll answered", stats["to_answer"], baseline))
    print(figure("    answer -> page's script has it", stats["to_script"], baseline))
    print(figure("    headers -> body read", stats["to_body"], baseline))
    print(f"bytes per sample: {np.mean(stats['bytes']) / 1000:.1f} kB received, of which the 3D view's websocket "
          f"{np.mean(stats['view_bytes']) / 1000:.1f} kB ({np.mean(stats['view_bytes']) / args.points:.2f} bytes/point "
          f"at {args.points} points) and /api/sample {np.mean(stats['bytes']) / 1000 - np.mean(stats['view_bytes']) / 1000:.1f} kB")


if __name__ == "__main__":
    main()
