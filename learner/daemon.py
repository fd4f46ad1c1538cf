"""Stage 2: the learner daemon. It watches the store, fine-tunes the current checkpoint on the
hybrid loss once enough new annotations have arrived (or an operator asked), gates the
candidate on held-out data and publishes or rejects it by itself; between trainings it
evaluates published checkpoints in simulation and rolls back one that is worse than its parent.

Crash safety, in the store's own terms: a checkpoint is a blob first, then one candidate row
that already carries the gate's decision, then one transaction that publishes or rejects it;
workers only ever see the current pointer. A learner killed while training leaves no row, only
its resumable training state (``state_dir``), and goes on from it; one killed between the
candidate row and the decision finishes that decision when it restarts (``finish_pending``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lightning_fabric import Fabric
from sqlalchemy import func, select

from learner.datasets import (
    DemonstrationDataset,
    FeedbackDataset,
    SplitRule,
    demo_records,
    feedback_records,
)
from learner.evaluation import GateTolerance, Units, gate, paired_noise, summary, validation_scores
from learner.scorer import ScorerConfig, comparisons, train_scorer
from learner.train import TrainConfig, TrainResult, make_fabric, train
from policy.checkpoint import checkpoint_bytes, load_checkpoint
from store.blobs import BlobStore
from store.checkpoints import (
    TRAIN_NOW,
    add_checkpoint,
    current_checkpoint,
    load_checkpoint_bytes,
    publish_checkpoint,
    reject_checkpoint,
)
from store.db import Database
from store.enums import CheckpointStatus, GarmentCategory
from store.errors import FoldLoopError
from store.models import Annotation, AuditEvent, Checkpoint, CollectionRound, Episode, Sample

log = logging.getLogger(__name__)

ACTOR = "learner"
# the fine-tuning defaults: demonstrations weigh less, so folding is kept, not relearnt, and do
# not train the pair scorer (HybridWeights says why); at most 15 s of hybrid steps, as the scorer
# pass (learner.scorer) does the ranking's hundreds of steps, so that an answer reaches the
# workers within ~30 s of the last one needed (bench.feedback_latency: 22 s at load 7)
STAGE2_TRAIN = TrainConfig(max_steps=60, max_seconds=15.0, demo_weight=0.1, feedback_weight=1.0, lr=3e-4,
                           demo_terms={"reward_c": 0.0, "reward_a": 0.0})


@dataclass(frozen=True)
class LearnerConfig:
    """Args:
        category: the garment category this learner trains.
        min_new: annotations since the current checkpoint's watermark that start a training.
        train: the training loop's settings.
        scorer: the scorer pass after the hybrid steps (``learner.scorer``).
        tolerance: the validation gate's.
        split: which data is held out (recorded in every checkpoint).
        state_dir: where the resumable training state lives (one file per category).
        poll_seconds: how often the daemon looks at the store when idle.
    """

    category: GarmentCategory
    min_new: int = 20
    train: TrainConfig = STAGE2_TRAIN
    scorer: ScorerConfig = field(default_factory=ScorerConfig)
    tolerance: GateTolerance = field(default_factory=GateTolerance)
    split: SplitRule = field(default_factory=SplitRule)
    state_dir: Path = Path("var/learner")
    poll_seconds: float = 10.0

    def __post_init__(self) -> None:
        if self.min_new < 1 or not self.poll_seconds > 0:
            raise ValueError(f"min_new={self.min_new} must be >= 1 and poll_seconds={self.poll_seconds} > 0")

    @property
    def state_path(self) -> Path:
        return self.state_dir / f"train-{self.category.value}.state"


@dataclass
class Outcome:
    """One training's result: the candidate's version, whether it was published, why not, and
    where the time went (data loading, training steps, validation, publishing)."""

    version: int
    published: bool
    reasons: list[str]
    seconds: dict[str, float]
    train: TrainResult


def latest_annotation(db: Database, category: GarmentCategory) -> int:
    """The newest annotation id on a sample of ``category`` (0 when none)."""
    with db.session() as session:
        return session.scalar(_annotations(category, 0, func.max(Annotation.id))) or 0


def new_annotations(db: Database, category: GarmentCategory, watermark: int) -> int:
    """How many annotations of ``category`` samples are newer than ``watermark``."""
    with db.session() as session:
        return session.scalar(_annotations(category, watermark, func.count(Annotation.id))) or 0


def _annotations(category: GarmentCategory, after: int, column: Any) -> Any:
    return (select(column).join(Sample, Annotation.sample_id == Sample.id)
            .join(Episode, Sample.episode_id == Episode.id)
            .join(CollectionRound, Episode.round_id == CollectionRound.id)
            .where(CollectionRound.category == category, Annotation.id > after))


def _train_requested(db: Database, category: GarmentCategory, since: Any) -> bool:
    """Whether an operator pressed "train now" for ``category`` after ``since``."""
    with db.session() as session:
        events = session.scalars(select(AuditEvent.details).where(AuditEvent.action == TRAIN_NOW,
                                                                  AuditEvent.at > since))
        return any(details.get("category") == category.value for details in events)


def watermark_of(checkpoint: Checkpoint) -> int:
    return int((checkpoint.training_summary or {}).get("annotation_watermark", 0))


def tried_watermark(db: Database, category: GarmentCategory) -> tuple[int, int | None]:
    """The newest annotation any checkpoint of ``category`` was trained up to, published,
    rejected or rolled back alike, and that checkpoint's version (0, None: none yet)."""
    with db.session() as session:
        checkpoints = session.scalars(select(Checkpoint).where(Checkpoint.category == category)).all()
    tried = max(checkpoints, key=lambda c: (watermark_of(c), c.version), default=None)
    return (0, None) if tried is None else (watermark_of(tried), tried.version)


