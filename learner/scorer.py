"""Stage 2's scorer pass: the pair scorer trained alone on the preference loss, over features
the network computes once.

The hybrid steps train every parameter, but a CPU affords only tens of them per update, and
the pair ranking needs hundreds (a scorer on detached features reached 0.79-0.85 held-out
pairwise accuracy in 200-300 steps, where 60 hybrid steps stayed near chance). The preference
loss sees detached backbone features anyway (``UFONetConfig.preference_reaches_backbone``), so
after the hybrid steps the scorer's inputs at every compared pair end
(``PairScorer.inputs``: interpolated features, NOCS and xyz) are computed once, with the network
as it will be published (eval mode), and the scorer's small MLPs take many cheap steps on them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import torch

from learner.datasets import FeedbackDataset, make_loader
from learner.losses import COMPARISON_CODES, DEFAULT_WEIGHTS, preference_loss, reward_regression_loss
from policy import keys
from policy.ufonet import PairScorer, UFONet
from store.enums import ComparisonLabel

_CANT_TELL = COMPARISON_CODES[ComparisonLabel.cant_tell]


@dataclass(frozen=True)
class ScorerConfig:
    """Args:
        steps: scorer steps after the hybrid steps (0: none, as stage 1).
        batch_size: comparisons per step.
        lr, weight_decay: AdamW on the scorer's parameters only.
        max_items: feedback items whose features are computed (one forward pass each, the
            pass's main cost), drawn by recency weight when there are more, so an update's time
            does not grow with the store.
    A comparison is drawn with its annotation's recency weight (``TrainConfig.recency_half_life``).
    """

    steps: int = 300
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-2
    max_items: int = 256

    def __post_init__(self) -> None:
        if self.steps < 0 or self.batch_size < 1 or self.max_items < 1 or not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"invalid ScorerConfig: steps={self.steps} must be >= 0, batch_size="
                             f"{self.batch_size} and max_items={self.max_items} >= 1 and lr={self.lr} a positive "
                             "number")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Comparisons:
    """Every definite or equal comparison of a feedback dataset as the scorer sees it: each
    side's pair inputs (C, 1, 2, F + 6), the label codes (C,) and the sampling weights (C,)."""

    first: torch.Tensor
    second: torch.Tensor
    labels: torch.Tensor
    weights: torch.Tensor

    def __len__(self) -> int:
        return len(self.labels)

    def loss(self, scorer: PairScorer, pick: torch.Tensor) -> torch.Tensor:
        """The preference loss of the comparisons ``pick``."""
        r1 = scorer.score(self.first[pick])[keys.R_CA]
        r2 = scorer.score(self.second[pick])[keys.R_CA]
        return preference_loss(r1, r2, self.labels[pick, None])


@dataclass(frozen=True)
class Outcomes:
    """Fling pairs with the R_C / R_A their rollouts gave (``learner.fling_stage``): each pair's
    inputs (M, 1, 2, F + 6), its rewards (M,) each, and the state it was flung from (M,)."""

    inputs: torch.Tensor
    r_c: torch.Tensor
    r_a: torch.Tensor
    state: torch.Tensor

    def __len__(self) -> int:
        return len(self.r_c)

    @property
    def weights(self) -> torch.Tensor:
        return torch.ones(len(self))

    def loss(self, scorer: PairScorer, pick: torch.Tensor) -> torch.Tensor:
        """The stage-1 reward regression (``DEFAULT_WEIGHTS``' reward_c and reward_a) of ``pick``."""
        scores = scorer.score(self.inputs[pick])
        return (DEFAULT_WEIGHTS["reward_c"] * reward_regression_loss(scores[keys.R_C][:, 0], self.r_c[pick])
                + DEFAULT_WEIGHTS["reward_a"] * reward_regression_loss(scores[keys.R_A][:, 0], self.r_a[pick]))


class ScorerData(Protocol):
    """What the scorer pass trains on: a length, per-item sampling weights and a loss of items."""

    @property
    def weights(self) -> torch.Tensor: ...

    def __len__(self) -> int: ...

    def loss(self, scorer: PairScorer, pick: torch.Tensor) -> torch.Tensor: ...


@torch.no_grad()
def comparisons(model: UFONet, dataset: FeedbackDataset, half_life: float, max_items: int | None = None,
                batch_size: int = 8, seed: int = 0) -> Comparisons:
    """The scorer's inputs at every comparison of ``dataset`` (at most ``max_items`` items,
    drawn by recency weight), from one eval-mode forward pass per item (``can't tell`` and the
    collate padding left out). Drawn items weigh alike: the draw already followed recency."""
    model.eval()
    item_weights = dataset.recency_weights(half_life) if len(dataset) else torch.zeros(0)
    if max_items is not None and len(dataset) > max_items:
        chosen = torch.multinomial(item_weights, max_items, generator=torch.Generator().manual_seed(seed))
        dataset = FeedbackDataset([dataset.records[i] for i in chosen.tolist()], dataset.blobs, dataset.config,
                                  dataset.seed)
        item_weights = torch.ones(max_items, dtype=item_weights.dtype)
    first, second, labels, weights = [], [], [], []
    start = 0
    for batch in make_loader(dataset, batch_size):
        xyz = batch[keys.XYZ]
        inputs = pair_inputs(model, xyz, batch[keys.PREF_PAIRS1], batch[keys.PREF_PAIRS2])
        keep = batch[keys.PREF_LABELS] != _CANT_TELL  # (B, P)
        first.append(inputs[0][keep])
        second.append(inputs[1][keep])
        labels.append(batch[keys.PREF_LABELS][keep])
        weights.append(item_weights[start:start + len(xyz), None].expand_as(keep)[keep])
        start += len(xyz)
    if not labels:
        empty = torch.zeros(0)
        return Comparisons(empty, empty, torch.zeros(0, dtype=torch.int64), empty)
    return Comparisons(torch.cat(first)[:, None], torch.cat(second)[:, None], torch.cat(labels),
                       torch.cat(weights).float())


@torch.no_grad()
def pair_inputs(model: UFONet, xyz: torch.Tensor, *pairs: torch.Tensor) -> list[torch.Tensor]:
    """``PairScorer.inputs`` of each of ``pairs`` (B, P, 2, 3) on the clouds ``xyz`` (B, N, 3),
    from one pass of the network in eval mode: (B, P, 2, F + 6) each."""
    model.eval()
    out = model({keys.XYZ: xyz})
    return [model.pair_scorer.inputs(out[keys.DENSE], out[keys.NOCS], xyz, p) for p in pairs]


def train_scorer(model: UFONet, data: ScorerData, config: ScorerConfig, seed: int = 0) -> dict[str, float]:
    """``config.steps`` AdamW steps of the pair scorer alone on ``data``'s loss; the mean loss of
    the first and of the last tenth of the steps (``scorer/first``, ``scorer/last``)."""
    if config.steps == 0 or len(data) == 0:
        return {}
    scorer = model.pair_scorer
    scorer.train()
    optimizer = torch.optim.AdamW(scorer.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(seed)
    weights = data.weights
    tenth = max(config.steps // 10, 1)
    losses = []
    for _ in range(config.steps):
        pick = torch.multinomial(weights, min(config.batch_size, len(data)), replacement=True, generator=generator)
        loss = data.loss(scorer, pick)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    model.eval()
    return {"scorer/first": sum(losses[:tenth]) / tenth, "scorer/last": sum(losses[-tenth:]) / tenth,
            "scorer/items": float(len(data))}
