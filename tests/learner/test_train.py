"""The training loop's own bookkeeping."""

from __future__ import annotations

import pytest
import torch

from learner.datasets import DemonstrationDataset, SplitRule, demo_records
from learner.train import TrainConfig, make_fabric, train
from policy.ufonet import UFONet
from tests.learner.store_data import CATEGORY, CONFIG, make_demonstrations


def test_samples_per_second_counts_the_items_the_batches_held(db, blobs):
    """Caught: throughput counted ``batch_size`` items a step while a dataset smaller than it
    is batched whole (3 items a step here, not 8)."""
    make_demonstrations(db, blobs, episodes=1)
    demo = DemonstrationDataset(demo_records(db, CATEGORY, SplitRule(holdout_every=1000))["train"][:3], blobs, CONFIG)
    config = TrainConfig(max_steps=2, batch_size=8, save_every=0, accelerator="cpu", demo_weight=1.0)
    result = train(make_fabric(config), UFONet(CONFIG), demo, None, config)
    assert result.steps == 2
    assert result.samples_per_second * result.seconds == pytest.approx(6, rel=0.05)


def test_training_stops_once_the_held_out_loss_stops_falling_and_keeps_the_best_weights(db, blobs):
    make_demonstrations(db, blobs, episodes=1)
    demo = DemonstrationDataset(demo_records(db, CATEGORY, SplitRule(holdout_every=1000))["train"], blobs, CONFIG)
    config = TrainConfig(max_steps=100, batch_size=2, save_every=0, accelerator="cpu", eval_every=2, patience=3)
    held_out = iter([5.0, 4.0, 3.0, 3.5, 3.2, 3.9, 1.0])  # best at step 6, then three checks without a better one
    seen: dict[int, dict] = {}

    def validate(model: UFONet) -> float:
        seen[len(seen)] = {name: value.clone() for name, value in model.state_dict().items()}
        return next(held_out)

    model = UFONet(CONFIG)
    result = train(make_fabric(config), model, demo, None, config, validate=validate)
    assert result.steps == 12 and result.best_step == 6
    assert [loss for _, loss in result.validation] == [5.0, 4.0, 3.0, 3.5, 3.2, 3.9]
    best, last = seen[2], seen[5]
    weights = model.state_dict()
    assert all(torch.equal(weights[name], best[name]) for name in best)
    assert not all(torch.equal(weights[name], last[name]) for name in last)
