"""Synthetic garment clouds for the policy tests: a wrinkled 0.5 m x 0.6 m sheet on the table."""

import numpy as np
import pytest
import torch

from policy.config import TINY
from policy.ufonet import UFONet


def garment_cloud(seed: int, points: int = 30000) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) float32 world-frame points and their (M, 3) NOCS (front layer up, z = 1)."""
    rng = np.random.default_rng(seed)
    u, v = rng.random(points), rng.random(points)
    angle = rng.uniform(-0.3, 0.3)
    x, y = (u - 0.5) * 0.5, (v - 0.5) * 0.6
    xyz = np.stack([
        np.cos(angle) * x - np.sin(angle) * y + rng.uniform(-0.1, 0.1),
        np.sin(angle) * x + np.cos(angle) * y + rng.uniform(-0.1, 0.1),
        0.01 + 0.01 * np.sin(12 * u + seed) * np.cos(9 * v),
    ], axis=1).astype(np.float32)
    nocs = np.stack([1 - u, v, np.ones_like(u)], axis=1).astype(np.float32)
    return xyz, nocs


@pytest.fixture
def cloud() -> np.ndarray:
    return garment_cloud(0)[0]


@pytest.fixture
def tiny_model() -> UFONet:
    torch.manual_seed(0)
    return UFONet(TINY).eval()


@pytest.fixture
def make_garment():
    """``garment_cloud`` itself, for tests that need several clouds."""
    return garment_cloud


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Policy tests run torch on one thread: with OpenMP's default spinning, a second thread made
    them several times slower whenever other jobs held a core (bench/policy_speed.py's docstring)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
