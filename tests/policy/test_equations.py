"""UFONet's equations (DESIGN.md §5) against direct computations on stubbed heads and hand-made inputs.

Each test names the deliberate breakage of the code it was seen to catch (issue 12, item 6)."""

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from policy import keys
from policy.config import TINY
from policy.ufonet import PairScorer


class Fixed(nn.Module):
    """A stub head: returns ``values`` (P,) for every batch row, whatever the embedding."""

    def __init__(self, values: list[float]) -> None:
        super().__init__()
        self.values = torch.tensor(values)

    def forward(self, e: torch.Tensor) -> torch.Tensor:  # (2B, P, E) -> (2B, P, 1)
        return self.values.expand(*e.shape[:-1])[..., None]


def scorer_inputs(b: int = 1, n: int = 40, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    dense = torch.rand(b, n, TINY.dense_channels[-1], generator=g)
    nocs, xyz = torch.rand(b, n, 3, generator=g), torch.rand(b, n, 3, generator=g) * 0.5
    return dense, nocs, xyz


def test_a_pair_good_on_canonicalisation_beats_one_good_on_alignment():
    """R_CA = 0.7 R_C + 0.3 R_A. Caught: R_C / R_A heads swapped; the weight back at 0.7 on R_A."""
    scorer = PairScorer(TINY)
    scorer.r_c, scorer.r_a = Fixed([1.0, 0.0]), Fixed([0.0, 1.0])
    dense, nocs, xyz = scorer_inputs()
    pairs = xyz[:, :4].reshape(1, 2, 2, 3)  # two pairs of cloud points
    s = scorer(dense, nocs, xyz, pairs)
    assert torch.equal(s[keys.R_C], torch.tensor([[1.0, 0.0]]))
    assert torch.equal(s[keys.R_A], torch.tensor([[0.0, 1.0]]))
    assert torch.allclose(s[keys.R_CA], torch.tensor([[0.7, 0.3]]))
    assert s[keys.R_CA][0, 0] > s[keys.R_CA][0, 1]
    assert torch.equal(s[keys.ALIGNMENT_WEIGHT], torch.full((1, 2), TINY.alignment_weight))
