"""Two annotators against the app as ``foldloop web`` serves it (waitress, real sockets, the
viser 3D view in the process), one of them with as many annotation pages open as one may (4): issue 29 item 5.

Each open page keeps one long poll of its 3D view waiting (``GET /annotate/view/<view>``, as
annotate.js does) and, when it is told ``retry_ms``, asks again after that long. A click in the
other annotator's view must reach their page as a click does when no one else is there, at
once, instead of at their next poll a second later. Before the per-user cap, one annotator's
four pages took every waiting slot: the other's clicks were registered 0.5 s later at the median
and up to 1 s later.
"""

from __future__ import annotations

import json
import re
import statistics
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import requests
from factories import PASSWORD, make_accounts
from serving import served

from app import create_app
from app.viewer import VIEWS_PER_USER, Overlay, Viewer

HOG_PAGES = VIEWS_PER_USER  # as many as one person may have open (more close the oldest)
CLICKS = 12


@pytest.fixture
def site(any_db, tmp_path) -> Iterator[tuple[str, Viewer]]:
    import viser

    make_accounts(any_db)
    app = create_app({"DATABASE_URL": any_db.url, "BLOB_DIR": str(tmp_path / "blobs"), "SECRET_KEY": "fair",
                      "WTF_CSRF_ENABLED": False})
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    viewer = Viewer(server, "fair")
    app.extensions["foldloop.viewer"] = viewer
    try:
        with served(app) as port:
            yield f"http://127.0.0.1:{port}", viewer
    finally:
        server.stop()


class Page:
    """One open annotation page: its view and the loop that watches it, as annotate.js runs it."""

    def __init__(self, base: str, session: requests.Session) -> None:
        page = session.get(f"{base}/annotate/", timeout=30).text
        config = json.loads(re.search(r'id="annotate-config">(.*?)</script>', page, re.S).group(1))
        self.view, self.url = config["view"], base + config["urls"]["view_changes"]
        self.session, self.version, self.seen = session, 0, []  # (monotonic time, version) of each change
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True)
        self.thread.start()

    def _watch(self) -> None:
        while not self.stop.is_set():
            try:
                state = self.session.get(self.url, params={"after": self.version}, timeout=60).json()
            except (requests.RequestException, ValueError):  # as the page: ask again a second later
                time.sleep(1)
                continue
            if state["version"] > self.version:
                self.version = state["version"]
                self.seen.append((time.monotonic(), state["version"]))
            if state.get("retry_ms"):
                time.sleep(state["retry_ms"] / 1000)


def _logged_in(base: str, username: str) -> requests.Session:
    session = requests.Session()
    reply = session.post(f"{base}/auth/login", data={"username": username, "password": PASSWORD},
                         allow_redirects=False, timeout=30)
    assert reply.status_code == 302
    return session


def test_one_annotators_many_pages_leave_the_others_clicks_immediate(site):
    base, viewer = site
    hog = _logged_in(base, "annotator0")
    pages = [Page(base, hog) for _ in range(HOG_PAGES)]
    mine = Page(base, _logged_in(base, "annotator1"))
    pages.append(mine)
    user = viewer._views[mine.view].user_id
    xyz = np.random.default_rng(0).uniform(-0.3, 0.3, (2000, 3)).astype(np.float32)
    viewer.show(mine.view, user, 1, xyz, np.full((2000, 3), 128, np.uint8), np.zeros((0, 3), np.float32))
    viewer.set_overlay(mine.view, user, Overlay(capacity=1))
    view = viewer._own(mine.view, user)
    time.sleep(1.5)  # every page has asked, been told to poll, or waits
    rng = np.random.default_rng(1)
    latencies = []
    try:
        for i in range(CLICKS):
            time.sleep(float(rng.uniform(0.2, 0.6)))
            with view.lock:
                view.points = []  # a new point each time (the page clears them between questions)
                clicked = time.monotonic()
                assert view.click((0.0, 0.0, 1.0, float(i), 0.0, -1.0), tuple(map(float, xyz[i])), snapped=False)
                version = view.version
            deadline = clicked + 5
            while not any(seen >= version for _, seen in mine.seen) and time.monotonic() < deadline:
                time.sleep(0.002)
            registered = next((at for at, seen in mine.seen if seen >= version), None)
            assert registered is not None, "the click never reached the page"
            latencies.append(registered - clicked)
    finally:
        for page in pages:
            page.stop.set()
        for other in [viewer._views[page.view] for page in pages]:
            with other.lock:
                other.bump()  # every waiting poll answers now, so the server stops at once
        for page in pages:
            page.thread.join(timeout=10)
    p50, worst = statistics.median(latencies), max(latencies)
    print(f"\nclick -> registered beside {HOG_PAGES} pages of another annotator: "
          f"p50 {p50 * 1000:.0f} ms, max {worst * 1000:.0f} ms over {CLICKS} clicks")
    assert p50 < 0.15 and worst < 0.5, [round(latency, 3) for latency in latencies]
