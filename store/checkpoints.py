"""Checkpoints: candidates the learner adds, and the one current per garment category.

``current_checkpoints`` has the category as its primary key, so "exactly one current
checkpoint per category" holds in the database itself; publishing and rolling back only move
that pointer, in the same transaction as the status change and its audit event.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from store import audit
from store.blobs import BlobStore
from store.db import Database
from store.enums import CheckpointStatus, GarmentCategory
from store.errors import Conflict, NotFound
from store.models import Checkpoint, CurrentCheckpoint, utcnow

log = logging.getLogger(__name__)


def finite_json(value: Any) -> Any:
    """``value`` with every NaN or infinite float as None (JSON null): a score that could not
    be taken (no held-out data) or came out broken. PostgreSQL's JSON refuses NaN, SQLite's
    stored it as a literal no other JSON reader takes; the learner decides on NaN before storing."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_json(item) for item in value]
    return value


def add_checkpoint(
    db: Database,
    blobs: BlobStore,
    data: bytes,
    *,
    category: GarmentCategory,
    config_name: str,
    parent_version: int | None = None,
    training_summary: dict[str, Any] | None = None,
    validation_metrics: dict[str, Any] | None = None,
) -> Checkpoint:
    """Store the checkpoint bytes (blob first), then a candidate row with the next version."""
    digest = blobs.put_bytes(data)
    for _attempt in range(5):
        try:
            with db.transaction() as session:
                version = (session.scalar(select(func.max(Checkpoint.version))) or 0) + 1
                checkpoint = Checkpoint(
                    version=version,
                    category=category,
                    parent_version=parent_version,
                    blob_hash=digest,
                    blob_size=len(data),
                    config_name=config_name,
                    training_summary=finite_json(training_summary or {}),
                    validation_metrics=finite_json(validation_metrics or {}),
                )
                session.add(checkpoint)
                session.flush()
                log.info("checkpoint v%d added (%s, %d bytes)", version, category.value, len(data))
                return checkpoint
        except IntegrityError:
            continue  # another learner took this version number at the same moment
    raise Conflict("could not allocate a checkpoint version; too many concurrent writers")


def _get(session: Session, version: int, *, lock: bool = True) -> Checkpoint:
    """The row of ``version``, locked for the change about to be made unless ``lock`` is False."""
    query = select(Checkpoint).where(Checkpoint.version == version)
    checkpoint = session.scalar(query.with_for_update() if lock else query)
    if checkpoint is None:
        raise NotFound(f"no checkpoint version {version}")
    return checkpoint


def _point_at(session: Session, checkpoint: Checkpoint) -> int | None:
    """Make ``checkpoint`` current for its category; the version it replaces, if any."""
    pointer = session.get(CurrentCheckpoint, checkpoint.category, with_for_update={"of": CurrentCheckpoint})
    previous = pointer.checkpoint.version if pointer is not None else None
    if pointer is None:
        session.add(CurrentCheckpoint(category=checkpoint.category, checkpoint_id=checkpoint.id))
    else:
        pointer.checkpoint_id = checkpoint.id
        pointer.since = utcnow()
    return previous


def publish_checkpoint(db: Database, version: int, *, actor: str, user_id: int | None = None) -> Checkpoint:
    """Publish a candidate and make it current; workers load it at their next episode."""
    with db.transaction() as session:
        checkpoint = _get(session, version)
        if checkpoint.status is not CheckpointStatus.candidate:
            raise Conflict(f"checkpoint v{version} is {checkpoint.status.value}, not a candidate")
        checkpoint.status = CheckpointStatus.published
        checkpoint.published_at = utcnow()
        previous = _point_at(session, checkpoint)
        audit.record(session, actor, "checkpoint.publish", "checkpoint", version, user_id=user_id,
                     category=checkpoint.category.value, replaces=previous)
        log.info("checkpoint v%d published for %s (was v%s)", version, checkpoint.category.value, previous)
        return checkpoint


def reject_checkpoint(db: Database, version: int, *, actor: str, reason: str, user_id: int | None = None) -> Checkpoint:
    with db.transaction() as session:
        checkpoint = _get(session, version)
        if checkpoint.status is not CheckpointStatus.candidate:
            raise Conflict(f"checkpoint v{version} is {checkpoint.status.value}, not a candidate")
        checkpoint.status = CheckpointStatus.rejected
        audit.record(session, actor, "checkpoint.reject", "checkpoint", version, user_id=user_id, reason=reason)
        return checkpoint


