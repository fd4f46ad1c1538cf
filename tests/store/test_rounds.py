"""Rounds and episode claims as operators and workers see them."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import pytest
from conftest import make_database
from factories import make_garment

from sqlalchemy import event
from sqlalchemy.orm import Session

from store.checkpoints import add_checkpoint, publish_checkpoint
from store.enums import Backend, EpisodeStatus, GarmentCategory, InitRecipe, RoundPolicy, RoundStatus
from store.errors import Conflict, InvalidInput
from store.models import CollectionRound
from store.rounds import RoundSpec, change_round, claim_next_episode, finish_episode, start_round


def _round(db, episodes=3, **kwargs):
    garment = make_garment(db)
    spec = RoundSpec(name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id],
                     target_episodes=episodes, backend=Backend.sim, seed=1, **kwargs)
    return start_round(db, spec, actor="test")


def _finish(db, episode, worker):
    return finish_episode(db, episode.id, worker, status=EpisodeStatus.succeeded, success=True,
                          final_coverage=0.9, final_iou=0.8, steps=4)


def test_two_workers_never_claim_the_same_episode(any_db):
    _round(any_db, episodes=3)
    claims = [claim_next_episode(any_db, f"w{i}") for i in range(4)]
    ids = [claim.id for claim in claims[:3]]
    assert len(set(ids)) == 3 and claims[3] is None
    assert [claim.worker_id for claim in claims[:3]] == ["w0", "w1", "w2"]


def test_episodes_carry_seeds_and_the_papers_initial_state_mix(any_db):
    collection_round = _round(any_db, episodes=200)
    with any_db.session() as session:
        episodes = session.get(CollectionRound, collection_round.id).episodes
        kinds = [episode.init_recipe["kind"] for episode in episodes]
        assert len({episode.seed for episode in episodes}) > 190
    assert 0.6 < kinds.count("random_lift") / len(kinds) < 0.8
    assert set(kinds) == {recipe.value for recipe in InitRecipe}


def test_a_paused_round_hands_out_nothing_until_resumed(any_db):
    collection_round = _round(any_db)
    change_round(any_db, collection_round.id, "pause", actor="op")
    assert claim_next_episode(any_db, "w") is None
    change_round(any_db, collection_round.id, "resume", actor="op")
    assert claim_next_episode(any_db, "w") is not None
    with pytest.raises(Conflict, match="cannot resume"):
        change_round(any_db, collection_round.id, "resume", actor="op")


def test_round_is_done_when_its_last_episode_finishes(any_db):
    collection_round = _round(any_db, episodes=2)
    first, second = claim_next_episode(any_db, "a"), claim_next_episode(any_db, "b")
    _finish(any_db, first, "a")
    with pytest.raises(Conflict, match="not running on worker"):
        _finish(any_db, second, "a")
    _finish(any_db, second, "b")
    with any_db.session() as session:
        assert session.get(CollectionRound, collection_round.id).status is RoundStatus.done


def test_two_workers_finishing_the_last_episodes_at_once_end_the_round(request, tmp_path):
    """PostgreSQL runs both finishes side by side (SQLite serialises writers): each has written its
    own episode before either counts what is left, so neither may count the other's as running."""
    postgres = make_database("postgresql", tmp_path, request)
    collection_round = _round(postgres, episodes=2)
    episodes = [claim_next_episode(postgres, "a"), claim_next_episode(postgres, "b")]
    both_written = threading.Barrier(2, timeout=20)
    waited = threading.local()

    def hold_until_both_wrote(session, _context):
        if not getattr(waited, "done", False):
            waited.done = True
            both_written.wait()

    event.listen(Session, "after_flush", hold_until_both_wrote)
    try:
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(_finish, [postgres, postgres], episodes, ["a", "b"]))
    finally:
        event.remove(Session, "after_flush", hold_until_both_wrote)
    with postgres.session() as session:
        assert session.get(CollectionRound, collection_round.id).status is RoundStatus.done
    postgres.dispose()


def test_abort_stops_pending_episodes(any_db):
    collection_round = _round(any_db, episodes=3)
    claim_next_episode(any_db, "w")
    change_round(any_db, collection_round.id, "abort", actor="op")
    with any_db.session() as session:
        statuses = sorted(episode.status.value for episode in session.get(CollectionRound, collection_round.id).episodes)
    assert statuses == ["aborted", "aborted", "running"]
    assert claim_next_episode(any_db, "w2") is None


