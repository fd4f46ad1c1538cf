import dataclasses

import numpy as np
import pytest
import torch

from learner.losses import ACTION_CODES, ufonet_losses
from policy import keys
from policy.config import TINY
from policy.preprocess import sample_points
from policy.ufonet import UFONet
from store.enums import ActionType


@pytest.mark.slow
def test_tiny_config_overfits_a_handful_of_samples(make_garment):
    """Demonstration losses on 3 fixed samples fall by an order of magnitude within 90 steps (usually 40-60)."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(TINY, num_points=600, min_points=150, attention_keys=150)
    xyz, nocs, fling, fling_nocs = [], [], [], []
    for seed in range(3):
        c, n = make_garment(seed, points=5000)
        idx = sample_points(c, cfg, rng=seed)
        xyz.append(c[idx]), nocs.append(n[idx])
        pick = idx[:2]  # two fixed points of the cloud as the human's fling pair
        fling.append(c[pick]), fling_nocs.append(n[pick])
    batch = {keys.XYZ: torch.from_numpy(np.stack(xyz))}
    targets = {
        keys.NOCS_TARGET: torch.from_numpy(np.stack(nocs)),
        keys.FLING_XYZ: torch.from_numpy(np.stack(fling)), keys.FLING_NOCS: torch.from_numpy(np.stack(fling_nocs)),
        keys.ACTION: torch.full((3,), ACTION_CODES[ActionType.fling]), keys.SMOOTHED: torch.zeros(3),
    }
    model = UFONet(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(90):
        loss = ufonet_losses(model(batch, targets), targets)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
        if len(history) > 6 and np.mean(history[-3:]) < np.mean(history[:3]) / 10:
            break
    assert np.mean(history[-3:]) < np.mean(history[:3]) / 10, history
