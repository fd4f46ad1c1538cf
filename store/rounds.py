"""Collection rounds, their episodes, and the workers that run them.

A round is created with all its episodes pending; workers claim them one at a time. A claim is
one guarded UPDATE (``FOR UPDATE SKIP LOCKED`` on PostgreSQL, serialised writers on SQLite),
so two workers never run the same episode.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from store import audit
from store.db import Database
from store.enums import Backend, EpisodeStatus, GarmentCategory, RoundStatus, draw_init_recipe
from store.enums import CheckpointStatus, RoundPolicy
from store.errors import Conflict, InvalidInput, NotFound
from store.models import Checkpoint, CollectionRound, CurrentCheckpoint, Episode, Garment, WorkerHeartbeat, utcnow

log = logging.getLogger(__name__)

MAX_EPISODES_PER_ROUND = 10_000
ROUND_NAME_LENGTH = CollectionRound.name.type.length

_TRANSITIONS: dict[str, tuple[set[RoundStatus], RoundStatus]] = {
    "pause": ({RoundStatus.running}, RoundStatus.paused),
    "resume": ({RoundStatus.paused}, RoundStatus.running),
    "abort": ({RoundStatus.pending, RoundStatus.running, RoundStatus.paused}, RoundStatus.aborted),
}


@dataclass(frozen=True)
class RoundSpec:
    """What an operator asks for when starting a collection round. The web form, ``foldloop
    rounds start`` and scripts only parse their input into one; ``start_round`` checks it
    against the store, so every client is held to the same rules.

    Args:
        category: the garment category; every garment and a pinned checkpoint must be of it.
        garment_ids: the garments, used in turn by the episodes.
        target_episodes: how many episodes (1 to ``MAX_EPISODES_PER_ROUND``).
        backend: where the episodes run.
        policy: UFONet from a checkpoint, or the scripted expert (simulator only).
        pinned_checkpoint_version: a published checkpoint to use; None is the latest published
            one at each episode. Only for the checkpoint policy.
        exploration_rate: the share of exploratory actions, in [0, 1].
        name: shown to operators; empty gives "<category> <UTC date and time>".
        seed: draws each episode's seed and initial-state recipe; None draws afresh.
        require_published: refuse "latest" while no checkpoint of the category is published
            (the operator console: such a round would start and then nothing would happen).
    """

    category: GarmentCategory
    garment_ids: Sequence[int]
    target_episodes: int
    backend: Backend = Backend.sim
    policy: RoundPolicy = RoundPolicy.checkpoint
    pinned_checkpoint_version: int | None = None
    exploration_rate: float = 0.05
    name: str = ""
    seed: int | None = None
    require_published: bool = False


def start_round(db: Database, spec: RoundSpec, *, actor: str, user_id: int | None = None) -> CollectionRound:
    """Create a running round with ``spec.target_episodes`` pending episodes. Garments are used
    in turn; each episode gets its own seed and initial-state recipe, drawn from ``spec.seed``.
    InvalidInput lists every problem of the spec at once."""
    rng = random.Random(spec.seed)
    now = utcnow()
    target_episodes, category = spec.target_episodes, spec.category
    with db.transaction() as session:
        garments = _check_round(session, spec)
        collection_round = CollectionRound(
            name=spec.name.strip() or f"{category.value} {now:%Y-%m-%d %H:%M}",
            category=category,
            target_episodes=target_episodes,
            policy=spec.policy,
            pinned_checkpoint_version=spec.pinned_checkpoint_version,
            exploration_rate=spec.exploration_rate,
            backend=spec.backend,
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
                     episodes=target_episodes, category=category.value, policy=spec.policy.value)
        log.info("round %d started: %d episodes of %s by %s", collection_round.id, target_episodes, category.value,
                 spec.policy.value)
        return collection_round


def _check_round(session: Session, spec: RoundSpec) -> list[Garment]:
    """The round's garments in the spec's order, once every rule holds; else InvalidInput
    naming every problem (a form shows them all at once)."""
    problems: list[str] = []
    if not 0 < spec.target_episodes <= MAX_EPISODES_PER_ROUND:
        problems.append(f"episodes must be between 1 and {MAX_EPISODES_PER_ROUND}, got {spec.target_episodes}")
    if math.isnan(spec.exploration_rate) or not 0.0 <= spec.exploration_rate <= 1.0:
        problems.append(f"exploration rate must be a fraction within [0, 1] (0.05 is 5 %), got {spec.exploration_rate}")
    if len(spec.name.strip()) > ROUND_NAME_LENGTH:
        problems.append(f"a round name has at most {ROUND_NAME_LENGTH} characters")
    garments = _garments_of(session, spec, problems)
    problems += _policy_problems(session, spec)
    if problems:
        raise InvalidInput("; ".join(problems))
    return garments


def _garments_of(session: Session, spec: RoundSpec, problems: list[str]) -> list[Garment]:
    """The spec's garments in its order; a problem for each unknown, repeated or
    wrong-category one (a round holds each garment once: repeats would break its unique link)."""
    if not spec.garment_ids:
        problems.append("choose at least one garment")
    repeated = sorted({garment_id for garment_id in spec.garment_ids if list(spec.garment_ids).count(garment_id) > 1})
    problems += [f"garment {garment_id} is chosen more than once" for garment_id in repeated]
    garments = {garment.id: garment for garment in session.scalars(select(Garment).where(Garment.id.in_(spec.garment_ids)))}
    for garment_id in spec.garment_ids:
        garment = garments.get(garment_id)
        if garment is None:
            problems.append(f"unknown garment {garment_id}")
        elif garment.category is not spec.category:
            problems.append(f"garment {garment.name} is {garment.category.value}, not {spec.category.value}")
    return [garments[garment_id] for garment_id in spec.garment_ids if garment_id in garments]


def _policy_problems(session: Session, spec: RoundSpec) -> list[str]:
    """The expert needs the simulator's ground truth and no checkpoint; a pinned checkpoint
    must be published and of the round's category."""
    if spec.policy is RoundPolicy.expert:
        problems = []
        if spec.backend is Backend.rig:
            problems.append("the scripted expert runs only in the simulator (backend sim), not on rig: it reads "
                            "the simulator's ground truth, which a lab's rig has none of (start the rig round "
                            "with the checkpoint policy)")
        elif spec.backend is not Backend.sim:
            problems.append(f"the scripted expert runs only in the simulator (backend sim), not on {spec.backend.value}")
        if spec.pinned_checkpoint_version is not None:
            problems.append("an expert round uses no checkpoint; leave the checkpoint at latest")
        return problems
    version = spec.pinned_checkpoint_version
    if version is None:
        return _latest_problems(session, spec)
    pinned = session.scalar(select(Checkpoint).where(Checkpoint.version == version))
    if pinned is None or pinned.status is not CheckpointStatus.published:
        return [f"checkpoint v{version} is not a published checkpoint"]
    if pinned.category is not spec.category:
        return [f"checkpoint v{version} is for {pinned.category.value}, not {spec.category.value}"]
    return []


