"""Evaluating a policy in simulation on fixed held-out garments and seeds, and rolling back a
published checkpoint that does worse there than its parent.

The episodes run through the worker's own episode loop (``robot_worker.episode.run_episode``)
on the test-split garments, with exploration off and nothing logged to the store, so an
evaluation never becomes training data. Scores: mean coverage and IoU when unfolding ended
(after the last unfolding action), and the success rate (unfolded and both folds taken).

An evaluation is a fixed measurement, so it runs in a fresh process of its own, torch on one
thread. spconv's CPU sparse convolution is not bitwise repeatable within a process: the same
input through the same network, after other inputs went through it, came out ~1e-6..1e-4
different (on one thread too; spconv issues 584 and 679), and on several threads torch's own
kernels add more. A place point micrometres off changes the cloth's chaotic fall, so the same
checkpoint on the same seeds scored coverage 0.31 in one arm of the learning curve and 0.27 in
the next. A fresh process runs the same forward passes in the same order every time.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import multiprocessing
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from sqlalchemy import select

from learner.evaluation import noise, regression
from policy.checkpoint import checkpoint_bytes, load_checkpoint
from policy.policy import Policy
from policy.ufonet import UFONet
from robot_worker.decide import Decider, ModelDecider
from robot_worker.episode import UNFOLDING, EpisodeConfig, Step, run_episode
from robot_worker.rig import Rig
from robot_worker.sim.garment import GarmentTemplate
from robot_worker.sim.rig import SimRig
from store.blobs import BlobStore
from store.checkpoints import (
    current_checkpoint,
    get_checkpoint,
    load_checkpoint_bytes,
    record_metrics,
    replace_checkpoint,
)
from store.db import Database
from store.enums import CheckpointStatus, GarmentCategory, Split
from store.errors import InvalidInput
from store.models import Garment

log = logging.getLogger(__name__)

ACTOR = "learner"
# the scores a checkpoint is compared with its parent on (SimEvalConfig.tolerance: how much lower it
# may be), each the mean of a per-episode value
SIM_SCORES = {"coverage_after_unfolding": "coverage", "iou_after_unfolding": "iou", "success_rate": "success"}


@dataclass(frozen=True)
class SimEvalConfig:
    """Args:
        episodes: how many episodes (the held-out garments in turn).
        seed: episode i runs with seed ``seed + i`` (the garment's initial state and every draw).
        max_steps: executed actions before an episode fails (the paper's 10).
        sim_spacing: the cloth grid step (m); None keeps each garment's own (~2 cm).
        tolerance: how much lower than its parent a checkpoint may score on any of
            ``SIM_SCORES`` before it is rolled back.
    """

    episodes: int = 12
    seed: int = 10_000
    max_steps: int = 10
    sim_spacing: float | None = 0.04
    tolerance: float = 0.05

    def __post_init__(self) -> None:
        if self.episodes < 1 or self.max_steps < 1 or self.tolerance < 0:
            raise ValueError(f"invalid SimEvalConfig: {self}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def sim_garments(db: Database, category: GarmentCategory, split: Split) -> list[Any]:
    """(id, name, template_params) of the simulator's garments (those with a template) of
    ``category`` in ``split``, by id; ``InvalidInput`` when there are none."""
    with db.session() as session:
        rows = session.execute(select(Garment.id, Garment.name, Garment.template_params).where(
            Garment.category == category, Garment.split == split, Garment.template_params.is_not(None))
            .order_by(Garment.id)).all()
    if not rows:
        raise InvalidInput(f"no simulated {category.value} {split.value} garments: run `foldloop sim garments`")
    return list(rows)


def held_out_garments(db: Database, category: GarmentCategory) -> list[tuple[str, GarmentTemplate]]:
    """The simulator's test-split garments of ``category`` (by id): never trained on."""
    return [(name, GarmentTemplate.from_params(params)) for _, name, params in sim_garments(db, category, Split.test)]


def evaluate(make_decider: Callable[[Rig], Decider], garments: list[tuple[str, GarmentTemplate]],
             config: SimEvalConfig) -> dict[str, Any]:
    """Run ``config.episodes`` episodes, garment ``i % len`` with seed ``seed + i``, in a fresh
    process (``make_decider`` must pickle): the same decider, garments and config give the same
    figures in every call, whatever the calling process ran before."""
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        scores = pool.apply(_episodes, (make_decider, garments, config))
    for i, (name, seed, reason) in enumerate(scores.pop("reasons")):
        log.info("sim evaluation episode %d (%s, seed %d): coverage %.3f, IoU %.3f, %s", i, name, seed,
                 scores["per_episode"]["coverage"][i], scores["per_episode"]["iou"][i], reason)
    return scores


def _episodes(make_decider: Callable[[Rig], Decider], garments: list[tuple[str, GarmentTemplate]],
              config: SimEvalConfig) -> dict[str, Any]:
    """``evaluate``'s episodes, in its process; "reasons" says how each episode ended."""
    import torch

    torch.set_num_threads(1)
    coverage, iou, success, reasons = [], [], [], []
    for i in range(config.episodes):
        name, template = garments[i % len(garments)]
        if config.sim_spacing is not None:
            template = dataclasses.replace(template, spacing=config.sim_spacing)
        rig = SimRig(template, config.seed + i)
        rig.reset()
        steps: list[Step] = []
        result = run_episode(rig, make_decider(rig), EpisodeConfig(max_steps=config.max_steps),
                             np.random.default_rng(config.seed + i), steps.append, lambda: None)
        unfolded = _after_unfolding(steps) or rig.metrics()
        coverage.append(float(unfolded.coverage))
        iou.append(float(unfolded.iou))
        success.append(bool(result.success))
        reasons.append((name, config.seed + i, result.reason))
    return {"coverage_after_unfolding": float(np.mean(coverage)), "iou_after_unfolding": float(np.mean(iou)),
            "success_rate": float(np.mean(success)), "episodes": config.episodes,
            "garments": sorted({name for name, _ in garments[: config.episodes]}), "seed": config.seed,
            "per_episode": {"coverage": coverage, "iou": iou, "success": success}, "reasons": reasons}


def _after_unfolding(steps: list[Step]) -> Any:
    """The ground truth after the last unfolding action (None if there was none)."""
    unfolding = [s for s in steps if s.decision.action.action_type in UNFOLDING and s.after is not None]
    return unfolding[-1].after if unfolding else None


def model_decider(model: UFONet | bytes, version: int | None) -> Callable[[Rig], Decider]:
    """UFONet's decisions without exploration (an evaluation takes the best action), from the
    network or its checkpoint bytes. It travels to ``evaluate``'s process as those bytes (the
    network itself does not pickle: spconv's modules hold a module)."""
    data = model if isinstance(model, bytes) else checkpoint_bytes(model)
    return functools.partial(_model_decider, data, version)


def _model_decider(data: bytes, version: int | None, _rig: Rig) -> Decider:
    return ModelDecider(_policy(data), version, exploration_rate=0.0)


@functools.lru_cache(maxsize=1)
def _policy(data: bytes) -> Policy:
    """The checkpoint's network, loaded once per evaluation process."""
    return Policy(load_checkpoint(data).model)


def evaluate_checkpoint(db: Database, blobs: BlobStore, version: int, config: SimEvalConfig) -> dict[str, Any]:
    """Evaluate checkpoint ``version`` on its category's held-out garments and record the scores
    on the checkpoint (``validation_metrics["sim"]``) with an audit event, in one transaction."""
    category = get_checkpoint(db, version).category
    data = load_checkpoint_bytes(db, blobs, version)
    scores = {**evaluate(model_decider(data, version), held_out_garments(db, category), config),
              "config": config.to_dict()}
    record_metrics(db, version, "sim", scores, actor=ACTOR, **{name: scores[name] for name in SIM_SCORES})
    log.info("checkpoint v%d in simulation: %s", version, ", ".join(f"{n} {scores[n]:.3f}" for n in SIM_SCORES))
    return scores


def _sim_scores(db: Database, blobs: BlobStore, version: int, config: SimEvalConfig) -> dict[str, Any]:
    """The recorded evaluation of ``version`` under this config, evaluating it if there is none."""
    recorded = (get_checkpoint(db, version).validation_metrics or {}).get("sim")
    if recorded is not None and recorded.get("config") == config.to_dict():
        return recorded
    return evaluate_checkpoint(db, blobs, version, config)


def worse_by(child: dict[str, Any], parent: dict[str, Any], tolerance: float) -> list[str]:
    """The scores on which ``child`` is lower than ``parent`` by more than ``tolerance`` (or NaN),
    by the gate's own rule (``learner.evaluation.regression``). Both ran the same episodes, so the
    tolerance is at least the paired difference's own noise: on 12 episodes a success rate moves
    by 1/12 when one fold lands differently, and that is no reason to roll back."""
    reasons = []
    for name, per_episode in SIM_SCORES.items():
        allowed = max(tolerance, noise(_differences(child, parent, per_episode)))
        reason = regression(name, child[name], parent[name], higher_is_better=True, allowed=allowed,
                            against="parent")
        if reason is not None:
            reasons.append(reason)
    return reasons


def _differences(child: dict[str, Any], parent: dict[str, Any], per_episode: str) -> list[float]:
    """Episode-by-episode child - parent of one score (empty when the two did not run the same episodes)."""
    mine = (child.get("per_episode") or {}).get(per_episode)
    theirs = (parent.get("per_episode") or {}).get(per_episode)
    if mine is None or theirs is None or len(mine) != len(theirs) or child.get("seed") != parent.get("seed"):
        return []
    return [float(a) - float(b) for a, b in zip(mine, theirs)]


def check_current(db: Database, blobs: BlobStore, category: GarmentCategory, config: SimEvalConfig) -> int | None:
    """Evaluate the current checkpoint and its parent (once each); if the current one is worse
    than its parent by more than the tolerance, make the parent current again and retire the
    worse one, with an audit event saying why. The version rolled back to, or None."""
    current = current_checkpoint(db, category)
    if current is None:
        return None
    child = _sim_scores(db, blobs, current.version, config)
    parent_version = current.parent_version
    if parent_version is None:
        return None
    if get_checkpoint(db, parent_version).status is not CheckpointStatus.published:
        return None  # a retired or rejected parent is no place to go back to
    reasons = worse_by(child, _sim_scores(db, blobs, parent_version, config), config.tolerance)
    if not reasons:
        return None
    replace_checkpoint(db, current.version, parent_version, actor=ACTOR, reasons=reasons)
    log.warning("checkpoint v%d rolled back to v%d: worse in simulation (%s)", current.version, parent_version,
                "; ".join(reasons))
    return parent_version
