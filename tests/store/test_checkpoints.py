"""Publishing and rolling back checkpoints: exactly one current per garment category."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from store.checkpoints import (
    add_checkpoint,
    current_checkpoint,
    get_checkpoint,
    load_checkpoint_bytes,
    publish_checkpoint,
    record_metrics,
    reject_checkpoint,
    replace_checkpoint,
    retire_checkpoint,
    rollback,
)
from store.enums import CheckpointStatus, GarmentCategory
from store.errors import Conflict, NotFound
from store.models import AuditEvent, Checkpoint

LONG, SHORT = GarmentCategory.long_sleeve, GarmentCategory.short_sleeve


def _add(db, blobs, data: bytes, category=LONG):
    return add_checkpoint(db, blobs, data, category=category, config_name="tiny",
                          training_summary={"steps": 10}, validation_metrics={"coverage": 0.8})


def test_publish_makes_current_and_rollback_restores(any_db, blobs):
    v1 = _add(any_db, blobs, b"weights-1")
    v2 = _add(any_db, blobs, b"weights-2")
    assert (v1.version, v2.version) == (1, 2)
    assert current_checkpoint(any_db, LONG) is None  # candidates are not served
    publish_checkpoint(any_db, 1, actor="learner")
    publish_checkpoint(any_db, 2, actor="learner")
    assert current_checkpoint(any_db, LONG).version == 2
    rollback(any_db, 1, actor="op")
    assert current_checkpoint(any_db, LONG).version == 1
    assert load_checkpoint_bytes(any_db, blobs, 1) == b"weights-1"
    with any_db.session() as session:
        actions = session.scalars(select(AuditEvent.action).order_by(AuditEvent.id)).all()
    assert actions == ["checkpoint.publish", "checkpoint.publish", "checkpoint.rollback"]


def test_each_category_has_its_own_current(any_db, blobs):
    _add(any_db, blobs, b"long")
    _add(any_db, blobs, b"short", SHORT)
    publish_checkpoint(any_db, 1, actor="l")
    publish_checkpoint(any_db, 2, actor="l")
    assert current_checkpoint(any_db, LONG).version == 1
    assert current_checkpoint(any_db, SHORT).version == 2


def test_the_blob_is_written_before_the_row(any_db, blobs):
    checkpoint = _add(any_db, blobs, b"bytes")
    assert blobs.exists(checkpoint.blob_hash) and checkpoint.blob_size == 5


def test_illegal_transitions_are_refused(any_db, blobs):
    _add(any_db, blobs, b"a")
    _add(any_db, blobs, b"b")
    publish_checkpoint(any_db, 1, actor="l")
    with pytest.raises(Conflict, match="not a candidate"):
        publish_checkpoint(any_db, 1, actor="l")
    with pytest.raises(Conflict, match="only published"):
        rollback(any_db, 2, actor="op")
    with pytest.raises(Conflict, match="already current"):
        rollback(any_db, 1, actor="op")
    with pytest.raises(Conflict, match="is current"):
        retire_checkpoint(any_db, 1, actor="op")
    assert reject_checkpoint(any_db, 2, actor="l", reason="worse").status is CheckpointStatus.rejected
    with pytest.raises(NotFound):
        publish_checkpoint(any_db, 99, actor="l")


def test_replacing_a_worse_checkpoint_is_all_or_nothing(any_db, blobs):
    for data in (b"weights-1", b"weights-2", b"weights-3"):
        publish_checkpoint(any_db, _add(any_db, blobs, data).version, actor="learner")
    with pytest.raises(NotFound, match="version 9"):  # the worse one is unknown: the current stays as it was
        replace_checkpoint(any_db, 9, 2, actor="learner", reasons=["r"])
    assert current_checkpoint(any_db, LONG).version == 3
    replace_checkpoint(any_db, 3, 2, actor="learner", reasons=["coverage 0.2 vs parent 0.8"])
    assert current_checkpoint(any_db, LONG).version == 2
    with any_db.session() as session:
        retired = session.scalar(select(Checkpoint).where(Checkpoint.version == 3))
        actions = list(session.scalars(select(AuditEvent.action).where(AuditEvent.object_id == "3")))
    assert retired.status is CheckpointStatus.retired and "checkpoint.sim_rollback" in actions


def test_recorded_metrics_join_the_ones_already_there(any_db, blobs):
    version = _add(any_db, blobs, b"weights-1").version
    record_metrics(any_db, version, "sim", {"success_rate": 0.5}, actor="learner", success_rate=0.5)
    with any_db.session() as session:
        row = session.scalar(select(Checkpoint).where(Checkpoint.version == version))
    assert row.validation_metrics == {"coverage": 0.8, "sim": {"success_rate": 0.5}}


def test_scores_that_could_not_be_taken_are_stored_as_null(any_db, blobs):
    """PostgreSQL's JSON refuses NaN: a pretrain whose fling stage had no held-out state to
    measure on failed to publish there (its summary held ranking accuracy NaN)."""
    nan, inf = float("nan"), float("inf")
    checkpoint = add_checkpoint(any_db, blobs, b"weights", category=GarmentCategory.long_sleeve, config_name="tiny",
                                training_summary={"fling_stage": {"ranking_accuracy_before": nan, "losses": [1.0, inf]}},
                                validation_metrics={"scores": {"demo_loss": nan, "action_accuracy": 0.5}})
    record_metrics(any_db, checkpoint.version, "sim", {"success_rate": nan}, actor="test")
    stored = get_checkpoint(any_db, checkpoint.version)
    assert stored.training_summary == {"fling_stage": {"ranking_accuracy_before": None, "losses": [1.0, None]}}
    assert stored.validation_metrics == {"scores": {"demo_loss": None, "action_accuracy": 0.5},
                                         "sim": {"success_rate": None}}
