"""Stage 1: collect demonstrations with the simulator's scripted expert, train UFONet on them
with the supervised losses, evaluate it, and publish it as the category's first checkpoint.

Collection is an ordinary collection round (policy ``expert``, named ``pretrain <category>``) run
by workers inside this process, so its samples are logged exactly as any worker logs them.
Everything is resumable: an interrupted pretrain finds its round and runs the episodes still
pending, and goes on training from its last saved state (``state_dir``).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from sqlalchemy import func, select
from tqdm import tqdm

from learner.datasets import DemonstrationDataset, SplitRule, demo_records
from learner.evaluation import demo_scores
from learner.fling_stage import FlingStageConfig, fling_stage
from learner.sim_eval import SimEvalConfig, evaluate, held_out_garments, model_decider, sim_garments
from learner.train import TrainConfig, TrainResult, make_fabric, train
from policy.checkpoint import checkpoint_bytes
from policy.config import get_config
from policy.ufonet import UFONet
from robot_worker.decide import ExpertDecider
from robot_worker.episode import EpisodeConfig
from robot_worker.worker import Worker, WorkerConfig
from store.blobs import BlobStore
from store.checkpoints import add_checkpoint, publish_checkpoint
from store.db import Database
from store.enums import Backend, CheckpointStatus, EpisodeStatus, GarmentCategory, RoundPolicy, RoundStatus, Split
from store.errors import Conflict, InvalidInput
from store.models import Checkpoint, CollectionRound, Episode
from store.rounds import RoundSpec, change_round, start_round

log = logging.getLogger(__name__)

ACTOR = "learner"
# until the held-out demonstration loss has not improved for 6 checks 50 steps apart, or 3,000
# steps. The loss is noisy at this learning rate: on 150 episodes it went 3.72, 8.17, 6.08, 3.98,
# 4.04 at steps 100-200, and 4 checks 25 steps apart stopped it at step 200 with 626 demonstrations
# seen not even three times (success 0 of 12, where 30 episodes trained to step 275 made 1 of 12)
STAGE1_TRAIN = TrainConfig(max_steps=3000, max_seconds=1800.0, lr=1e-3, demo_weight=1.0, feedback_weight=0.0,
                           eval_every=50, patience=6)
FINISHED = (EpisodeStatus.succeeded, EpisodeStatus.failed)


@dataclass(frozen=True)
class PretrainConfig:
    """Args:
        category: the garment category.
        config_name: the UFONet preset (``tiny`` or ``paper``).
        episodes: expert episodes to collect on the training garments (in all, over restarts).
        workers: in-process workers running them (threads; the simulator and torch release the GIL).
        train: the training loop's settings.
        split: which demonstrations are held out for the validation loss.
        fling: stage 1b, the scorer trained on flings of the logged states (``learner.fling_stage``).
        sim_eval: the evaluation on the held-out garments after training (None: skip it).
        sim_spacing: the collection's cloth grid step (m); None keeps each garment's own (~2 cm).
        max_steps: executed actions per collected episode.
        state_dir: where the resumable training state lives.
        seed: the network's initial weights and the round's episode seeds.
    """

    category: GarmentCategory
    config_name: str = "tiny"
    episodes: int = 20
    workers: int = 1
    train: TrainConfig = STAGE1_TRAIN
    split: SplitRule = field(default_factory=SplitRule)
    fling: FlingStageConfig = field(default_factory=FlingStageConfig)
    sim_eval: SimEvalConfig | None = field(default_factory=SimEvalConfig)
    sim_spacing: float | None = 0.04
    max_steps: int = 10
    state_dir: Path = Path("var/learner")
    seed: int = 0

    def __post_init__(self) -> None:
        get_config(self.config_name)  # ValueError naming the presets
        if self.episodes < 1 or self.workers < 1:
            raise ValueError(f"episodes={self.episodes} and workers={self.workers} must be >= 1")

    @property
    def round_name(self) -> str:
        return f"pretrain {self.category.value}"


def _pretrain_round(db: Database, config: PretrainConfig) -> CollectionRound | None:
    """The pretrain round still to run (resumed if paused), a new one for the episodes missing,
    or None when enough expert episodes are already collected."""
    with db.session() as session:
        rounds = list(session.scalars(select(CollectionRound).where(
            CollectionRound.name == config.round_name, CollectionRound.category == config.category,
            CollectionRound.policy == RoundPolicy.expert)))
        done = session.scalar(select(func.count(Episode.id)).where(
            Episode.round_id.in_([r.id for r in rounds]), Episode.status.in_(FINISHED))) or 0
    for collection_round in rounds:
        if collection_round.status is RoundStatus.paused:
            return change_round(db, collection_round.id, "resume", actor=ACTOR)
        if collection_round.status is RoundStatus.running:
            return collection_round
    missing = config.episodes - done
    if missing <= 0:
        return None
    garment_ids = [garment.id for garment in sim_garments(db, config.category, Split.train)]
    return start_round(db, RoundSpec(category=config.category, garment_ids=garment_ids,
                                     target_episodes=missing, backend=Backend.sim, policy=RoundPolicy.expert,
                                     name=config.round_name, seed=config.seed + done), actor=ACTOR)


def collect(db: Database, blobs: BlobStore, config: PretrainConfig) -> int:
    """Run the pretrain round's pending episodes with in-process workers; the episodes finished."""
    collection_round = _pretrain_round(db, config)
    if collection_round is None:
        return 0
    worker_config = WorkerConfig(backend=Backend.sim, round_id=collection_round.id, once=True,
                                 sim_spacing=config.sim_spacing,
                                 episode=EpisodeConfig(max_steps=config.max_steps))
    workers = [Worker(db, blobs, dataclasses.replace(worker_config, worker_id=f"pretrain-{os.getpid()}-{i}"))
               for i in range(config.workers)]
    threads = [threading.Thread(target=w.run, name=f"pretrain-worker-{i}", daemon=True) for i, w in enumerate(workers)]
    for thread in threads:
        thread.start()
    try:
        _progress(db, collection_round.id, threads)
    except KeyboardInterrupt:  # give the episodes in flight back, so a restart runs them
        for w in workers:
            w.stopping.set()
        for thread in threads:
            thread.join()
        raise
    return sum(len(w.results) for w in workers)


