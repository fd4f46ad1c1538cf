"""Hand-made store contents for the learner's tests: expert (demonstration) episodes and annotated
samples, logged through ``store.samples.log_sample`` exactly as contract 3 of the team sheet says a
worker logs them, on a flat shirt-shaped cloud with a made-up but consistent ground-truth NOCS."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from factories import prediction, tshirt_cloud

from learner.evaluation import GateTolerance
from learner.train import TrainConfig
from policy.checkpoint import checkpoint_bytes
from policy.config import TINY
from policy.ufonet import UFONet
from store.blobs import BlobStore
from store.checkpoints import add_checkpoint, publish_checkpoint
from store.db import Database
from store.enums import ActionType, AnnotationAction, Backend, GarmentCategory, RoundPolicy, Split
from store.models import Annotation, Episode, Garment, Sample
from store.rounds import RoundSpec, claim_next_episode, start_round
from store.samples import SampleFields, log_sample

# the tiny preset on fewer points, so a forward/backward pass takes tens of milliseconds
CONFIG = dataclasses.replace(TINY, num_points=512, num_presample=3000, min_points=100, attention_keys=128)
CATEGORY = GarmentCategory.long_sleeve
CLOUD_POINTS = 3000


def add_garment(db: Database, name: str, split: Split) -> Garment:
    with db.transaction() as session:
        garment = Garment(name=name, category=CATEGORY, split=split, width_m=0.7, length_m=0.75)
        session.add(garment)
    return garment


def shirt_nocs(xyz: np.ndarray) -> np.ndarray:
    """A consistent ground truth: NOCS x, y from the cloud's extent, front layer (z = 1)."""
    lo, hi = np.array([-0.55, -0.35]), np.array([0.55, 0.30])
    xy = (xyz[:, :2] - lo) / (hi - lo)
    return np.column_stack([1.0 - xy[:, 0], xy[:, 1], np.ones(len(xyz))]).astype(np.float32)


def metrics(canonicalisation: float, alignment: float, coverage: float) -> dict:
    return {"coverage": coverage, "iou": coverage - 0.1, "canonicalisation": canonicalisation,
            "alignment": alignment, "fold1": False, "fold2": False}


def start_episodes(db: Database, garments: Sequence[Garment], episodes: int, policy: RoundPolicy) -> list[Episode]:
    start_round(db, RoundSpec(category=CATEGORY, garment_ids=[g.id for g in garments], target_episodes=episodes,
                              backend=Backend.sim, policy=policy, seed=1), actor="test")
    claimed = [claim_next_episode(db, "sim-test") for _ in range(episodes)]
    assert all(claimed)
    return claimed  # type: ignore[return-value]


# what the expert does at each step of a hand-made episode: fling twice, then fold1, fold2
EXPERT_STEPS = (ActionType.fling, ActionType.fling, ActionType.fold1, ActionType.fold2)
# coverage before each step, as the simulator's expert sees it: crumpled, less so, smooth (so
# it folds), sleeves folded onto the body; and after the last step, folded in half
EXPERT_COVERAGE = (0.45, 0.65, 0.9, 0.7, 0.4)


def log_expert_episode(db: Database, blobs: BlobStore, episode: Episode, rng: np.random.Generator) -> list[Sample]:
    """Steps of an expert episode: flings on the shoulders (R_C > 0), then the two folds."""
    samples = []
    canon = 0.6
    for step, action in enumerate(EXPERT_STEPS):
        xyz, rgb = tshirt_cloud(rng, CLOUD_POINTS)
        nocs = shirt_nocs(xyz)
        shoulders = xyz[[np.argmin(np.abs(nocs[:, 0] - x) + np.abs(nocs[:, 1] - 0.9)) for x in (0.8, 0.2)]]
        if action is ActionType.fling:
            points = shoulders.tolist()
        else:  # left pick, right pick, left place, right place
            points = np.concatenate([shoulders, shoulders - [0.0, 0.3, 0.0]]).tolist()
        samples.append(log_sample(db, blobs, episode.id, step, {
            "xyz": xyz, "rgb": rgb, "nocs": nocs, "vertex": np.arange(len(xyz), dtype=np.int32),
        }, SampleFields(action_type=action, action_points=points,
                        metrics_before=metrics(canon, 0.3, EXPERT_COVERAGE[step]),
                        metrics_after=metrics(canon - 0.1, 0.25, EXPERT_COVERAGE[step + 1]))))
        canon -= 0.1
    return samples


