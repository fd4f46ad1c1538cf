"""Leasing and submitting as annotators and the web app see it, on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import random

import pytest
from factories import make_accounts, make_samples
from sqlalchemy import func, select, update

from store.errors import InvalidInput, LeaseError
from store.leasing import (
    Backlog,
    annotator_progress,
    backlog,
    holds_live_lease,
    lease_next_sample,
    release_lease,
    renew_lease,
    submit_annotation,
)
from store.models import Annotation, Lease, Sample, utcnow

FLING = {"action": "fling", "action_points": [[0.0, 0.1, 0.0], [0.3, 0.1, 0.0]], "best_vs_all": False}


@pytest.fixture
def pool(any_db, blobs):
    accounts = make_accounts(any_db, annotators=3)
    samples = make_samples(any_db, blobs, 4, points=500)
    return any_db, [user.id for user in accounts.annotators], samples


def _annotation_count(db) -> int:
    with db.session() as session:
        return session.scalar(select(func.count(Annotation.id)))


def test_two_annotators_never_get_the_same_sample(pool):
    db, (alice, bob, _), samples = pool
    first, second = lease_next_sample(db, alice), lease_next_sample(db, bob)
    assert first.sample_id != second.sample_id
    assert len(first.token) >= 40 and first.token != second.token
    assert first.expires_at > utcnow()


def test_queue_empties_and_never_returns_an_answered_sample(pool, blobs):
    db, (alice, _, _), samples = pool
    seen = []
    while (grant := lease_next_sample(db, alice)) is not None:
        seen.append(grant.sample_id)
        submit_annotation(db, blobs, grant.token, alice, FLING, f"k{grant.sample_id}")
    assert sorted(seen) == sorted(sample.id for sample in samples)
    assert lease_next_sample(db, alice) is None


def test_a_sample_needing_two_answers_goes_to_two_different_people(pool, blobs):
    db, (alice, bob, carol), samples = pool
    with db.transaction() as session:
        session.execute(update(Sample).values(annotations_needed=0))
        session.execute(update(Sample).where(Sample.id == samples[0].id).values(annotations_needed=2))
    a = lease_next_sample(db, alice)
    assert lease_next_sample(db, alice) is None  # not the same person twice
    b = lease_next_sample(db, bob)
    assert a.sample_id == b.sample_id == samples[0].id
    assert lease_next_sample(db, carol) is None  # two slots, both taken
    submit_annotation(db, blobs, a.token, alice, FLING, "a")
    submit_annotation(db, blobs, b.token, bob, FLING, "b")
    assert lease_next_sample(db, carol) is None


def test_expired_lease_goes_back_to_the_pool(pool, blobs):
    db, (alice, bob, _), samples = pool
    with db.transaction() as session:
        session.execute(update(Sample).where(Sample.id != samples[0].id).values(annotations_needed=0))
    past = utcnow() - dt.timedelta(minutes=10)
    stale = lease_next_sample(db, alice, lease_seconds=60, now=past)
    assert lease_next_sample(db, bob, now=past) is None
    fresh = lease_next_sample(db, bob)
    assert fresh.sample_id == stale.sample_id
    with pytest.raises(LeaseError, match="already released"):
        submit_annotation(db, blobs, stale.token, alice, FLING, "late")
    submit_annotation(db, blobs, fresh.token, bob, FLING, "ok")


def test_renew_extends_and_refuses_dead_leases(pool):
    db, (alice, bob, _), _ = pool
    grant = lease_next_sample(db, alice, lease_seconds=30)
    new_expiry = renew_lease(db, grant.token, alice, lease_seconds=600)
    assert new_expiry > grant.expires_at + dt.timedelta(seconds=500)
    with pytest.raises(LeaseError, match="another annotator"):
        renew_lease(db, grant.token, bob)
    with pytest.raises(LeaseError, match="expired"):
        renew_lease(db, grant.token, alice, now=new_expiry + dt.timedelta(seconds=1))


def test_holds_live_lease_only_while_the_lease_is_live_and_theirs(pool, blobs):
    db, (alice, bob, _), samples = pool
    grant = lease_next_sample(db, alice, lease_seconds=60)
    assert holds_live_lease(db, alice, grant.sample_id)
    assert not holds_live_lease(db, bob, grant.sample_id)
    assert not holds_live_lease(db, alice, next(s.id for s in samples if s.id != grant.sample_id))
    assert not holds_live_lease(db, alice, grant.sample_id, now=grant.expires_at)
    submit_annotation(db, blobs, grant.token, alice, FLING, "held")
    assert not holds_live_lease(db, alice, grant.sample_id)


def test_submit_is_idempotent_per_key(pool, blobs):
    db, (alice, _, _), _ = pool
    grant = lease_next_sample(db, alice)
    first = submit_annotation(db, blobs, grant.token, alice, FLING, "click-1")
    again = submit_annotation(db, blobs, grant.token, alice, FLING, "click-1")
    assert again.id == first.id and _annotation_count(db) == 1
    with db.session() as session:
        sample = session.get(Sample, grant.sample_id)
        assert (sample.annotations_done, sample.leases_live) == (1, 0)
    with pytest.raises(LeaseError, match="already submitted"):
        submit_annotation(db, blobs, grant.token, alice, FLING, "click-2")


@pytest.mark.parametrize(
    ("token", "who", "message"),
    [("not-a-token", 0, "unknown lease token"), (None, 1, "another annotator")],
)
def test_foreign_or_unknown_tokens_are_refused_and_write_nothing(pool, token, who, message, blobs):
    db, users, _ = pool
    grant = lease_next_sample(db, users[0])
    with pytest.raises(LeaseError, match=message):
        submit_annotation(db, blobs, token or grant.token, users[who], FLING, "x")
    assert _annotation_count(db) == 0
    submit_annotation(db, blobs, grant.token, users[0], FLING, "x")  # the owner's lease is untouched


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        ({"action": "fling", "action_points": [[0, 0, 0]]}, "needs 2 action points"),
        ({"action": "fold1", "action_points": [[0, 0, 0]] * 2}, "needs 4 action points"),
        ({"action": "fling", "action_points": [[0, 0, float("nan")], [0, 0, 0]]}, "non-finite"),
        ({"action": "wave", "action_points": []}, "action"),
        ({"action": "invalid"}, "needs a reason"),
        ({"action": "done", "comparisons": [{"first": {"xyz": [[0, 0, 0], [1, 0, 0]], "candidates": [0, 1]},
                                              "second": {"xyz": [[0, 0, 0], [1, 0, 0]], "candidates": [2, 3]},
                                              "label": "better"}]}, "label"),
        ({"action": "done", "comparisons": [{"first": {"xyz": [[0, 0, 0], [1, 0, 0]], "candidates": [0, 9]},
                                              "second": {"xyz": [[0, 0, 0], [1, 0, 0]], "candidates": [2, 3]},
                                              "label": "equal"}]}, "belong to fling answers only"),
    ],
)
def test_bad_answers_are_refused_and_the_lease_stays_live(pool, payload, message, blobs):
    db, (alice, _, _), _ = pool
    grant = lease_next_sample(db, alice)
    with pytest.raises(InvalidInput, match=message):
        submit_annotation(db, blobs, grant.token, alice, payload, "bad")
    assert _annotation_count(db) == 0
    with db.session() as session:
        assert session.scalar(select(Lease.status).where(Lease.id == grant.lease_id)).value == "live"
    submit_annotation(db, blobs, grant.token, alice, FLING, "good")


def test_skip_returns_the_sample_to_others(pool):
    db, (alice, bob, _), samples = pool
    grant = lease_next_sample(db, alice)
    release_lease(db, grant.token, alice)
    assert lease_next_sample(db, bob).sample_id == grant.sample_id


def test_queue_orders(pool):
    db, (alice, bob, carol), samples = pool
    with db.transaction() as session:
        for rank, sample in enumerate(samples):
            session.execute(update(Sample).where(Sample.id == sample.id).values(uncertainty=1.0 if rank == 1 else 0.1))
    assert lease_next_sample(db, alice, order="uncertain").sample_id == samples[1].id
    assert lease_next_sample(db, bob, order="newest").sample_id == samples[-1].id
    assert lease_next_sample(db, carol, order="random") is not None
    with pytest.raises(ValueError, match="unknown queue order"):
        lease_next_sample(db, carol, order="oldest")  # type: ignore[arg-type]


def test_gold_samples_are_mixed_in_for_everyone(pool, blobs):
    db, (alice, bob, _), samples = pool
    gold = samples[0].id
    with db.transaction() as session:
        session.execute(update(Sample).where(Sample.id == gold).values(is_gold=True))
    always = random.Random(0)
    a = lease_next_sample(db, alice, gold_rate=1.0, rng=always)
    b = lease_next_sample(db, bob, gold_rate=1.0, rng=always)
    assert a.sample_id == b.sample_id == gold  # an exam: everyone answers it
    submit_annotation(db, blobs, a.token, alice, FLING, "g")
    assert lease_next_sample(db, alice, gold_rate=1.0, rng=always).sample_id != gold
    assert lease_next_sample(db, bob, gold_rate=0.0).sample_id != gold  # no gold at rate 0


def test_backlog_is_the_open_samples_that_are_not_gold(pool, blobs):
    """One definition for the CLI, the operator console and the annotation page."""
    db, (alice, bob, _), samples = pool
    newest = samples[-1].id  # leased first
    with db.transaction() as session:
        session.execute(update(Sample).where(Sample.id == samples[0].id).values(is_gold=True))
        session.execute(update(Sample).where(Sample.id == newest).values(annotations_needed=2))
    assert backlog(db) == Backlog(samples_waiting=3, answers_needed=4, leases_live=0, gold_samples=1)
    grant = lease_next_sample(db, alice)
    assert grant.sample_id == newest and backlog(db).leases_live == 1 and backlog(db).samples_waiting == 3
    submit_annotation(db, blobs, grant.token, alice, FLING, "a")
    assert backlog(db) == Backlog(samples_waiting=3, answers_needed=3, leases_live=0, gold_samples=1)
    today = utcnow() - dt.timedelta(hours=1)
    assert annotator_progress(db, alice, since=today) == (1, 2)  # she answered the newest already
    assert annotator_progress(db, bob, since=today) == (0, 3)
    submit_annotation(db, blobs, lease_next_sample(db, bob).token, bob, FLING, "b")
    assert backlog(db).samples_waiting == 2  # the newest has both its answers