def due(db: Database, config: LearnerConfig) -> str | None:
    """Why a training should start now (None: not yet). Annotations count as new only past the
    data of the newest training, whatever became of it: a rejected or rolled-back candidate
    retrained from the same data would only be rejected again (the daemon used to train one
    after another, each on "14 new annotations since v1", and never got to its simulation check)."""
    current = current_checkpoint(db, config.category)
    if current is None:
        return None
    watermark, version = tried_watermark(db, config.category)
    fresh = new_annotations(db, config.category, max(watermark, watermark_of(current)))
    if fresh >= config.min_new:
        since = f"v{current.version}" if version in (None, current.version) else f"v{version}'s data"
        return f"{fresh} new annotations since {since} (min {config.min_new})"
    if _train_requested(db, config.category, _last_training(db, config.category, current)):
        return f"train now requested ({fresh} new annotations since v{current.version})"
    return None


def _last_training(db: Database, category: GarmentCategory, current: Checkpoint) -> Any:
    """When the newest candidate of ``category`` was made (a request before it is answered)."""
    with db.session() as session:
        return session.scalar(select(func.max(Checkpoint.created_at)).where(Checkpoint.category == category)) \
            or current.created_at


def finish_pending(db: Database, category: GarmentCategory) -> list[int]:
    """Carry out the gate decisions of candidates a killed learner left behind (the row
    written, the decision not yet applied). The versions finished."""
    with db.session() as session:
        pending = list(session.scalars(select(Checkpoint).where(
            Checkpoint.category == category, Checkpoint.status == CheckpointStatus.candidate)
            .order_by(Checkpoint.version)))
    finished = []
    for checkpoint in pending:
        decision = (checkpoint.validation_metrics or {}).get("gate")
        if decision is None:
            continue  # not the learner's: an operator's candidate waits for the operator
        _apply(db, checkpoint.version, decision["reasons"])
        finished.append(checkpoint.version)
    return finished


def _apply(db: Database, version: int, reasons: list[str]) -> bool:
    if reasons:
        reject_checkpoint(db, version, actor=ACTOR, reason="; ".join(reasons))
        log.info("checkpoint v%d rejected: %s", version, "; ".join(reasons))
        return False
    publish_checkpoint(db, version, actor=ACTOR)
    return True


def _planned_watermark(path: Path, parent: int, fresh: int) -> int:
    """The data watermark a resumed training used (so it goes on with the same data), else ``fresh``."""
    if not path.is_file():
        return fresh
    key = torch.load(path, map_location="cpu", weights_only=False).get("key", {})
    return int(key["watermark"]) if key.get("parent") == parent else fresh