def _progress(db: Database, round_id: int, threads: list[threading.Thread]) -> None:
    """A progress bar over the round's finished episodes until the workers are done."""
    with db.session() as session:
        total = session.scalar(select(CollectionRound.target_episodes).where(CollectionRound.id == round_id))
    bar = tqdm(total=total, desc="expert episodes", unit="episode", disable=not os.isatty(2))
    while any(t.is_alive() for t in threads):
        for t in threads:
            t.join(timeout=1.0)
        with db.session() as session:
            finished = session.scalar(select(func.count(Episode.id)).where(
                Episode.round_id == round_id, Episode.status.in_(FINISHED))) or 0
        bar.update(finished - bar.n)
    bar.close()


def _initial_model(config: PretrainConfig) -> UFONet:
    torch.manual_seed(config.seed)
    return UFONet(get_config(config.config_name))


@dataclass
class PretrainResult:
    version: int
    train: TrainResult
    scores: dict[str, float]
    untrained_scores: dict[str, float]
    fling: dict[str, Any] | None
    sim: dict[str, Any] | None


def pretrain(db: Database, blobs: BlobStore, config: PretrainConfig) -> PretrainResult | None:
    """Collect, train, evaluate and publish version 1 of ``config.category`` (None: a stopped
    pretrain had already stored it, and it is published now)."""
    with db.session() as session:
        earlier = session.scalar(select(Checkpoint).where(Checkpoint.category == config.category)
                                 .order_by(Checkpoint.version))
    if earlier is not None and earlier.status is CheckpointStatus.candidate \
            and earlier.training_summary.get("stage") == 1:
        publish_checkpoint(db, earlier.version, actor=ACTOR)  # a pretrain killed just before publishing
        log.info("published v%d, which a stopped pretrain had stored", earlier.version)
        return None
    if earlier is not None:
        raise Conflict(f"{config.category.value} already has checkpoints (v{earlier.version}): stage 1 runs once; "
                       "`foldloop learner` fine-tunes from the current one")
    collected = collect(db, blobs, config)
    demos = demo_records(db, config.category, config.split)
    if not demos["train"]:
        raise InvalidInput(f"no {config.category.value} demonstrations to train on")
    model_config = get_config(config.config_name)
    train_set = DemonstrationDataset(demos["train"], blobs, model_config)
    # fewer than SplitRule.holdout_every episodes hold none out: then the loss is on training data, and says so
    validation = DemonstrationDataset(demos["validation"] or demos["train"], blobs, model_config, seed=0)
    log.info("stage 1 on %d demonstrations (%d held out, %d episodes collected now)", len(demos["train"]),
             len(demos["validation"]), collected)
    model = _initial_model(config)
    key = {"stage": 1, "category": config.category.value, "config": config.config_name,
           "last_demonstration": demos["train"][-1].sample_id}
    state_path = config.state_dir / f"pretrain-{config.category.value}.state"
    result = train(make_fabric(config.train), model, train_set, None, config.train, state_path=state_path,
                   state_key=key, validate=lambda m: demo_scores(m, validation)["demo_loss"])
    model = model.to("cpu").eval()
    rollouts_path = config.state_dir / f"fling-{config.category.value}.jsonl"
    fling = fling_stage(db, blobs, model, config.category, config.split, config.fling, rollouts_path)
    scores, untrained = demo_scores(model, validation), demo_scores(_initial_model(config), validation)
    sim = None
    if config.sim_eval is not None:
        sim = evaluate(model_decider(model, None), held_out_garments(db, config.category), config.sim_eval)
        sim["config"] = config.sim_eval.to_dict()
    summary = {"stage": 1, "annotation_watermark": 0, "demonstrations": len(demos["train"]),
               "held_out": {"demonstrations": len(demos["validation"])},
               "validation_on": "held-out episodes" if demos["validation"] else "training demonstrations",
               "steps": result.steps, "best_step": result.best_step, "held_out_losses": result.validation,
               "seconds": round(result.seconds, 2), "resumed_from": result.resumed_from, "losses": result.losses,
               "samples_per_second": result.samples_per_second, "train_config": config.train.to_dict(),
               "split": config.split.to_dict(), "fling_stage": fling}
    metrics: dict[str, Any] = {"scores": scores, "untrained_scores": untrained}
    if sim is not None:
        metrics["sim"] = sim
    candidate = add_checkpoint(db, blobs, checkpoint_bytes(model, {"stage": 1, "steps": result.steps}),
                               category=config.category, config_name=config.config_name,
                               training_summary=summary, validation_metrics=metrics)
    publish_checkpoint(db, candidate.version, actor=ACTOR)
    state_path.unlink(missing_ok=True)
    rollouts_path.unlink(missing_ok=True)
    log.info("stage 1 published v%d after %d steps in %.0f s: held-out demo loss %.4g (untrained %.4g)",
             candidate.version, result.steps, result.seconds, scores["demo_loss"],
             untrained["demo_loss"])
    return PretrainResult(candidate.version, result, scores, untrained, fling, sim)


def expert_baseline(db: Database, category: GarmentCategory, config: SimEvalConfig) -> dict[str, Any]:
    """The scripted expert on the same held-out garments and seeds: the score to beat."""
    return evaluate(ExpertDecider, held_out_garments(db, category), config)
