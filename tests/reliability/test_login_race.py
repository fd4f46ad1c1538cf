"""Parallel wrong passwords against the app as ``foldloop web`` serves it (waitress, real
sockets), on SQLite and PostgreSQL: issue 29 item 3's race.

The limit used to be checked by one statement (count the failures) and counted by another
(add a failure) after the password was checked, so tries that arrived together all passed the
check before any was counted: 24 parallel tries got 16 passwords checked against a limit of 10.
Now a try takes its turn in one transaction with its (account, address) row locked before its
password is checked, so no more passwords are checked than the limit lets through.
"""

from __future__ import annotations

import datetime as dt
import http.client
import threading
from collections import Counter
from collections.abc import Iterator
from urllib.parse import urlencode

import pytest
from serving import served

from app import auth, create_app, security
from store.accounts import create_user
from store.db import Database
from store.enums import Role
from store.models import LoginThrottle

TRIES = 24
THREADS = 8  # waitress worker threads, as foldloop web runs


@pytest.fixture(params=["sqlite", "postgresql"])
def race_db(request: pytest.FixtureRequest, tmp_path) -> Iterator[Database]:
    from conftest import make_database  # tests/conftest.py

    db = make_database(request.param, tmp_path, request)
    yield db
    db.dispose()


def _burst(port: int, username: str, tries: int) -> Counter[int]:
    """``tries`` wrong passwords for ``username`` sent at once, each on its own connection
    opened beforehand; the status of each answer."""
    body = urlencode({"username": username, "password": "wrong-password"})
    headers = {"Content-Type": "application/x-www-form-urlencoded", "Accept": "application/json"}
    start = threading.Barrier(tries)
    statuses: Counter[int] = Counter()
    lock = threading.Lock()

    def one() -> None:
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        connection.connect()
        start.wait()
        connection.request("POST", "/auth/login", body=body, headers=headers)
        status = connection.getresponse().status
        connection.close()
        with lock:
            statuses[status] += 1

    threads = [threading.Thread(target=one) for _ in range(tries)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return statuses


def test_parallel_tries_check_no_more_passwords_than_the_limit(race_db, tmp_path, monkeypatch):
    # a password check that takes a while, as a real one does, so the tries overlap in the server
    monkeypatch.setenv("FOLDLOOP_PASSWORD_HASH_METHOD", "pbkdf2:sha256:60000")
    # a wait longer than the burst, so every try after the free ones is refused however slow the machine
    monkeypatch.setattr(security, "FIRST_WAIT", dt.timedelta(minutes=5))
    create_user(race_db, "victim", "correct-horse-battery", Role.annotator)
    checked = []
    real_authenticate = auth.accounts.authenticate

    def counting(*args, **kwargs):
        checked.append(1)
        return real_authenticate(*args, **kwargs)

    monkeypatch.setattr(auth.accounts, "authenticate", counting)
    app = create_app({"DATABASE_URL": race_db.url, "BLOB_DIR": str(tmp_path / "blobs"), "SECRET_KEY": "race",
                      "WTF_CSRF_ENABLED": False})
    with served(app, threads=THREADS) as port:
        statuses = _burst(port, "victim", TRIES)
    assert sum(statuses.values()) == TRIES
    assert set(statuses) <= {200, 429}, statuses
    assert len(checked) == statuses[200] == security.FREE_FAILURES, (len(checked), statuses)
    with race_db.session() as session:
        assert session.get(LoginThrottle, ("victim", "127.0.0.1")).failures == security.FREE_FAILURES
