"""One hybrid step: both sources' losses, one backward, and the paper's detach rules."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from learner.datasets import DemonstrationDataset, FeedbackDataset, SplitRule, collate, demo_records, feedback_records
from learner.hybrid import HybridObjective, HybridWeights, nocs_at, source_losses
from policy.ufonet import UFONet
from tests.learner.store_data import CATEGORY, CONFIG, make_demonstrations, make_feedback


@pytest.fixture
def batches(db, blobs, annotators):
    make_demonstrations(db, blobs, episodes=2)
    make_feedback(db, blobs, annotators[0], samples=3)
    rule = SplitRule(holdout_every=1000)
    demo = DemonstrationDataset(demo_records(db, CATEGORY, rule)["train"], blobs, CONFIG, seed=0)
    feedback = FeedbackDataset(feedback_records(db, CATEGORY, rule)["train"], blobs, CONFIG, seed=0)
    return collate([demo[i] for i in range(4)]), collate([feedback[i] for i in range(3)])


def backbone_grads(model: UFONet) -> torch.Tensor:
    return torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
                      for p in model.backbone.parameters()])


def test_one_step_computes_both_losses_and_one_backward_carries_both(batches):
    demo, feedback = batches
    torch.manual_seed(0)
    model = UFONet(CONFIG)
    weights = HybridWeights(demo=0.3, feedback=1.0)
    objective = HybridObjective(model, weights)
    losses = objective(demo, feedback)
    for term in ("demo/nocs", "demo/classification", "demo/variety_nocs", "demo/action_points", "demo/reward_c",
                 "feedback/classification", "feedback/preference", "feedback/variety_nocs", "feedback/variety_xyz"):
        assert torch.isfinite(losses[term]), term
    assert "feedback/nocs" not in losses  # a person gives no NOCS
    assert torch.allclose(losses["total"], 0.3 * losses["demo/total"] + losses["feedback/total"])
    losses["total"].backward()
    both = backbone_grads(model)
    # each source alone: the one backward above is their weighted sum, and each reaches the backbone
    parts = []
    for name, batch in (("demo", demo), ("feedback", feedback)):
        model.zero_grad()
        source_losses(model, batch, feedback=name == "feedback")["total"].backward()
        parts.append(backbone_grads(model))
        assert parts[-1].abs().sum() > 0, f"{name} loss does not reach the backbone"
    torch.testing.assert_close(both, 0.3 * parts[0] + parts[1], rtol=1e-3, atol=1e-6)


def test_nocs_lookup_is_detached_and_reads_the_nearest_points():
    torch.manual_seed(0)
    xyz = torch.rand(1, 50, 3)
    nocs = torch.rand(1, 50, 3, requires_grad=True)
    target = nocs_at(xyz[:, [7, 20]], xyz, nocs, alpha=1e4)  # sharp weights: the points themselves
    torch.testing.assert_close(target, nocs[:, [7, 20]].detach(), rtol=0, atol=1e-4)
    assert not target.requires_grad


def test_the_nocs_head_gets_no_gradient_from_the_feedback_fling_targets(batches):
    _, feedback = batches
    model = UFONet(CONFIG)
    losses = source_losses(model, feedback, feedback=True)
    grads = torch.autograd.grad(losses["variety_nocs"], list(model.nocs_head.parameters()), allow_unused=True)
    assert all(g is None or not g.abs().any() for g in grads)
    # ...while the fling head does learn from it
    fling = torch.autograd.grad(losses["variety_nocs"], list(model.fling_head.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().any() for g in fling)


@pytest.mark.parametrize("reaches", [False, True])
def test_preference_reaches_the_backbone_only_when_configured(batches, reaches):
    _, feedback = batches
    model = UFONet(dataclasses.replace(CONFIG, preference_reaches_backbone=reaches))
    losses = source_losses(model, feedback, feedback=True)
    grads = torch.autograd.grad(losses["preference"], list(model.backbone.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().any() for g in grads) == reaches


def test_bad_weights_are_refused():
    with pytest.raises(ValueError, match="unknown loss terms"):
        HybridWeights(demo_terms={"nocz": 1.0})
    with pytest.raises(ValueError, match="not both 0"):
        HybridWeights(demo=0.0, feedback=0.0)
