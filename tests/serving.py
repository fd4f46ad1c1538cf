"""The app served over real sockets by waitress, as ``foldloop web`` serves it, for tests that
need what only a real server does: threads that serve one request while another is busy, and
a streamed body that the server cuts off when it fails midway."""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from waitress import wasyncore
from waitress.server import create_server

from app.cli import waitress_options


@contextmanager
def served(app: Any, threads: int = 8) -> Iterator[int]:
    """``app`` under waitress on a free loopback port (its port), with ``threads`` worker threads
    (``foldloop web`` runs 8) and the options ``foldloop web`` gives it. Stopped cleanly at the
    end: the workers first, then every socket closed inside the server's own loop, so its
    thread ends instead of failing on closed files."""
    logging.getLogger("waitress.queue").setLevel(logging.ERROR)  # "task queue depth" is expected under load
    server = create_server(app, host="127.0.0.1", port=0, threads=threads, **waitress_options(app))
    loop = threading.Thread(target=server.run, name="waitress loop", daemon=True)
    loop.start()
    try:
        yield server.effective_port
    finally:
        server.task_dispatcher.shutdown(cancel_pending=True, timeout=10)
        server.trigger.pull_trigger(lambda: wasyncore.close_all(server._map))
        loop.join(timeout=10)