def test_an_expert_round_runs_in_the_simulator_without_a_checkpoint(any_db):
    collection_round = _round(any_db, policy=RoundPolicy.expert)
    with any_db.session() as session:
        stored = session.get(CollectionRound, collection_round.id)
        assert (stored.policy, stored.pinned_checkpoint_version) == (RoundPolicy.expert, None)


def _checkpoint(db, blobs, category, publish=True):
    checkpoint = add_checkpoint(db, blobs, b"weights", category=category, config_name="tiny")
    if publish:
        publish_checkpoint(db, checkpoint.version, actor="t")
    return checkpoint.version


def test_a_round_pins_a_published_checkpoint_of_its_category(db, blobs):
    version = _checkpoint(db, blobs, GarmentCategory.long_sleeve)
    collection_round = _round(db, pinned_checkpoint_version=version)
    assert (collection_round.pinned_checkpoint_version, collection_round.policy) == (version, RoundPolicy.checkpoint)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"target_episodes": 0}, "episodes must be between 1 and 10000, got 0"),
        ({"target_episodes": 10_001}, "episodes must be between 1 and 10000"),
        ({"exploration_rate": 1.5}, r"exploration rate must be a fraction within \[0, 1\]"),
        ({"exploration_rate": float("nan")}, "exploration rate"),
        ({"name": "x" * 129}, "at most 128 characters"),
        ({"garment_ids": []}, "choose at least one garment"),
        ({"garment_ids": [999]}, "unknown garment 999"),
        ({"category": GarmentCategory.short_sleeve}, "garment ls-train-000 is long_sleeve, not short_sleeve"),
        ({"pinned_checkpoint_version": 99}, "checkpoint v99 is not a published checkpoint"),
        ({"pinned_checkpoint_version": "candidate"}, r"checkpoint v\d+ is not a published checkpoint"),
        ({"pinned_checkpoint_version": "short_sleeve"}, r"checkpoint v\d+ is for short_sleeve, not long_sleeve"),
        ({"policy": RoundPolicy.expert, "backend": Backend.rig}, "not on rig: it reads the simulator's ground truth"),
        ({"policy": RoundPolicy.expert, "backend": Backend.replay}, "not on replay"),
        ({"policy": RoundPolicy.expert, "pinned_checkpoint_version": 1}, "an expert round uses no checkpoint"),
    ],
)
def test_bad_rounds_are_refused(db, blobs, changes, message):
    """Every rule of a round is the store's, so the CLI, the form and scripts are refused alike."""
    garment = make_garment(db)
    pinned = changes.get("pinned_checkpoint_version")
    if pinned == "candidate":
        changes["pinned_checkpoint_version"] = _checkpoint(db, blobs, GarmentCategory.long_sleeve, publish=False)
    elif pinned == "short_sleeve":
        changes["pinned_checkpoint_version"] = _checkpoint(db, blobs, GarmentCategory.short_sleeve)
    arguments = dict(name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id], target_episodes=2,
                     backend=Backend.sim) | changes
    with pytest.raises(InvalidInput, match=message):
        start_round(db, RoundSpec(**arguments), actor="t")
    with db.session() as session:
        assert session.query(CollectionRound).count() == 0


def test_a_refusal_names_every_problem_at_once(db):
    garment = make_garment(db)
    spec = RoundSpec(category=GarmentCategory.long_sleeve, garment_ids=[garment.id, 999], target_episodes=0,
                     exploration_rate=-1.0, policy=RoundPolicy.expert, backend=Backend.rig)
    with pytest.raises(InvalidInput) as refused:
        start_round(db, spec, actor="t")
    assert str(refused.value).count("; ") == 3  # episodes, exploration, garment 999, the expert's backend


def test_a_garment_named_twice_is_refused_not_a_database_error(db):
    garment = make_garment(db)
    spec = RoundSpec(name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id, garment.id],
                     target_episodes=2, backend=Backend.sim)
    with pytest.raises(InvalidInput, match=f"garment {garment.id} is chosen more than once"):
        start_round(db, spec, actor="test")
