"""Giving back the episodes of workers that stopped: the requeue the claim needs.

A worker that is killed mid-episode leaves its episode ``running`` for ever. ``requeue_silent``
finds running episodes whose worker has not heartbeated for ``silent_seconds``, marks each
``abandoned`` (its samples so far stay, they are real observations) and adds a fresh pending
episode with the same garment, seed and recipe at the end of the round, so the round still
reaches its target. A fresh row, not the old one reset, because samples are unique per
(episode, step): a rerun under the old id would collide with the steps already logged.

It runs from every worker's loop and from the operator console, so it must be idempotent and
safe to run concurrently: the episode and then its round are locked (the order ``finish_episode``
takes them in), and an episode is only given back while it is still running.
"""

from __future__ import annotations

import datetime as dt
import logging

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session

from store import audit
from store.db import Database
from store.enums import EpisodeStatus, RoundStatus
from store.errors import NotFound
from store.models import CollectionRound, Episode, WorkerHeartbeat, utcnow

log = logging.getLogger(__name__)

DEFAULT_SILENT_SECONDS = 60.0  # a worker heartbeats every few seconds; a minute of silence is death


def requeue_silent(db: Database, *, silent_seconds: float = DEFAULT_SILENT_SECONDS, actor: str = "requeue") -> list[int]:
    """Give back every running episode whose worker has been silent for ``silent_seconds``
    (no heartbeat since, or none at all and claimed that long ago); the ids given back."""
    if silent_seconds <= 0:
        raise ValueError(f"silent_seconds must be > 0, got {silent_seconds}")
    cutoff = utcnow() - dt.timedelta(seconds=silent_seconds)
    with db.session() as session:
        silent = session.scalars(
            select(Episode.id)
            .outerjoin(WorkerHeartbeat, WorkerHeartbeat.worker_id == Episode.worker_id)
            .where(Episode.status == EpisodeStatus.running, Episode.claimed_at < cutoff,
                   or_(WorkerHeartbeat.last_seen.is_(None), WorkerHeartbeat.last_seen < cutoff))
        ).all()
    given = []
    for episode_id in silent:
        if give_back(db, episode_id, actor=actor, reason=f"worker silent for over {silent_seconds:.0f} s",
                     only_if_silent_since=cutoff):
            given.append(episode_id)
    return given


def give_back(db: Database, episode_id: int, *, actor: str, reason: str,
              only_if_silent_since: dt.datetime | None = None) -> bool:
    """Mark a running episode abandoned and queue a fresh copy (unless its round was aborted);
    False when it is no longer running, or (with ``only_if_silent_since``) its worker has
    heartbeated since. A worker that stops on SIGTERM gives its own episode back this way."""
    with db.transaction() as session:
        # the episode first, then its round: the order finish_episode locks them in (no deadlock)
        episode = session.get(Episode, episode_id, with_for_update={"of": Episode})
        if episode is None:
            raise NotFound(f"no episode {episode_id}")
        round_id = episode.round_id
        collection_round = session.get(CollectionRound, round_id, with_for_update=True)  # one fresh index at a time
        if episode.status is not EpisodeStatus.running:
            return False
        if only_if_silent_since is not None and _heard_since(session, episode.worker_id, only_if_silent_since):
            return False
        now = utcnow()
        episode.status = EpisodeStatus.abandoned
        episode.finished_at = now
        fresh_id = None
        if collection_round.status is not RoundStatus.aborted:
            last = session.scalar(select(func.max(Episode.index)).where(Episode.round_id == round_id))
            fresh = Episode(round_id=round_id, index=last + 1, garment_id=episode.garment_id, seed=episode.seed,
                            init_recipe=dict(episode.init_recipe))
            session.add(fresh)
            session.flush()
            fresh_id = fresh.id
        audit.record(session, actor, "episode.give_back", "episode", episode_id, worker=episode.worker_id,
                     reason=reason, replaced_by=fresh_id)
        log.info("episode %d of round %d given back from worker %s (%s); fresh episode %s",
                 episode_id, round_id, episode.worker_id, reason, fresh_id)
        return True


def _heard_since(session: Session, worker_id: str | None, since: dt.datetime) -> bool:
    last_seen = session.scalar(select(WorkerHeartbeat.last_seen).where(WorkerHeartbeat.worker_id == worker_id))
    return last_seen is not None and last_seen >= since
