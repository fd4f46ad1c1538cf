"""The training loop's own bookkeeping."""

from __future__ import annotations

import pytest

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