def train_once(db: Database, blobs: BlobStore, config: LearnerConfig, fabric: Fabric | None = None,
               *, train_config: TrainConfig | None = None) -> Outcome | None:
    """Fine-tune the current checkpoint on everything up to the newest annotation, gate the
    candidate against the current one on the same held-out data, and publish or reject it."""
    settings = train_config or config.train
    fabric = fabric or make_fabric(settings)
    current = current_checkpoint(db, config.category)
    if current is None:
        log.info("no published %s checkpoint yet: run `foldloop pretrain` first", config.category.value)
        return None
    started = time.monotonic()
    watermark = _planned_watermark(config.state_path, current.version, latest_annotation(db, config.category))
    parent = load_checkpoint_bytes(db, blobs, current.version)
    model = load_checkpoint(parent).model.train()
    demos = demo_records(db, config.category, config.split)
    feedback = feedback_records(db, config.category, config.split, up_to_annotation=watermark)
    datasets = {part: (DemonstrationDataset(demos[part], blobs, model.config, seed=None if part == "train" else 0),
                       FeedbackDataset(feedback[part], blobs, model.config, seed=None if part == "train" else 0))
                for part in ("train", "validation")}
    seconds = {"data": time.monotonic() - started}
    result = train(fabric, model, *datasets["train"], settings, state_path=config.state_path,
                   state_key={"parent": current.version, "watermark": watermark})
    seconds["train"] = result.seconds
    seconds["data"] += result.data_seconds
    if not fabric.is_global_zero:
        return None  # rank 0 validates and publishes
    mark = time.monotonic()
    model = model.to("cpu").eval()
    data = comparisons(model, datasets["train"][1], settings.recency_half_life, config.scorer.max_items,
                       seed=settings.seed)
    scorer_losses = train_scorer(model, data, config.scorer, seed=settings.seed)
    seconds["scorer"] = time.monotonic() - mark
    mark = time.monotonic()
    units: tuple[Units, Units] = ({}, {})
    scores = validation_scores(model, *datasets["validation"], demo_terms=settings.demo_terms, units=units[0])
    parent_scores = validation_scores(load_checkpoint(parent).model, *datasets["validation"],
                                      demo_terms=settings.demo_terms, units=units[1])
    noise = paired_noise(*units)
    reasons = gate(scores, parent_scores, config.tolerance, noise)
    seconds["validation"] = time.monotonic() - mark
    mark = time.monotonic()
    training_summary = {
        "stage": 2, "parent": current.version, "annotation_watermark": watermark,
        "demonstrations": len(demos["train"]), "annotations": len(feedback["train"]),
        "steps": result.steps, "seconds": round(result.seconds, 2), "resumed_from": result.resumed_from,
        "losses": {**result.losses, **scorer_losses}, "scorer": config.scorer.to_dict(),
        "samples_per_second": result.samples_per_second,
        "train_config": settings.to_dict(), "split": config.split.to_dict(),
        "held_out": {"demonstrations": len(demos["validation"]), "annotations": len(feedback["validation"])},
    }
    metrics = {"scores": scores, "parent_scores": parent_scores,
               "gate": {"decision": "reject" if reasons else "publish", "reasons": reasons,
                        "tolerance": config.tolerance.to_dict(), "noise": noise}}
    data = checkpoint_bytes(model, {"parent": current.version, "annotation_watermark": watermark,
                                    "steps": result.steps})
    candidate = add_checkpoint(db, blobs, data, category=config.category, config_name=current.config_name,
                               parent_version=current.version, training_summary=training_summary,
                               validation_metrics=metrics)
    published = _apply(db, candidate.version, reasons)
    config.state_path.unlink(missing_ok=True)
    seconds["publish"] = time.monotonic() - mark
    log.info("checkpoint v%d (parent v%d, %d steps, %d annotations up to id %d) %s: %s", candidate.version,
             current.version, result.steps, len(feedback["train"]), watermark,
             "published" if published else "rejected", summary(scores))
    return Outcome(candidate.version, published, reasons, seconds, result)


def run(db: Database, blobs: BlobStore, config: LearnerConfig, *, once: bool = False,
        evaluate: Callable[[], Any] | None = None) -> None:
    """The daemon loop: finish what a killed learner left, then train whenever ``due``; between
    trainings call ``evaluate()`` (the simulation evaluation and rollback), if given. A training
    or evaluation the data cannot support (no demonstrations nor training feedback, no test
    garments) is logged and tried again at the next look, not fatal."""
    fabric = make_fabric(config.train)
    if fabric.world_size > 1:
        fabric.launch()
    if fabric.is_global_zero:
        for version in finish_pending(db, config.category):
            log.info("finished the gate decision of checkpoint v%d left by a stopped learner", version)
        current = current_checkpoint(db, config.category)
        if current is None:
            log.info("waiting for a published %s checkpoint (`foldloop pretrain`)", config.category.value)
        else:
            log.info("learner for %s: current v%d, %d new annotations since it (trains at %d)",
                     config.category.value, current.version,
                     new_annotations(db, config.category, watermark_of(current)), config.min_new)
    while True:
        reason = fabric.broadcast(due(db, config) if fabric.is_global_zero else None)
        try:
            if reason is not None:
                log.info("training %s: %s", config.category.value, reason)
                train_once(db, blobs, config, fabric)
            elif evaluate is not None and fabric.is_global_zero:
                evaluate()
        except (FoldLoopError, ValueError) as error:
            log.error("learner for %s: %s; trying again in %g s", config.category.value, error, config.poll_seconds)
        if once:
            return
        time.sleep(config.poll_seconds)
