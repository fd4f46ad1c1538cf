"""Collection rounds, their episodes, and the workers that run them.

A round is created with all its episodes pending; workers claim them one at a time. A claim is
one guarded UPDATE (``FOR UPDATE SKIP LOCKED`` on PostgreSQL, serialised writers on SQLite),
so two workers never run the same episode.
"""

from __future__ import annotations

import logging
import random
from collections.abc import Sequence

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from store import audit
from store.db import Database
from store.enums import Backend, EpisodeStatus, GarmentCategory, RoundStatus, draw_init_recipe
from store.errors import Conflict, InvalidInput, NotFound
from store.models import CollectionRound, Episode, Garment, WorkerHeartbeat, utcnow

log = logging.getLogger(__name__)

_TRANSITIONS: dict[str, tuple[set[RoundStatus], RoundStatus]] = {
    "pause": ({RoundStatus.running}, RoundStatus.paused),
    "resume": ({RoundStatus.paused}, RoundStatus.running),
    "abort": ({RoundStatus.pending, RoundStatus.running, RoundStatus.paused}, RoundStatus.aborted),
}


def start_round(
    db: Database,
    *,
    name: str,
    category: GarmentCategory,
    garment_ids: Sequence[int],
    target_episodes: int,
    backend: Backend,
    exploration_rate: float = 0.05,
    pinned_checkpoint_version: int | None = None,
    actor: str,
    user_id: int | None = None,
    seed: int | None = None,
) -> CollectionRound:
    """Create a running round with ``target_episodes`` pending episodes. Garments are used in
    turn; each episode gets its own seed and initial-state recipe, drawn from ``seed``."""
    if target_episodes <= 0:
        raise InvalidInput(f"a round needs at least one episode, got {target_episodes}")
    if not 0.0 <= exploration_rate <= 1.0:
        raise InvalidInput(f"exploration rate must be within [0, 1], got {exploration_rate}")
    if not garment_ids:
        raise InvalidInput("a round needs at least one garment")
    rng = random.Random(seed)
    now = utcnow()
    with db.transaction() as session:
        garments = _garments_of(session, garment_ids, category)
        collection_round = CollectionRound(
            name=name,
            category=category,
            target_episodes=target_episodes,
            pinned_checkpoint_version=pinned_checkpoint_version,
            exploration_rate=exploration_rate,
            backend=backend,
            status=RoundStatus.running,
            created_by_id=user_id,
            started_at=now,
            garments=garments,
        )
        session.add(collection_round)
        session.flush()
        for index in range(target_episodes):
            session.add(
                Episode(
                    round_id=collection_round.id,
                    index=index,
                    garment_id=garments[index % len(garments)].id,
                    seed=rng.randrange(2**31),
                    init_recipe={"kind": draw_init_recipe(rng.random()).value},
                )
            )
        audit.record(session, actor, "round.start", "round", collection_round.id, user_id=user_id,
                     episodes=target_episodes, category=category.value)
        log.info("round %d started: %d episodes of %s", collection_round.id, target_episodes, category.value)
        return collection_round


def _garments_of(session: Session, garment_ids: Sequence[int], category: GarmentCategory) -> list[Garment]:
    garments = list(session.scalars(select(Garment).where(Garment.id.in_(garment_ids))))
    found = {garment.id for garment in garments}
    missing = [garment_id for garment_id in garment_ids if garment_id not in found]
    if missing:
        raise NotFound(f"no garment with id {', '.join(map(str, missing))}")
    wrong = [garment.name for garment in garments if garment.category is not category]
    if wrong:
        raise InvalidInput(f"garments {', '.join(wrong)} are not {category.value}")
    order = {garment_id: position for position, garment_id in enumerate(garment_ids)}
    return sorted(garments, key=lambda garment: order[garment.id])


