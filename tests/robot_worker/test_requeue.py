"""Giving back the episodes of silent workers (store/workers.py), and the operator console's
workers table, which runs the same requeue whenever it is shown."""

from __future__ import annotations

import datetime as dt

from factories import PASSWORD, make_accounts, make_garment
from mocks.mock_rig import start
from sqlalchemy import select, update

from app import create_app
from store.enums import EpisodeStatus, InitRecipe
from store.models import Episode, WorkerHeartbeat, utcnow
from store.rounds import change_round, claim_next_episode, heartbeat
from store.workers import requeue_silent


def _claim_and_fall_silent(db, worker: str, seconds_ago: float) -> Episode:
    episode = claim_next_episode(db, worker)
    heartbeat(db, worker, state="running", episode_id=episode.id, step=2)
    past = utcnow() - dt.timedelta(seconds=seconds_ago)
    with db.transaction() as session:
        session.execute(update(Episode).where(Episode.id == episode.id).values(claimed_at=past))
        session.execute(update(WorkerHeartbeat).where(WorkerHeartbeat.worker_id == worker).values(last_seen=past))
    return episode


def _episodes(db, round_id):
    with db.session() as session:
        return list(session.scalars(select(Episode).where(Episode.round_id == round_id).order_by(Episode.index)))


def test_a_silent_workers_episode_is_given_back_once_with_a_fresh_copy(any_db):
    collection_round = start(any_db, make_garment(any_db), episodes=2)
    dead = _claim_and_fall_silent(any_db, "dead", seconds_ago=120)
    alive = _claim_and_fall_silent(any_db, "alive", seconds_ago=5)
    assert requeue_silent(any_db, silent_seconds=60) == [dead.id]
    assert requeue_silent(any_db, silent_seconds=60) == []  # idempotent
    old, live, fresh = _episodes(any_db, collection_round.id)
    assert (old.id, live.id) == (dead.id, alive.id)
    assert old.status is EpisodeStatus.abandoned and live.status is EpisodeStatus.running
    assert fresh.status is EpisodeStatus.pending and fresh.index == 2
    assert (fresh.seed, fresh.garment_id) == (old.seed, old.garment_id)
    assert fresh.init_recipe["kind"] in {r.value for r in InitRecipe} and fresh.init_recipe == old.init_recipe


def test_an_aborted_rounds_silent_episode_gets_no_fresh_copy(db):
    collection_round = start(db, make_garment(db), episodes=1)
    _claim_and_fall_silent(db, "dead", seconds_ago=120)
    change_round(db, collection_round.id, "abort", actor="test")
    assert len(requeue_silent(db, silent_seconds=60)) == 1
    assert [e.status for e in _episodes(db, collection_round.id)] == [EpisodeStatus.abandoned]


def test_the_console_marks_silent_workers_shows_their_step_and_gives_their_episode_back(db, tmp_path):
    collection_round = start(db, make_garment(db), episodes=1)
    dead = _claim_and_fall_silent(db, "sim-dead", seconds_ago=300)
    heartbeat(db, "sim-live", state="idle", message="checkpoint v7 failed to load; still using v6")
    make_accounts(db)
    app = create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                      "SECRET_KEY": "test-secret", "WTF_CSRF_ENABLED": False})
    client = app.test_client()
    client.post("/auth/login", data={"username": "operator", "password": PASSWORD})
    snapshot = client.get("/operate/", headers={"Accept": "application/json"}).get_json()
    workers = {w["worker_id"]: w for w in snapshot["workers"]}
    assert workers["sim-dead"]["stale"] and workers["sim-dead"]["step"] == 2
    assert not workers["sim-live"]["stale"] and "still using v6" in workers["sim-live"]["message"]
    assert [e.status for e in _episodes(db, collection_round.id)] == [EpisodeStatus.abandoned, EpisodeStatus.pending]
    assert _episodes(db, collection_round.id)[0].id == dead.id
    page = client.get("/operate/").data.decode()
    assert "sim-dead" in page and "(stale: no heartbeat for over" in page and "checkpoint v7 failed to load; still using v6" in page