def log_policy_sample(db: Database, blobs: BlobStore, episode: Episode, step: int,
                      rng: np.random.Generator) -> Sample:
    """A step of a UFONet round, with its logged prediction (K = 8 candidates)."""
    xyz, rgb = tshirt_cloud(rng, CLOUD_POINTS)
    predicted = prediction(xyz, rng)
    i, j = predicted["best_pair"]
    return log_sample(db, blobs, episode.id, step, {"xyz": xyz, "rgb": rgb}, SampleFields(
        prediction=predicted, action_type=ActionType.fling,
        action_points=[predicted["candidates_xyz"][i], predicted["candidates_xyz"][j]]))


def pair(prediction_dict: dict, i: int, j: int) -> dict:
    c = prediction_dict["candidates_xyz"]
    return {"xyz": [c[i], c[j]], "candidates": [i, j]}


def annotate(db: Database, sample: Sample, user_id: int, labels: Sequence[str], *,
             action: AnnotationAction = AnnotationAction.fling, best_vs_all: bool = False,
             points: list | None = None) -> Annotation:
    """An annotation row as the web app stores it: ranking comparisons on candidate pairs
    (0,1) vs (2,3), (0,2) vs (1,3), ...; with ``best_vs_all`` the annotator's pair expanded into
    "first better" comparisons against every other candidate pair, as the app derives them."""
    pred = sample.prediction
    own = points if points is not None else [pred["candidates_xyz"][0], pred["candidates_xyz"][1]]
    comparisons = [{"first": pair(pred, 0, n + 1), "second": pair(pred, n + 2, n + 3), "label": label,
                    "shown_first": "first", "source": "ranking"} for n, label in enumerate(labels)]
    if best_vs_all:
        comparisons += [{"first": {"xyz": own, "candidates": None}, "second": pair(pred, i, j),
                         "label": "first_better", "shown_first": "first", "source": "best_vs_all"}
                        for i in range(8) for j in range(i + 1, 8)]
    with db.transaction() as session:
        row = Annotation(sample_id=sample.id, user_id=user_id, action=action,
                         action_points=own if action is AnnotationAction.fling else (points or []),
                         comparisons=comparisons, best_vs_all=best_vs_all if action is AnnotationAction.fling else None,
                         idempotency_key=f"k-{sample.id}-{user_id}-{len(labels)}-{rng_key()}")
        session.add(row)
    return row


_counter = iter(range(10**9))


def rng_key() -> int:
    return next(_counter)


def make_demonstrations(db: Database, blobs: BlobStore, episodes: int = 5, seed: int = 0) -> list[Episode]:
    """``episodes`` expert episodes alternating between a train and a test garment."""
    rng = np.random.default_rng(seed)
    train, test = add_garment(db, f"ls-train-{seed}", Split.train), add_garment(db, f"ls-test-{seed}", Split.test)
    made = start_episodes(db, [train, test], episodes, RoundPolicy.expert)
    for episode in made:
        log_expert_episode(db, blobs, episode, rng)
    return made


def make_feedback(db: Database, blobs: BlobStore, annotator: int, samples: int = 6, seed: int = 1,
                  episodes: int = 1) -> list[Sample]:
    """``samples`` UFONet steps per episode on a train garment, each annotated by ``annotator``
    (fling on its candidates 0 and 1, two ranking comparisons, best-vs-all yes)."""
    rng = np.random.default_rng(seed)
    garment = add_garment(db, f"ls-fb-{seed}", Split.train)
    logged = []
    for episode in start_episodes(db, [garment], episodes, RoundPolicy.checkpoint):
        for step in range(samples):
            sample = log_policy_sample(db, blobs, episode, step, rng)
            annotate(db, sample, annotator, ["first_better", "second_better"], best_vs_all=True)
            logged.append(sample)
    return logged


def publish_untrained(db: Database, blobs: BlobStore, seed: int = 0) -> int:
    """Version 1: an untrained tiny UFONet, published, watermark 0 (as if stage 1 had run)."""
    torch.manual_seed(seed)
    checkpoint = add_checkpoint(db, blobs, checkpoint_bytes(UFONet(CONFIG)), category=CATEGORY, config_name="tiny",
                                training_summary={"stage": 1, "annotation_watermark": 0})
    publish_checkpoint(db, checkpoint.version, actor="test")
    return checkpoint.version


# short stage-2 training for the daemon's tests: state saved every 2 steps
KILL_TRAIN = TrainConfig(
    max_steps=5, batch_size=2, save_every=2, lr=3e-4, demo_weight=0.1, accelerator="cpu")
# a gate that passes any finite candidate: tests that measure or kill an update are not about the gate
LENIENT = GateTolerance(accuracy=1.0, demo_loss_fraction=100.0)


