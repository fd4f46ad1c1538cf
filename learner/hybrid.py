"""The hybrid objective of the paper's fine-tuning stages: one forward pass on a demonstration
batch and one on a human-feedback batch, the two losses computed separately, summed with
per-source weights, so one backward pass accumulates both on the same weights.

The two passes live in one ``nn.Module.forward`` (``HybridObjective``) so that data parallelism
wraps them as one step: DDP expects one forward per backward. Stage 1 is the same objective with
no feedback batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

from learner.datasets import HAS_POINTS, HAS_REWARD
from learner.losses import DEFAULT_WEIGHTS, action_points_loss, reward_regression_loss, ufonet_losses
from policy import keys
from policy.ufonet import UFONet, interpolation_weights

# targets the store's data has only for some items: their losses are taken over those items
# (HAS_POINTS, HAS_REWARD) here, not by ufonet_losses, which would average them over the batch
_MASKED = frozenset({keys.POINTS_TARGET, keys.SIM_R_C_TARGET, keys.SIM_R_A_TARGET})
# the simulator-reward pairs and their targets, left out of a pass whose reward terms weigh 0
_REWARD_KEYS = frozenset({keys.SIM_PAIRS, keys.SIM_R_C_TARGET, keys.SIM_R_A_TARGET})
# what the model's forward needs beside the cloud: the point pairs it scores
_PAIR_TARGETS = (keys.SIM_PAIRS, keys.PREF_PAIRS1, keys.PREF_PAIRS2)


@dataclass(frozen=True)
class HybridWeights:
    """Per-source weights, and per-source overrides of ``learner.losses.DEFAULT_WEIGHTS``.

    The paper trains demonstrations with "a relatively small learning rate" during fine-tuning
    so folding is not forgotten: here a smaller weight on the demonstration loss, which is the
    same thing for plain SGD and close to it for Adam. Stage 2 also zeroes the demonstrations'
    reward terms (``demo_terms``): a demonstration has one executed pair per state, so its R_C /
    R_A regression teaches the scorer a state value, and on the same weights it cancelled the
    preference gradient (held-out pairwise accuracy stayed at chance)."""

    demo: float = 1.0
    feedback: float = 1.0
    demo_terms: dict[str, float] = field(default_factory=dict)
    feedback_terms: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.demo < 0 or self.feedback < 0 or self.demo + self.feedback <= 0:
            raise ValueError(f"source weights must be >= 0 and not both 0, got demo={self.demo}, "
                             f"feedback={self.feedback}")
        check_terms(self.demo_terms)
        check_terms(self.feedback_terms)


def check_terms(terms: dict[str, float]) -> None:
    """A ``ValueError`` naming any unknown loss term or a negative or non-finite weight."""
    unknown = sorted(set(terms) - set(DEFAULT_WEIGHTS))
    if unknown:
        raise ValueError(f"unknown loss terms {unknown}; known: {sorted(DEFAULT_WEIGHTS)}")
    bad = {name: weight for name, weight in terms.items() if not (weight >= 0 and math.isfinite(weight))}
    if bad:
        raise ValueError(f"loss term weights must be finite and >= 0, got {bad}")


def nocs_at(points: torch.Tensor, xyz: torch.Tensor, nocs: torch.Tensor, alpha: float) -> torch.Tensor:
    """NOCS targets of world-frame points (an annotator's fling pair) read off the network's own
    per-point NOCS, with the paper's weights exp(-alpha d) over the observed points.

    A person clicks points in the world, not in NOCS, so the NOCS branch of the variety loss needs
    the NOCS of those points; the prediction is **detached**, so this lookup never trains the NOCS
    head towards itself. points (B, P, 3), xyz (B, N, 3), nocs (B, N, 3) -> (B, P, 3)."""
    return interpolation_weights(points, xyz, alpha) @ nocs.detach()


def source_losses(model: UFONet, batch: dict[str, torch.Tensor], weights: dict[str, float] | None = None,
                  *, feedback: bool) -> dict[str, torch.Tensor]:
    """One forward pass on one source's batch and its losses (``total`` = weighted sum).

    Feedback has no ground-truth NOCS: its fling pair's NOCS target comes from ``nocs_at``."""
    w = {**DEFAULT_WEIGHTS, **(weights or {})}
    # a term weighted 0 is not computed: its scorer pass would cost time and train nothing
    if w["reward_c"] == 0 and w["reward_a"] == 0:
        batch = {name: value for name, value in batch.items() if name not in _REWARD_KEYS}
    pairs = {name: batch[name] for name in _PAIR_TARGETS if name in batch}
    out = model({keys.XYZ: batch[keys.XYZ]}, pairs)
    targets = {name: value for name, value in batch.items() if name in keys.TARGETS and name not in _MASKED}
    if feedback:
        targets[keys.FLING_NOCS] = nocs_at(batch[keys.FLING_XYZ], batch[keys.XYZ], out[keys.NOCS],
                                           model.config.feature_alpha)
    losses = ufonet_losses(out, targets, w)
    extra = _masked_losses(out, batch)
    for name, value in extra.items():
        losses[name] = value
        losses["total"] = losses["total"] + w[name] * value
    return losses


def _masked_losses(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Pick/place point regression over the items whose points are known, and R_C / R_A
    regression over the flings whose rewards are known (the simulator's)."""
    losses: dict[str, torch.Tensor] = {}
    if keys.POINTS_TARGET in batch:
        m = batch[HAS_POINTS] > 0.5
        losses["action_points"] = action_points_loss(out[keys.ACTION_POINTS][m], batch[keys.POINTS_TARGET][m],
                                                     batch[keys.ACTION][m])
    m = batch[HAS_REWARD] > 0.5 if keys.SIM_R_C_TARGET in batch else None
    if m is not None and bool(m.any()):
        losses["reward_c"] = reward_regression_loss(out[keys.SIM_R_C][m], batch[keys.SIM_R_C_TARGET][m])
        losses["reward_a"] = reward_regression_loss(out[keys.SIM_R_A][m], batch[keys.SIM_R_A_TARGET][m])
    return losses


class HybridObjective(nn.Module):
    """``forward(demo, feedback)`` -> losses named ``demo/<term>``, ``feedback/<term>`` and
    ``total`` = demo weight x demo total + feedback weight x feedback total."""

    def __init__(self, model: UFONet, weights: HybridWeights | None = None) -> None:
        super().__init__()
        self.model = model
        self.weights = weights or HybridWeights()

    def forward(self, demo: dict[str, torch.Tensor] | None,
                feedback: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        if demo is None and feedback is None:
            raise ValueError("a hybrid step needs a demonstration batch, a feedback batch or both")
        out: dict[str, torch.Tensor] = {}
        total = None
        sources = (("demo", demo, self.weights.demo, self.weights.demo_terms),
                   ("feedback", feedback, self.weights.feedback, self.weights.feedback_terms))
        for name, batch, weight, terms in sources:
            if batch is None or weight == 0:
                continue
            losses = source_losses(self.model, batch, terms, feedback=name == "feedback")
            out.update({f"{name}/{term}": value for term, value in losses.items()})
            total = weight * losses["total"] if total is None else total + weight * losses["total"]
        assert total is not None
        out["total"] = total
        return out
