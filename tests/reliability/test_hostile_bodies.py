"""Bodies that anyone may send before logging in, against the app as ``foldloop web`` serves it
(waitress, real sockets, CSRF on): issue 29's pre-login denial of service.

The edge's JSON check used to take quadratic time on an unclosed string of escaped quotes
(``"`` then ``\\"`` over and over): 16 / 32 / 64 kB took 1.2 / 4.7 / 18 s on this project's
2-core machines (2.2 / 9 / 38 s in the issue), holding a server thread and the GIL, so a few
such requests stalled every other one. Now each is answered 400 at once, and other requests are
served while they keep arriving.
"""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from serving import served

from app import MAX_BODY_BYTES, create_app
from store.db import Database

# the reproduction: an unclosed string of 32,000 escaped quotes, 64 kB
ESCAPED_QUOTES = ('"' + '\\"' * 32_000).encode()
# the login form's JSON twin and an API endpoint: both check the body before anyone is known
TARGETS = ("/auth/login", "/api/submit")
THREADS = 4  # waitress worker threads; the attack below sends on more connections than that


@pytest.fixture
def site(db: Database, tmp_path) -> Iterator[int]:
    """The served app's port."""
    app = create_app({"DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"), "SECRET_KEY": "hostile"})
    with served(app, threads=THREADS) as port:
        yield port


def send(port: int, method: str, path: str, body: bytes | None = None, timeout: float = 10.0) -> tuple[int, bytes, float]:
    """(status, body, seconds) of one request on a new connection, as an anonymous client."""
    started = time.perf_counter()
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        headers = {"Accept": "application/json"}
        if body is not None:
            headers["Content-Type"] = "application/json"
        connection.request(method, path, body=body, headers=headers)
        response = connection.getresponse()
        return response.status, response.read(), time.perf_counter() - started
    finally:
        connection.close()


@pytest.mark.parametrize("path", TARGETS)
def test_a_64_kB_body_of_escaped_quotes_is_refused_at_once(site, path):
    send(site, "GET", "/auth/login")  # the app's first request pays for its imports and templates
    status, body, seconds = send(site, "POST", path, ESCAPED_QUOTES)
    assert status == 400
    assert "not valid JSON" in json.loads(body)["error"]
    assert seconds < 0.5, f"{seconds:.2f} s to refuse 64 kB"


def test_other_requests_are_served_while_such_bodies_keep_arriving(site):
    """More attacking connections than server threads, each sending the 64 kB body again as soon
    as it is answered, while a visitor loads the login page: each page comes within 1 s (it
    took 8.3 s in the issue) and every attack is refused with a 400."""
    send(site, "GET", "/auth/login")
    stop = threading.Event()
    answers: list[int | str] = []

    def attacker(path: str) -> None:
        while not stop.is_set():
            try:
                answers.append(send(site, "POST", path, ESCAPED_QUOTES, timeout=5)[0])
            except OSError as error:  # a timeout: the server is stuck on the body
                answers.append(type(error).__name__)
                return

    attackers = [threading.Thread(target=attacker, args=(TARGETS[i % 2],)) for i in range(THREADS + 2)]
    for thread in attackers:
        thread.start()
    pages = []
    try:
        time.sleep(0.3)  # every server thread is busy with an attack by now
        for _ in range(10):
            try:
                status, _, seconds = send(site, "GET", "/auth/login", timeout=5)
            except OSError:  # not answered within 5 s
                status, seconds = None, float("inf")
            pages.append((status, seconds))
            time.sleep(0.05)
    finally:
        stop.set()
        for thread in attackers:
            thread.join()
    slowest = max(seconds for _, seconds in pages)
    assert slowest < 1.0, f"the login page took {slowest:.2f} s during the attack"
    assert all(status == 200 for status, _ in pages)
    assert len(answers) >= 2 * len(attackers) and set(answers) == {400}, answers[:20]


def test_a_body_over_the_limit_is_refused_before_it_is_sent(site):
    """Waitress refuses a body the app would refuse (413) as soon as the headers arrive, instead
    of buffering up to 1 GiB of it first (to disk past 512 kB)."""
    with socket.create_connection(("127.0.0.1", site), timeout=5) as connection:
        connection.sendall(b"POST /auth/login HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                           b"Content-Length: %d\r\n\r\n{" % (MAX_BODY_BYTES + 1))
        reply = connection.recv(4096)  # answered with the body still to come
    assert reply.startswith(b"HTTP/1.1 413 ")
