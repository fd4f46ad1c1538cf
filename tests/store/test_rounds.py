"""Rounds and episode claims as operators and workers see them."""

from __future__ import annotations

import pytest
from factories import make_garment

from store.enums import Backend, EpisodeStatus, GarmentCategory, InitRecipe, RoundStatus
from store.errors import Conflict, InvalidInput, NotFound
from store.models import CollectionRound
from store.rounds import change_round, claim_next_episode, finish_episode, start_round


def _round(db, episodes=3, **kwargs):
    garment = make_garment(db)
    return start_round(db, name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id],
                       target_episodes=episodes, backend=Backend.sim, actor="test", seed=1, **kwargs)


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


def test_abort_stops_pending_episodes(any_db):
    collection_round = _round(any_db, episodes=3)
    claim_next_episode(any_db, "w")
    change_round(any_db, collection_round.id, "abort", actor="op")
    with any_db.session() as session:
        statuses = sorted(episode.status.value for episode in session.get(CollectionRound, collection_round.id).episodes)
    assert statuses == ["aborted", "aborted", "running"]
    assert claim_next_episode(any_db, "w2") is None


@pytest.mark.parametrize(
    ("changes", "error", "message"),
    [
        ({"target_episodes": 0}, InvalidInput, "at least one episode"),
        ({"exploration_rate": 1.5}, InvalidInput, "exploration rate"),
        ({"garment_ids": [999]}, NotFound, "no garment"),
        ({"category": GarmentCategory.short_sleeve}, InvalidInput, "are not short_sleeve"),
    ],
)
def test_bad_rounds_are_refused(db, changes, error, message):
    garment = make_garment(db)
    arguments = dict(name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id], target_episodes=2,
                     backend=Backend.sim, actor="t") | changes
    with pytest.raises(error, match=message):
        start_round(db, **arguments)
    with db.session() as session:
        assert session.query(CollectionRound).count() == 0
