"""Stage 1b, the paper's self-supervised fling stage: candidate pairs of logged states, each
flung in the simulator, and the pair scorer trained on the rewards they gave.

A demonstration holds one executed pair per state, which teaches the scorer a value of the
state, not which of its pairs is better: stage-1 checkpoints ranked offered pairs at or below
chance. Here logged unfolding states (the expert's and the network's episodes) are flung from several pairs
(the network's own candidates, topped up with random pairs of observed points), by the
simulated annotator's ``quick`` oracle (half the solver's substeps, 72 % of a rollout's cost) or
the full ``rollout``; the scorer then regresses R_C and R_A of all of them (``learner.scorer``),
so that before anyone answers a comparison it ranks pairs of one state against each other.

Rollouts run in ``workers`` processes and are kept, one JSON line per state, in a file beside
the training state: a pretrain stopped midway keeps the states it has scored. Held-out states
(``SplitRule``) are scored too and measure the ranking: pairwise accuracy of R_CA over the pairs
of a state whose rewards differ by at least the oracle's ``ROLLOUT_EQUAL_MARGIN``.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from sqlalchemy import select
from tqdm import tqdm

from learner.datasets import CLOUD, Part, SplitRule
from learner.scorer import Outcomes, ScorerConfig, pair_inputs, train_scorer
from learner.sim_annotator import ROLLOUT_EQUAL_MARGIN
from policy import keys
from policy.policy import Policy
from policy.preprocess import sample_points
from policy.types import Observation
from policy.ufonet import UNFOLDING_ACTIONS, UFONet
from store.blobs import BlobStore
from store.db import Database
from store.enums import Backend, GarmentCategory
from store.models import CollectionRound, Episode, Garment, Sample

log = logging.getLogger(__name__)

SIM_STATE = "sim_state"


@dataclass(frozen=True)
class FlingStageConfig:
    """Args:
        states: logged unfolding states to fling from (train and held out together; 0: skip
            the stage). The newest of each part are taken in the split's proportion.
        pairs: pairs flung from each state: the network's candidates first, then random pairs.
        oracle: ``quick`` (half the substeps) or ``rollout`` (the worker's own solver).
        workers: processes flinging.
        scorer: the scorer's regression steps on the rewards.
        seed: which pairs are drawn and how the clouds are sampled.
    """

    states: int = 48
    pairs: int = 8
    oracle: Literal["quick", "rollout"] = "quick"
    workers: int = 1
    scorer: ScorerConfig = field(default_factory=lambda: ScorerConfig(steps=400))
    seed: int = 0

    def __post_init__(self) -> None:
        if self.states < 0 or self.pairs < 2 or self.workers < 1 or self.oracle not in ("quick", "rollout"):
            raise ValueError(f"invalid FlingStageConfig: states={self.states} must be >= 0, pairs={self.pairs} "
                             f">= 2, workers={self.workers} >= 1, oracle={self.oracle!r} quick or rollout")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class FlingState:
    """A logged state to fling from, with what the simulator needs to restore it."""

    sample_id: int
    part: Part
    cloud: str  # blob of the observed points
    sim_state: str  # blob of the cloth's vertices
    camera: dict[str, Any]
    template_params: dict[str, Any]
    sim_spacing: float | None
    seed: int


def fling_states(db: Database, category: GarmentCategory, rule: SplitRule) -> list[FlingState]:
    """Every unfolding step (the garment not yet smooth, where a fling is a choice) of the
    simulator's rounds of ``category`` that logged its state: the expert's, and the network's."""
    query = (
        select(Sample, Episode, Garment)
        .join(Episode, Sample.episode_id == Episode.id)
        .join(CollectionRound, Episode.round_id == CollectionRound.id)
        .join(Garment, Episode.garment_id == Garment.id)
        .where(CollectionRound.backend == Backend.sim, CollectionRound.category == category,
               Sample.action_type.in_(UNFOLDING_ACTIONS))
        .order_by(Sample.id)
    )
    with db.session() as session:
        return [FlingState(sample.id, rule.part(episode.id, garment.split), sample.blobs[CLOUD],
                           sample.blobs[SIM_STATE], sample.camera or {}, garment.template_params,
                           episode.sim_spacing, episode.seed)
                for sample, episode, garment in session.execute(query)
                if CLOUD in sample.blobs and SIM_STATE in sample.blobs and garment.template_params and sample.camera]


def chosen_states(states: list[FlingState], count: int) -> list[FlingState]:
    """The newest ``count`` states, the parts in the proportion they have (and at least one
    held-out state when there is one, so the ranking is measured)."""
    held_out = [s for s in states if s.part == "validation"]
    train = [s for s in states if s.part == "train"]
    held = min(len(held_out), max(int(bool(held_out)), round(count * len(held_out) / max(len(states), 1))))
    return held_out[len(held_out) - held:] + train[max(len(train) - (count - held), 0):]


def candidate_pairs(model: UFONet, cloud: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` pairs (count, 2, 3) of observed points: the safe pairs of the candidates the
    policy offers at inference (``Policy.predict``: grasps snapped onto the cloth) in random
    order, then random pairs of points at least the safe distance apart."""
    prediction = Policy(model).predict(Observation(cloud), seed=int(rng.integers(2**31)))
    candidates = np.asarray(prediction.candidates_xyz)
    safe = np.argwhere(np.triu(~np.asarray(prediction.unsafe), k=1))
    chosen = [candidates[pair] for pair in safe[rng.permutation(len(safe))[:count]]]
    while len(chosen) < count:
        a, b = cloud[rng.choice(len(cloud), 2, replace=False)]
        if np.linalg.norm(a - b) >= model.config.min_pair_distance:
            chosen.append(np.stack([a, b]))
    return np.stack(chosen).astype(np.float32)


def _fling_all(job: tuple[FlingState, np.ndarray, np.ndarray, str]) -> list[list[float] | None]:
    """(R_C, R_A) of each pair flung from the state (None: the rig refused it); in a worker process."""
    from learner.sim_annotator import QuickOracle, RolloutOracle, SimSample, rig_at

    state, positions, pairs, oracle = job
    rig = rig_at(state.template_params, state.sim_spacing, state.seed, state.camera, positions,
                 f"sample {state.sample_id}")
    sample = SimSample(state.sample_id, rig, positions, None)
    judge = QuickOracle(sample) if oracle == "quick" else RolloutOracle(sample)
    rewards = (judge.rewards(pair[0].astype(float), pair[1].astype(float)) for pair in pairs)
    return [None if r is None else [float(r[0]), float(r[1])] for r in rewards]


def rollouts(model: UFONet, blobs: BlobStore, states: list[FlingState], config: FlingStageConfig,
             path: Path) -> list[dict[str, Any]]:
    """The flung pairs of ``states``: those already in ``path`` (one JSON line a state), and the
    rest flung now and appended there as each state finishes."""
    done = {row["sample_id"]: row for row in _read(path)}
    todo = [s for s in states if s.sample_id not in done]
    if todo:
        rng = np.random.default_rng(config.seed)
        jobs = [(s, blobs.get_array(s.sim_state), candidate_pairs(model, blobs.get_array(s.cloud), config.pairs, rng),
                 config.oracle) for s in todo]
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as out, tqdm(total=len(jobs), desc="fling stage", unit="state",
                                          disable=not os.isatty(2)) as bar:
            for job, rewards in zip(jobs, _run(jobs, config.workers)):
                row = {"sample_id": job[0].sample_id, "part": job[0].part, "oracle": config.oracle,
                       "pairs": job[2].tolist(), "rewards": rewards}
                out.write(json.dumps(row) + "\n")
                out.flush()
                done[row["sample_id"]] = row
                bar.update(1)
    return [done[s.sample_id] for s in states]


def _run(jobs: list[tuple], workers: int) -> Iterator[list[list[float] | None]]:
    if workers == 1:
        yield from map(_fling_all, jobs)
        return
    # spawn: the simulator's numba threads and torch do not survive a fork
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        yield from pool.map(_fling_all, jobs)


def _read(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # the line a kill cut short
            continue
    return rows


def outcomes(model: UFONet, blobs: BlobStore, rows: list[dict[str, Any]], states: list[FlingState],
             seed: int) -> Outcomes:
    """The scorer's inputs at every pair that ran, with its rewards, from the network as it is."""
    cloud_of = {s.sample_id: s.cloud for s in states}
    inputs, r_c, r_a, state = [], [], [], []
    for index, row in enumerate(rows):
        ran = [i for i, reward in enumerate(row["rewards"]) if reward is not None]
        if not ran:
            continue
        cloud = blobs.get_array(cloud_of[row["sample_id"]]).astype(np.float32, copy=False)
        idx = sample_points(cloud, model.config, np.random.default_rng((seed, row["sample_id"])))
        pairs = torch.tensor(row["pairs"], dtype=torch.float32)[ran]
        inputs.append(pair_inputs(model, torch.from_numpy(cloud[idx])[None], pairs[None])[0][0])
        r_c += [row["rewards"][i][0] for i in ran]
        r_a += [row["rewards"][i][1] for i in ran]
        state += [index] * len(ran)
    if not inputs:
        empty = torch.zeros(0)
        return Outcomes(empty, empty, empty, torch.zeros(0, dtype=torch.int64))
    return Outcomes(torch.cat(inputs)[:, None], torch.tensor(r_c), torch.tensor(r_a), torch.tensor(state))


@torch.no_grad()
def ranking_accuracy(model: UFONet, data: Outcomes) -> tuple[float, int]:
    """Pairwise accuracy of R_CA over the pairs of one state whose rollouts' R_CA differ by at
    least ``ROLLOUT_EQUAL_MARGIN``, and how many such comparisons there are (NaN, 0: none)."""
    if not len(data):
        return float("nan"), 0
    beta = model.config.alignment_weight
    predicted = model.pair_scorer.score(data.inputs)[keys.R_CA][:, 0]
    truth = (1 - beta) * data.r_c + beta * data.r_a
    same = data.state[:, None] == data.state[None]
    definite = same & ((truth[:, None] - truth[None]) >= ROLLOUT_EQUAL_MARGIN)  # i better than j
    count = int(definite.sum())
    if count == 0:
        return float("nan"), 0
    right = definite & (predicted[:, None] > predicted[None])
    return float(right.sum()) / count, count


def fling_stage(db: Database, blobs: BlobStore, model: UFONet, category: GarmentCategory, rule: SplitRule,
                config: FlingStageConfig, path: Path) -> dict[str, Any] | None:
    """Fling, train the scorer on the rewards, and say how it ranks held-out states' pairs
    before and after (None: the stage is off or no state logged its simulator state)."""
    states = chosen_states(fling_states(db, category, rule), config.states)
    if config.states == 0 or not states:
        return None
    rows = rollouts(model, blobs, states, config, path)
    parts = {part: ([r for r in rows if r["part"] == part], [s for s in states if s.part == part])
             for part in ("train", "validation")}
    train_data = outcomes(model, blobs, *parts["train"], config.seed)
    held_out = outcomes(model, blobs, *parts["validation"], config.seed)
    before, comparisons = ranking_accuracy(model, held_out)
    losses = train_scorer(model, train_data, config.scorer, seed=config.seed)
    after, _ = ranking_accuracy(model, held_out)
    flung = sum(len(r["rewards"]) for r in rows)
    refused = sum(reward is None for r in rows for reward in r["rewards"])
    summary = {"states": len(rows), "held_out_states": len(parts["validation"][0]), "flings": flung,
               "refused": refused, "held_out_comparisons": comparisons, "ranking_accuracy_before": before,
               "ranking_accuracy_after": after, "losses": losses, "config": config.to_dict()}
    log.info("fling stage: %d states, %d flings (%d refused); held-out ranking accuracy %.3f -> %.3f on %d "
             "comparisons", len(rows), flung, refused, before, after, comparisons)
    return summary
