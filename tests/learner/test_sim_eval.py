"""The simulation evaluation is a fixed measurement: the same network on the same held-out
garments and seeds scores every episode the same, whatever the calling process did before."""

from __future__ import annotations

import pytest
import torch

from learner.sim_eval import SimEvalConfig, evaluate, model_decider
from policy.config import get_config
from policy.ufonet import UFONet
from robot_worker.sim.garment import garment_set
from tests.learner.store_data import CATEGORY


@pytest.mark.slow
def test_a_network_evaluated_twice_scores_each_episode_the_same():
    torch.manual_seed(0)
    model = UFONet(get_config("tiny"))
    garments = [(f"test-{i}", template) for i, template in enumerate(garment_set(CATEGORY, "test", 2))]
    config = SimEvalConfig(episodes=2, max_steps=3, sim_spacing=0.05)
    torch.set_num_threads(2)  # a caller on several threads, as the learning curve is after a worker ran on one
    first = evaluate(model_decider(model, 1), garments, config)["per_episode"]
    assert torch.get_num_threads() == 2  # the caller's setting is left as it was
    torch.set_num_threads(1)
    second = evaluate(model_decider(model, 1), garments, config)["per_episode"]
    assert first == second
