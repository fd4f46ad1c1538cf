"""One transaction per request that changes state, committed only on success (issue 18).

Each state-changing request of the annotation path commits once (counted on the app's own
engine); and a database failure injected right after the request's first write (the
statement that comes after it raises, as a dropped connection would) leaves every row of
every table as it was: the request answers 503 with a JSON message and none of its writes
stays. Before, a skip released the lease and then recorded the skip in a second transaction,
a lease request committed expired leases before taking a sample, and a logout ended the
sessions before giving the leases back.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
from reliability.world import World, snapshot
from sqlalchemy import Engine, event, update
from sqlalchemy.exc import OperationalError

from store.models import Lease, utcnow

pytestmark = pytest.mark.slow


def _engine(world: World) -> Engine:
    return world.app.extensions["foldloop.store"][0].engine


@contextmanager
def counted_commits(world: World) -> Iterator[list[str]]:
    """The COMMITs the app's engine sends while the block runs."""
    commits: list[str] = []

    def count(_connection: Any) -> None:
        commits.append("commit")

    event.listen(_engine(world), "commit", count)
    try:
        yield commits
    finally:
        event.remove(_engine(world), "commit", count)


@contextmanager
def failing_at(world: World, statement: str) -> Iterator[None]:
    """The app's first statement that starts with ``statement`` raises OperationalError."""

    def fail(_conn: Any, _cursor: Any, sql: str, parameters: Any, _context: Any, _many: bool) -> None:
        if " ".join(sql.split()).upper().startswith(statement):
            raise OperationalError(sql, parameters, ConnectionError("injected: the connection dropped"))

    event.listen(_engine(world), "before_cursor_execute", fail)
    try:
        yield
    finally:
        event.remove(_engine(world), "before_cursor_execute", fail)


def _lease(world: World, who: str = "annotator cookie") -> dict[str, Any]:
    response = world.identities[who].open("POST", "/api/lease", json={})
    assert response.status_code == 200, response.get_json()
    return response.get_json()["lease"]


def _expire(world: World, lease_id: int) -> None:
    with world.db.transaction() as session:
        session.execute(update(Lease).where(Lease.id == lease_id).values(expires_at=utcnow() - dt.timedelta(seconds=1)))


def _submit_body(world: World, token: str, key: str) -> dict[str, Any]:
    return {"token": token, "idempotency_key": key, "annotation": {"action": "invalid", "invalid_reason": "blurry"}}


def _lease_request(world: World) -> tuple[str, str, dict[str, Any]]:
    """A lease request with three things to write: the caller's live lease beyond the cap (one
    per annotator) and an expired lease of someone else to give back, and the new lease."""
    _lease(world)
    _expire(world, _lease(world, "admin token")["lease_id"])
    return "POST", "/api/lease", {}


def _skip_request(world: World) -> tuple[str, str, dict[str, Any]]:
    return "POST", "/api/skip", {"token": _lease(world)["token"], "reason": "cant_judge"}


def _give_back_request(world: World) -> tuple[str, str, dict[str, Any]]:
    return "POST", "/api/skip", {"token": _lease(world)["token"]}


def _heartbeat_request(world: World) -> tuple[str, str, dict[str, Any]]:
    return "POST", "/api/heartbeat", {"token": _lease(world)["token"]}


def _submit_request(world: World) -> tuple[str, str, dict[str, Any]]:
    return "POST", "/api/submit", _submit_body(world, _lease(world)["token"], "once")


def _logout_request(world: World) -> tuple[str, str, dict[str, Any]]:
    _lease(world)
    return "POST", "/auth/logout", {}


REQUESTS = {"lease": _lease_request, "skip": _skip_request, "give back": _give_back_request,
            "heartbeat": _heartbeat_request, "submit": _submit_request, "logout": _logout_request}


@pytest.mark.parametrize("name", REQUESTS)
def test_a_state_changing_request_commits_once(world, name):
    method, path, body = REQUESTS[name](world)
    with counted_commits(world) as commits:
        response = world.identities["annotator cookie"].open(method, path, json=body)
    assert response.status_code in (200, 302), response.get_data(as_text=True)[:300]
    assert len(commits) == 1, f"{method} {path} committed {len(commits)} times"


# (request, the statement that fails: the one after the request's first write)
FAULTS = {
    "skip": (_skip_request, "INSERT INTO SKIPS"),  # after the lease was released
    "lease": (_lease_request, "INSERT INTO LEASES"),  # after expired and surplus leases were given back
    "logout": (_logout_request, "SELECT LEASES.ID, LEASES.SAMPLE_ID"),  # after the session version went up
}


@pytest.mark.parametrize("name", FAULTS)
def test_a_failure_after_the_first_write_leaves_nothing_written(any_world, name):
    world = any_world
    make_request, statement = FAULTS[name]
    method, path, body = make_request(world)
    before = snapshot(world.db)
    with failing_at(world, statement):
        response = world.identities["annotator cookie"].open(method, path, json=body)
    assert response.status_code == 503 and "database" in response.get_json()["error"]
    assert snapshot(world.db) == before
    # and the same request goes through once the database answers again
    assert world.identities["annotator cookie"].open(method, path, json=body).status_code in (200, 302)