def _make_current(session: Session, version: int, actor: str, user_id: int | None) -> Checkpoint:
    checkpoint = _get(session, version)
    if checkpoint.status is not CheckpointStatus.published:
        raise Conflict(f"checkpoint v{version} is {checkpoint.status.value}; only published ones can be current")
    previous = _point_at(session, checkpoint)
    if previous == version:
        raise Conflict(f"checkpoint v{version} is already current for {checkpoint.category.value}")
    audit.record(session, actor, "checkpoint.rollback", "checkpoint", version, user_id=user_id,
                 category=checkpoint.category.value, replaces=previous)
    log.info("checkpoint v%d made current again for %s (was v%s)", version, checkpoint.category.value, previous)
    return checkpoint


def _retire(session: Session, version: int, actor: str, user_id: int | None) -> Checkpoint:
    checkpoint = _get(session, version)
    if checkpoint.status is not CheckpointStatus.published:
        raise Conflict(f"checkpoint v{version} is {checkpoint.status.value}, not published")
    pointer = session.get(CurrentCheckpoint, checkpoint.category)
    if pointer is not None and pointer.checkpoint_id == checkpoint.id:
        raise Conflict(f"checkpoint v{version} is current; roll back to another one first")
    checkpoint.status = CheckpointStatus.retired
    audit.record(session, actor, "checkpoint.retire", "checkpoint", version, user_id=user_id)
    return checkpoint


def rollback(db: Database, version: int, *, actor: str, user_id: int | None = None) -> Checkpoint:
    """Make an earlier published checkpoint current again (also serves to promote one)."""
    with db.transaction() as session:
        return _make_current(session, version, actor, user_id)


def retire_checkpoint(db: Database, version: int, *, actor: str, user_id: int | None = None) -> Checkpoint:
    """Take a published checkpoint out of service; the current one cannot be retired."""
    with db.transaction() as session:
        return _retire(session, version, actor, user_id)


def replace_checkpoint(db: Database, worse: int, back_to: int, *, actor: str, **why: Any) -> Checkpoint:
    """Make ``back_to`` current again and retire ``worse``, with an audit event saying why, in one
    transaction: a learner killed half-way leaves either both done or neither (done in three, it
    could leave the worse one published but out of service, with no word of why)."""
    with db.transaction() as session:
        checkpoint = _make_current(session, back_to, actor, None)
        _retire(session, worse, actor, None)
        audit.record(session, actor, "checkpoint.sim_rollback", "checkpoint", worse, back_to=back_to, **why)
        return checkpoint


def get_checkpoint(db: Database, version: int) -> Checkpoint:
    """The checkpoint row of ``version`` (read only), or NotFound."""
    with db.session() as session:
        return _get(session, version, lock=False)


def record_metrics(db: Database, version: int, name: str, scores: dict[str, Any], *, actor: str,
                   **summary: Any) -> Checkpoint:
    """Add one named set of scores to a checkpoint's validation metrics (e.g. ``"sim"``, from an
    evaluation after it was published), with an audit event carrying ``summary``."""
    with db.transaction() as session:
        checkpoint = _get(session, version)
        checkpoint.validation_metrics = {**(checkpoint.validation_metrics or {}), name: finite_json(scores)}
        audit.record(session, actor, f"checkpoint.{name}_eval", "checkpoint", version, **summary)
        return checkpoint


def current_checkpoint(db: Database, category: GarmentCategory) -> Checkpoint | None:
    with db.session() as session:
        pointer = session.get(CurrentCheckpoint, category)
        return None if pointer is None else pointer.checkpoint


# an operator's "train now": the learner trains at its next look, however few annotations are new
TRAIN_NOW = "checkpoint.train_now"


def request_training(db: Database, category: GarmentCategory, *, actor: str, user_id: int | None = None) -> None:
    """Ask the learner for a training of ``category`` now (an audit event it looks for, named
    after the current version it would fine-tune)."""
    with db.transaction() as session:
        pointer = session.get(CurrentCheckpoint, category)
        if pointer is None:
            raise Conflict(f"no {category.value} checkpoint is current: run `foldloop pretrain` first")
        audit.record(session, actor, TRAIN_NOW, "checkpoint", pointer.checkpoint.version, user_id=user_id,
                     category=category.value)


def load_checkpoint_bytes(db: Database, blobs: BlobStore, version: int) -> bytes:
    with db.session() as session:
        checkpoint = session.scalar(select(Checkpoint).where(Checkpoint.version == version))
        if checkpoint is None:
            raise NotFound(f"no checkpoint version {version}")
        return blobs.get_bytes(checkpoint.blob_hash)
