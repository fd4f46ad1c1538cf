import pytest
from factories import make_accounts, make_samples
from sqlalchemy import select

from store.errors import Conflict, InvalidInput, NotFound
from store.gold import mark_gold, require_overlap, unmark_gold
from store.leasing import amend_annotation, lease_next_sample, submit_annotation
from store.models import AuditEvent, Sample

DONE = {"action": "done"}


def _annotate(db, blobs, user, key="k"):
    grant = lease_next_sample(db, user.id)
    return submit_annotation(db, blobs, grant.token, user.id, DONE, key)


def _lease_all(db, user_id):
    leased = set()
    while (grant := lease_next_sample(db, user_id)) is not None:
        leased.add(grant.sample_id)
    return leased


def _events(db, action):
    with db.session() as session:
        return list(session.scalars(select(AuditEvent).where(AuditEvent.action == action)))


def test_mark_and_unmark_gold(any_db, blobs):
    accounts = make_accounts(any_db, annotators=2)
    make_samples(any_db, blobs, 2, points=200)
    reference = _annotate(any_db, blobs, accounts.admin)
    mark_gold(any_db, reference.sample_id, reference.id, actor="admin", user_id=accounts.admin.id)
    with any_db.session() as session:
        sample = session.get(Sample, reference.sample_id)
        assert (sample.is_gold, sample.gold_annotation_id) == (True, reference.id)
    # a gold sample goes to every annotator once, whatever its room
    for annotator in accounts.annotators:
        assert lease_next_sample(any_db, annotator.id, gold_rate=1.0).sample_id == reference.sample_id
    [event] = _events(any_db, "sample.gold.mark")
    assert (event.object_id, event.details["reference"], event.user_id) == (str(reference.sample_id), reference.id, accounts.admin.id)
    unmark_gold(any_db, reference.sample_id, actor="admin")
    with any_db.session() as session:
        sample = session.get(Sample, reference.sample_id)
        assert (sample.is_gold, sample.gold_annotation_id) == (False, None)
    assert len(_events(any_db, "sample.gold.unmark")) == 1
    with pytest.raises(Conflict, match="not gold"):
        unmark_gold(any_db, reference.sample_id, actor="admin")


def test_mark_gold_refuses_a_reference_of_another_sample_or_a_superseded_one(any_db, blobs):
    accounts = make_accounts(any_db, annotators=0)
    samples = make_samples(any_db, blobs, 2, points=200)
    reference = _annotate(any_db, blobs, accounts.admin)
    other = next(s.id for s in samples if s.id != reference.sample_id)
    with pytest.raises(InvalidInput, match=f"belongs to sample {reference.sample_id}"):
        mark_gold(any_db, other, reference.id, actor="admin")
    with pytest.raises(NotFound, match="no annotation 999"):
        mark_gold(any_db, other, 999, actor="admin")
    with pytest.raises(NotFound, match="no sample 999"):
        mark_gold(any_db, 999, reference.id, actor="admin")
    newer = amend_annotation(any_db, blobs, reference.id, accounts.admin.id, DONE, "k2")
    with pytest.raises(Conflict, match=f"superseded by annotation {newer.id}"):
        mark_gold(any_db, reference.sample_id, reference.id, actor="admin")
    assert _events(any_db, "sample.gold.mark") == []


def test_require_overlap_raises_room_on_a_repeatable_share_of_waiting_samples(any_db, blobs):
    accounts = make_accounts(any_db, annotators=2)
    samples = make_samples(any_db, blobs, 5, points=200)
    answered = _annotate(any_db, blobs, accounts.admin)  # one sample is done: not waiting any more
    chosen = require_overlap(any_db, 0.5, annotators=2, seed=7, actor="admin")
    assert len(chosen) == 2 and answered.sample_id not in chosen
    with any_db.session() as session:
        needed = {s.id: s.annotations_needed for s in session.scalars(select(Sample))}
    assert {s.id for s in samples if needed[s.id] == 2} == set(chosen)
    [event] = _events(any_db, "sample.overlap")
    assert (event.details["waiting"], event.details["samples"], event.details["seed"]) == (4, 2, 7)
    # the first annotator takes every waiting sample; only the overlapping ones have room left
    leased = [_lease_all(any_db, annotator.id) for annotator in accounts.annotators]
    assert len(leased[0]) == 4 and leased[1] == set(chosen)


def test_require_overlap_draw_depends_only_on_the_seed(any_db, blobs):
    make_samples(any_db, blobs, 6, points=200)
    first = require_overlap(any_db, 0.5, annotators=3, seed=1, actor="admin")
    with any_db.transaction() as session:
        for sample in session.scalars(select(Sample)):
            sample.annotations_needed = 1
    assert require_overlap(any_db, 0.5, annotators=3, seed=1, actor="admin") == first


@pytest.mark.parametrize(
    ("fraction", "annotators", "message"),
    [(0.0, 2, "within \\(0, 1\\]"), (1.5, 2, "within \\(0, 1\\]"), (float("nan"), 2, "within"), (0.5, 1, "2 to 10")],
)
def test_require_overlap_refuses_bad_settings(db, fraction, annotators, message):
    with pytest.raises(InvalidInput, match=message):
        require_overlap(db, fraction, annotators=annotators, actor="admin")