def _latest_problems(session: Session, spec: RoundSpec) -> list[str]:
    """Why "latest" cannot run when it must: nothing of the category is published yet."""
    if not spec.require_published or session.get(CurrentCheckpoint, spec.category) is not None:
        return []
    category = spec.category.value
    way_out = f"publish one first (foldloop pretrain --category {category})"
    if spec.backend is Backend.sim:
        way_out += ", or choose the scripted expert policy to collect demonstrations in the simulator"
    return [f'no checkpoint of {category} is published yet, so "latest" has nothing to run: {way_out}']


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


def claim_next_episode(db: Database, worker_id: str, round_id: int | None = None, *,
                       sim_spacing: float | None = None) -> Episode | None:
    """Give this worker the next pending episode of a running round (the given one, or the
    oldest running round), or None when there is nothing to do. ``sim_spacing``: the cloth grid
    step the worker's simulator overrides the garment's with, recorded on the episode."""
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
            .values(status=EpisodeStatus.running, worker_id=worker_id, claimed_at=now, sim_spacing=sim_spacing)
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
        # Lock the round (after the episode: the order give_back uses) so that two workers finishing
        # its last episodes at once run this count one after the other; without it, each counts the
        # other's episode as still running and the round stays running for ever (write skew).
        session.get(CollectionRound, episode.round_id, with_for_update=True)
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
    step: int | None = None,
    message: str = "",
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
        row.step = step
        row.message = message[:256]
        row.last_seen = utcnow()