def change_round(db: Database, round_id: int, verb: str, *, actor: str, user_id: int | None = None) -> CollectionRound:
    """Pause, resume or abort a round. Aborting also aborts its episodes not yet finished."""
    if verb not in _TRANSITIONS:
        raise InvalidInput(f"unknown round action {verb!r}; choose pause, resume or abort")
    allowed, target = _TRANSITIONS[verb]
    now = utcnow()
    with db.transaction() as session:
        collection_round = session.get(CollectionRound, round_id, with_for_update=True)
        if collection_round is None:
            raise NotFound(f"no round {round_id}")
        if collection_round.status not in allowed:
            raise Conflict(f"cannot {verb} round {round_id}: it is {collection_round.status.value}")
        collection_round.status = target
        if target is RoundStatus.aborted:
            collection_round.finished_at = now
            session.execute(
                update(Episode)
                .where(Episode.round_id == round_id, Episode.status == EpisodeStatus.pending)
                .values(status=EpisodeStatus.aborted, finished_at=now)
            )
        audit.record(session, actor, f"round.{verb}", "round", round_id, user_id=user_id)
        return collection_round


def claim_next_episode(db: Database, worker_id: str, round_id: int | None = None) -> Episode | None:
    """Give this worker the next pending episode of a running round (the given one, or the
    oldest running round), or None when there is nothing to do."""
    now = utcnow()
    with db.transaction() as session:
        candidate = (
            select(Episode.id)
            .join(CollectionRound, CollectionRound.id == Episode.round_id)
            .where(Episode.status == EpisodeStatus.pending, CollectionRound.status == RoundStatus.running)
            .order_by(Episode.round_id, Episode.index)
            .limit(1)
            .with_for_update(skip_locked=True, of=Episode)
        )
        if round_id is not None:
            candidate = candidate.where(Episode.round_id == round_id)
        claimed = session.execute(
            update(Episode)
            .where(Episode.id == candidate.scalar_subquery(), Episode.status == EpisodeStatus.pending)
            .values(status=EpisodeStatus.running, worker_id=worker_id, claimed_at=now)
            .returning(Episode.id)
        ).scalar_one_or_none()
        if claimed is None:
            return None
        episode = session.get(Episode, claimed)
        log.info("worker %s claimed episode %d of round %d", worker_id, claimed, episode.round_id)
        return episode


def finish_episode(
    db: Database,
    episode_id: int,
    worker_id: str,
    *,
    status: EpisodeStatus,
    success: bool | None,
    final_coverage: float | None,
    final_iou: float | None,
    steps: int,
    checkpoint_version: int | None = None,
) -> Episode:
    """Record an episode's outcome; the round is done once none of its episodes is left."""
    if status not in {EpisodeStatus.succeeded, EpisodeStatus.failed, EpisodeStatus.aborted}:
        raise InvalidInput(f"an episode cannot finish as {status.value}")
    now = utcnow()
    with db.transaction() as session:
        episode = session.get(Episode, episode_id, with_for_update={"of": Episode})
        if episode is None:
            raise NotFound(f"no episode {episode_id}")
        if episode.status is not EpisodeStatus.running or episode.worker_id != worker_id:
            raise Conflict(f"episode {episode_id} is not running on worker {worker_id}")
        episode.status = status
        episode.success = success
        episode.final_coverage = final_coverage
        episode.final_iou = final_iou
        episode.steps = steps
        episode.checkpoint_version = checkpoint_version
        episode.finished_at = now
        session.flush()
        open_left = session.scalar(
            select(func.count(Episode.id)).where(
                Episode.round_id == episode.round_id,
                Episode.status.in_([EpisodeStatus.pending, EpisodeStatus.running]),
            )
        )
        if open_left == 0:
            session.execute(
                update(CollectionRound)
                .where(CollectionRound.id == episode.round_id, CollectionRound.status == RoundStatus.running)
                .values(status=RoundStatus.done, finished_at=now)
            )
        return episode


def heartbeat(
    db: Database,
    worker_id: str,
    *,
    state: str,
    hostname: str = "",
    pid: int | None = None,
    backend: Backend | None = None,
    episode_id: int | None = None,
    checkpoint_version: int | None = None,
) -> None:
    """Say this worker is alive and what it is doing (one row per worker, overwritten)."""
    with db.transaction() as session:
        row = session.get(WorkerHeartbeat, worker_id, with_for_update=True)
        if row is None:
            row = WorkerHeartbeat(worker_id=worker_id)
            session.add(row)
        row.state = state
        row.hostname = hostname
        row.pid = pid
        row.backend = backend
        row.episode_id = episode_id
        row.checkpoint_version = checkpoint_version
        row.last_seen = utcnow()