def register_sim_garments(db: Database, per_split: int = 1) -> list[Garment]:
    """The simulator's seeded garments of CATEGORY, as ``foldloop sim garments`` registers them."""
    from robot_worker.sim.garment import garment_set

    garments = []
    with db.transaction() as session:
        for split in Split:
            for index, template in enumerate(garment_set(CATEGORY, split, per_split)):
                garment = Garment(name=f"sim-{split.value}-{index}", category=CATEGORY, split=split, width_m=0.7,
                                  length_m=0.8, template_params=template.params)
                session.add(garment)
                garments.append(garment)
    return garments


def run_python(args: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    """``python ARGS`` from the repository root on one torch thread, in its own process group,
    which is killed whole on timeout (torchrun's ranks too, not only the launcher)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([".", "tests"])}
    process = subprocess.Popen([sys.executable, *args], env=env, cwd=Path(__file__).parents[2], text=True,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        out, err = process.communicate()
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def grasp_width(pair: Sequence[Sequence[float]]) -> float:
    """The known rule the ranking tests teach: a pair held wider apart across the table (x) is
    the better fling, as the keypoint oracle's width across the garment says."""
    return abs(float(pair[0][0]) - float(pair[1][0]))


WIDTH_EQUAL_M = 0.03  # pairs within 3 cm of each other's width are "equal"


def width_label(first: Sequence[Sequence[float]], second: Sequence[Sequence[float]]) -> str:
    difference = grasp_width(first) - grasp_width(second)
    if abs(difference) < WIDTH_EQUAL_M:
        return "equal"
    return "first_better" if difference > 0 else "second_better"


def make_ranked_feedback(db: Database, blobs: BlobStore, annotator: int, episodes: int, samples: int,
                         seed: int = 2) -> list[Annotation]:
    """``episodes`` UFONet episodes of ``samples`` fling steps on a train garment, each answered
    with the comparisons the annotate page asks (``store.questions.questions_for``) labelled by
    ``width_label``: labels the scorer can learn, on held-out episodes too."""
    from store.questions import questions_for

    def ranked(sample: Sample, _xyz: np.ndarray) -> dict:
        comparisons = [{"first": q["first"], "second": q["second"],
                        "label": width_label(q["first"]["xyz"], q["second"]["xyz"]),
                        "shown_first": q["shown_first"], "source": "ranking"}
                       for q in questions_for(sample.prediction, seed=sample.id)]
        candidates = sample.prediction["candidates_xyz"]
        widest = max(((a, b) for a in candidates for b in candidates), key=grasp_width)
        return {"action": AnnotationAction.fling, "action_points": [list(widest[0]), list(widest[1])],
                "comparisons": comparisons, "best_vs_all": False}

    return _answered(db, blobs, annotator, episodes, samples, seed, "ranked", ranked)


def _answered(db: Database, blobs: BlobStore, annotator: int, episodes: int, samples: int, seed: int, name: str,
              answer: Callable[[Sample, np.ndarray], dict]) -> list[Annotation]:
    """UFONet steps on a train garment of their own, each answered by ``annotator`` with the
    annotation fields ``answer(sample, its cloud)`` gives."""
    rng = np.random.default_rng(seed)
    garment = add_garment(db, f"ls-{name}-{seed}", Split.train)
    rows = []
    for episode in start_episodes(db, [garment], episodes, RoundPolicy.checkpoint):
        for step in range(samples):
            sample = log_policy_sample(db, blobs, episode, step, rng)
            fields = answer(sample, blobs.get_array(sample.blobs["xyz"]))
            with db.transaction() as session:
                row = Annotation(sample_id=sample.id, user_id=annotator, idempotency_key=f"{name}-{sample.id}-{rng_key()}",
                                 **fields)
                session.add(row)
            rows.append(row)
    return rows


def fold_points(xyz: np.ndarray) -> list[list[float]]:
    """The known rule the fold-feedback test teaches: pick the two sleeve ends (the cloud's
    extremes across the table) and lay them 25 cm in towards the middle; left pick, right pick,
    left place, right place, as the store orders them."""
    left, right = xyz[np.argmax(xyz[:, 0])], xyz[np.argmin(xyz[:, 0])]
    inward = np.array([0.25, 0.0, 0.0], np.float32)
    return [p.tolist() for p in (left, right, left - inward, right + inward)]


def make_fold_feedback(db: Database, blobs: BlobStore, annotator: int, episodes: int, samples: int,
                       seed: int = 3) -> list[Annotation]:
    """UFONet steps of smooth shirts, each answered "fold1" with ``fold_points`` of its cloud."""
    return _answered(db, blobs, annotator, episodes, samples, seed, "folds",
                     lambda _sample, xyz: {"action": AnnotationAction.fold1, "action_points": fold_points(xyz),
                                           "comparisons": []})
