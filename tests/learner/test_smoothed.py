"""The smoothed classifier after a short stage-1 training on expert episodes: a crumpled shirt
is below the threshold (the policy flings), a flat one above it (the policy folds).

The episodes are the simulator expert's as the store logs them (fling, fling, fold1, fold2,
done, with the coverage before each step), on hand-made clouds: crumpled and folded shirts
are compact heaps, a smooth one lies flat and wide. Labelled by the action (fold2 and done as
smoothed) a compact heap was smoothed as often as not; with the smoothed BCE at the authors'
classification weight (0.1) this training scored crumpled 0.42 and flat 0.43."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import tshirt_cloud

from learner.datasets import DemonstrationDataset, SplitRule, demo_records
from learner.train import TrainConfig, make_fabric, train
from policy.policy import Policy
from policy.types import Observation
from policy.ufonet import UNFOLDING_ACTIONS, UFONet
from store.enums import ActionType, RoundPolicy, Split
from store.samples import SampleFields, log_sample
from tests.learner.store_data import CATEGORY, CLOUD_POINTS, CONFIG, add_garment, metrics, shirt_nocs, start_episodes

# (action, coverage before it, the garment's shape) of each step of an expert episode
EPISODE = ((ActionType.fling, 0.4, "crumpled"), (ActionType.fling, 0.6, "crumpled"), (ActionType.fold1, 0.95, "flat"),
           (ActionType.fold2, 0.7, "folded"), (ActionType.done, 0.4, "folded"))
POINTS = {ActionType.fling: 2, ActionType.fold1: 4, ActionType.fold2: 4, ActionType.done: 0}  # points per action


def shirt(shape: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A flat shirt, or one gathered into a heap (crumpled: up to 8 cm high; folded: layers)."""
    xyz, rgb = tshirt_cloud(rng, CLOUD_POINTS)
    if shape != "flat":
        xyz[:, :2] = xyz[:, :2] * (0.45 if shape == "crumpled" else 0.55) + rng.uniform(-0.05, 0.05, 2)
        xyz[:, 2] = rng.uniform(0.0, 0.08 if shape == "crumpled" else 0.03, len(xyz))
    return xyz, rgb


@pytest.mark.slow
def test_after_stage_1_a_crumpled_shirt_is_flung_and_a_flat_one_folded(db, blobs):
    rng = np.random.default_rng(0)
    garment = add_garment(db, "ls-train", Split.train)
    for episode in start_episodes(db, [garment], 4, RoundPolicy.expert):
        for step, (action, coverage, shape) in enumerate(EPISODE):
            xyz, rgb = shirt(shape, rng)
            points = xyz[:POINTS[action]].tolist()
            log_sample(db, blobs, episode.id, step, {"xyz": xyz, "rgb": rgb, "nocs": shirt_nocs(xyz)},
                       SampleFields(action_type=action, action_points=points, metrics_before=metrics(0.5, 0.3, coverage)))
    records = demo_records(db, CATEGORY, SplitRule(holdout_every=100))["train"]
    assert [r.smoothed for r in records[:5]] == [False, False, True, False, False]
    torch.manual_seed(0)
    model = UFONet(CONFIG)
    settings = TrainConfig(max_steps=90, batch_size=8, lr=1e-3, feedback_weight=0.0, save_every=0, accelerator="cpu")
    train(make_fabric(settings), model, DemonstrationDataset(records, blobs, CONFIG), None, settings)
    policy = Policy(model.eval())
    threshold = CONFIG.smoothed_threshold
    for seed in range(3):  # shirts the training never saw
        crumpled = policy.predict(Observation(*shirt("crumpled", np.random.default_rng(100 + seed))), seed=seed)
        flat = policy.predict(Observation(*shirt("flat", np.random.default_rng(200 + seed))), seed=seed)
        assert crumpled.smoothed_score < threshold < flat.smoothed_score, (crumpled.smoothed_score, flat.smoothed_score)
        assert not crumpled.is_smoothed and ActionType(crumpled.action_type) in UNFOLDING_ACTIONS
        assert flat.is_smoothed
