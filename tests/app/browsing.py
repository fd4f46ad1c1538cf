"""What the browser tests (and bench.browser_annotation) share: the Chromium they drive, the app
served the way a browser meets it, and the steps a person takes on the annotation page. The
``browser`` fixture itself is in conftest.py."""

from __future__ import annotations

import os
import re
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from factories import PASSWORD
from werkzeug.serving import make_server

from app import create_app
from app.viewer import start_viewer
from store.blobs import BlobStore
from store.db import Database
from store.migrate import upgrade

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# fewer points than a real cloud (20k): Chromium renders WebGL in software here
POINTS = 5000
# software WebGL stalls the whole browser for tens of seconds (measured up to 50 s at a load of
# 25 on 2 cores) the first time it draws a kind of marker: wait long rather than flake
TIMEOUT_MS = 120_000


@contextmanager
def served(folder: Path, populate: Callable[[Database, BlobStore], None]) -> Iterator[dict]:
    """The app served on a free port with CSRF on (the real browser path) and its 3D view, on a
    fresh store that ``populate`` fills."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing: apt-get install chromium", pytrace=False)
    url = f"sqlite:///{folder / 'foldloop.db'}"
    upgrade(url)
    db = Database(url)
    app = create_app({"DATABASE_URL": url, "BLOB_DIR": str(folder / "blobs"), "SECRET_KEY": "browser-secret",
                      "GOLD_RATE": 0.0})
    blobs = app.extensions["foldloop.store"][1]
    populate(db, blobs)
    viewer = start_viewer(app, "127.0.0.1", 0)
    server = make_server("127.0.0.1", 0, app, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield {"url": f"http://127.0.0.1:{server.server_port}", "db": db, "app": app, "blobs": blobs,
               "folder": folder, "viser": f"http://127.0.0.1:{viewer.port}"}
    finally:
        server.shutdown()
        viewer.server.stop()
        db.dispose()


def log_in(browser, site, username, home=r".*/annotate/$"):
    """A new browser context (its own cookies) logged in as ``username``, on its home page."""
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    context.set_default_timeout(TIMEOUT_MS)
    page = context.new_page()
    page.goto(f"{site['url']}/auth/login")
    page.fill("#username", username)
    page.fill("#password", PASSWORD)
    page.click("button[type=submit]")
    page.wait_for_url(re.compile(home))
    return page


def current_sample(page) -> int:
    page.wait_for_selector("#annotate[data-step=action]")
    label = page.text_content("#sample-label")
    return int(re.match(r"sample (\d+)", label).group(1))


def wait_for_next(page, previous: int) -> int:
    page.wait_for_function(
        "prev => document.querySelector('#annotate').dataset.step === 'action' &&"
        " !document.querySelector('#sample-label').textContent.startsWith(`sample ${prev} `)", arg=previous)
    return current_sample(page)


def wait_for_view(page, sample_id: int) -> None:
    page.wait_for_selector(f"#view-status[data-connected=yes][data-sample='{sample_id}']")


def answer_with_keys(page, action_key: str) -> None:
    """Answer the sample on screen with keys alone: the action, the model's points (a), every
    comparison (1: A is better) and best-vs-all (y) when asked, then submit (Enter)."""
    page.keyboard.press(action_key)
    if action_key in ("f", "p", "1"):
        page.wait_for_selector("#annotate[data-step=points]")
        page.keyboard.press("a")
    while True:
        page.wait_for_selector("#annotate:is([data-step^=compare], [data-step=best], [data-step=review])")
        step = page.get_attribute("#annotate", "data-step")
        if step == "review":
            break
        page.keyboard.press("1" if step.startswith("compare") else "y")
        page.wait_for_selector(f"#annotate:not([data-step={step}])")
    page.keyboard.press("Enter")


def screenshot(page, site, name: str) -> Path:
    """A picture of the page as a person sees it, under the test's folder (or
    FOLDLOOP_SCREENSHOT_DIR, to keep it somewhere a person will look at it)."""
    folder = Path(os.environ.get("FOLDLOOP_SCREENSHOT_DIR", site["folder"]))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    print(f"screenshot: {path}")
    return path
