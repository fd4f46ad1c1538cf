"""Skipping a sample as an annotator and an operator see it: the next lease moves on, the
reason is kept and shown on the round page, and a sample several people skipped is flagged."""

import pytest
from factories import make_accounts, make_samples

from app import create_app
from store.accounts import create_token
from store.db import Database
from store.migrate import upgrade


@pytest.fixture
def world(tmp_path):
    url = f"sqlite:///{tmp_path / 'foldloop.db'}"
    upgrade(url)
    db = Database(url)
    app = create_app({"TESTING": True, "DATABASE_URL": url, "BLOB_DIR": str(tmp_path / "blobs"),
                      "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False, "GOLD_RATE": 0.0})
    accounts = make_accounts(db, annotators=3)
    samples = make_samples(db, app.extensions["foldloop.store"][1], 3, points=1000)
    tokens = {user.username: create_token(db, user.username, "test")[1]
              for user in [accounts.operator, *accounts.annotators]}
    yield {"db": db, "app": app, "tokens": tokens, "samples": samples}
    db.dispose()


def call(world, username, method, path, **kwargs):
    client = world["app"].test_client()
    return getattr(client, method)(path, headers={"Authorization": f"Bearer {world['tokens'][username]}",
                                                  "Accept": "application/json"}, **kwargs)


def leased(world, username):
    response = call(world, username, "post", "/api/lease", json={})
    assert response.status_code == 200, response.get_json()
    return response.get_json()["lease"]


def test_a_skipped_sample_goes_to_the_back_of_the_annotators_queue(world):
    seen = []
    for _ in range(4):
        grant = leased(world, "annotator0")
        seen.append(grant["sample_id"])
        response = call(world, "annotator0", "post", "/api/skip", json={"token": grant["token"], "reason": "cant_judge"})
        assert response.status_code == 200, response.get_json()
    # three samples: each skip moves on to one not skipped yet, then the one skipped longest ago
    assert len(set(seen[:3])) == 3 and seen[3] == seen[0]
    # another annotator's queue is not changed by this one's skips (newest first)
    assert leased(world, "annotator1")["sample_id"] == max(s.id for s in world["samples"])


def test_a_skip_needs_a_known_reason(world):
    grant = leased(world, "annotator0")
    response = call(world, "annotator0", "post", "/api/skip", json={"token": grant["token"], "reason": "boring"})
    assert response.status_code == 422
    assert "can't judge" in response.get_json()["error"] and "robot error" in response.get_json()["error"]
    # the refused skip wrote nothing: the lease is still held and can be skipped properly
    response = call(world, "annotator0", "post", "/api/skip", json={"token": grant["token"], "reason": "bad_cloud"})
    assert response.status_code == 200


def test_operators_see_skip_reasons_and_flagged_samples(world):
    for username, reason in (("annotator0", "bad_cloud"), ("annotator1", "robot_error")):
        grant = leased(world, username)
        call(world, username, "post", "/api/skip", json={"token": grant["token"], "reason": reason})
    skipped = grant["sample_id"]  # both annotators got the newest sample first
    round_id = 1
    detail = call(world, "operator", "get", f"/operate/rounds/{round_id}").get_json()
    [step] = [s for e in detail["episodes"] for s in e["steps"] if s["sample_id"] == skipped]
    assert sorted(step["skips"]) == ["bad cloud", "robot error"] and step["flagged"] is True
    console = call(world, "operator", "get", "/operate/").get_json()
    assert console["backlog_flagged"] == 1
    client = world["app"].test_client()
    html = client.get(f"/operate/rounds/{round_id}", headers={"Authorization": f"Bearer {world['tokens']['operator']}"})
    assert html.status_code == 200
    text = html.get_data(as_text=True)
    assert "skipped: bad cloud, robot error" in text and "flagged" in text


def test_an_empty_queue_costs_one_statement_whatever_passes_it_has(world):
    """The queue's passes (gold first, then the samples not skipped lately, then the skipped
    ones) are one statement: an annotator who skipped a sample, asking for a lease with gold
    due when every sample is held by others, costs one UPDATE, not one per pass."""
    from sqlalchemy import event, select

    from store.leasing import lease_next_sample
    from store.models import User

    db = world["db"]
    grant = leased(world, "annotator0")
    assert call(world, "annotator0", "post", "/api/skip", json={"token": grant["token"], "reason": "bad_cloud"}).status_code == 200
    with db.session() as session:
        ids = dict(session.execute(select(User.username, User.id)).all())
    for _ in world["samples"]:
        assert lease_next_sample(db, ids["annotator1"]) is not None  # every sample held by someone else
    takes: list[str] = []
    event.listen(db.engine, "before_cursor_execute",
                 lambda _c, _cur, sql, *_: takes.append(sql) if sql.startswith("UPDATE samples SET leases_live") else None)
    assert lease_next_sample(db, ids["annotator0"], gold_rate=1.0, max_live=1) is None
    assert len(takes) == 1, takes
