"""Scoring a network on held-out data, and the validation gate that decides whether a candidate
checkpoint is published.

Scores (all on validation data no checkpoint trains on, see ``learner.datasets.SplitRule``):
``preference_accuracy`` (comparisons with a strict answer whose order R_CA gets right),
``action_accuracy`` (annotated action types the network's stage head picks), and the mean
``demo_loss`` (the stage-1 supervised loss on held-out demonstrations). ``point_error`` (how far
the network's points are from the annotators' folds and drags) is reported, not gated.

The gate compares a candidate with the current checkpoint on the same held-out items, so besides
each score's mean it can see how the two differ item by item (``Units``): a drop within that
paired difference's own noise is no reason to reject.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from learner.datasets import HAS_POINTS, DemonstrationDataset, FeedbackDataset, make_loader
from learner.hybrid import source_losses
from learner.losses import ACTION_CODES, COMPARISON_CODES, own_action_points
from policy import keys
from policy.ufonet import FOLDING_ACTIONS, UNFOLDING_ACTIONS, UFONet
from store.enums import ComparisonLabel

# score name -> True when higher is better
SCORES: dict[str, bool] = {"preference_accuracy": True, "action_accuracy": True, "demo_loss": False}
_FIRST = COMPARISON_CODES[ComparisonLabel.first_better]
_SECOND = COMPARISON_CODES[ComparisonLabel.second_better]


# a gated score -> its values item by item (a batch's demonstration loss, one comparison or one
# annotated action right or wrong), in the held-out data's fixed order
Units = dict[str, list[float]]


@torch.no_grad()
def demo_scores(model: UFONet, dataset: DemonstrationDataset, batch_size: int = 8,
                terms: dict[str, float] | None = None, units: Units | None = None) -> dict[str, float]:
    """Mean supervised loss per term (``demo_loss`` is the weighted total) over ``dataset``,
    with the training's own term weights (``terms``): stage 2 does not train the scorer on
    demonstrations, so its validation does not count their reward terms either. ``units`` gets
    each batch's ``demo_loss`` (the loss is a batch mean)."""
    model.eval()
    device = next(model.parameters()).device  # mid-training (early stopping) it may be on a GPU
    sums: dict[str, float] = defaultdict(float)
    for batch in make_loader(dataset, batch_size):
        losses = source_losses(model, {name: value.to(device) for name, value in batch.items()}, terms,
                               feedback=False)
        for name, value in losses.items():
            sums["demo_loss" if name == "total" else f"demo_{name}"] += float(value) * len(batch[keys.XYZ])
        if units is not None:
            units.setdefault("demo_loss", []).append(float(losses["total"]))
    return {name: value / max(len(dataset), 1) for name, value in sums.items()}


@torch.no_grad()
def feedback_scores(model: UFONet, dataset: FeedbackDataset, batch_size: int = 8,
                    units: Units | None = None) -> dict[str, float]:
    """Preference and action-type accuracy on held-out annotations, with how many each counted,
    and ``point_error``: the mean distance (m) from the annotator's pick and place points to the
    network's for the annotated action (fold1, fold2, drag, pick-and-place answers). ``units``
    gets each strict comparison and each annotation as 1 (right) or 0."""
    model.eval()
    right_pairs = pairs = right_actions = 0
    distance, pointed = 0.0, 0
    threshold = model.config.smoothed_threshold
    for batch in make_loader(dataset, batch_size):
        out = model({keys.XYZ: batch[keys.XYZ]},
                    {name: batch[name] for name in (keys.PREF_PAIRS1, keys.PREF_PAIRS2)})
        labels = batch[keys.PREF_LABELS]
        strict = (labels == _FIRST) | (labels == _SECOND)
        first_wins = out[keys.PREF_R_CA1] > out[keys.PREF_R_CA2]
        right = first_wins == (labels == _FIRST)
        right_pairs += int((strict & right).sum())
        pairs += int(strict.sum())
        right_action = predicted_actions(out, threshold) == batch[keys.ACTION]
        right_actions += int(right_action.sum())
        if units is not None:
            units.setdefault("preference_accuracy", []).extend(right[strict].float().tolist())
            units.setdefault("action_accuracy", []).extend(right_action.float().tolist())
        points, has_points = own_action_points(out[keys.ACTION_POINTS], batch[keys.ACTION])
        known = has_points & (batch[HAS_POINTS] > 0.5)
        distance += float((points[known] - batch[keys.POINTS_TARGET][known]).norm(dim=-1).mean(dim=(1, 2)).sum())
        pointed += int(known.sum())
    scores = {"comparisons": float(pairs), "annotations": float(len(dataset)), "pointed": float(pointed)}
    if pointed:
        scores["point_error"] = distance / pointed
    if pairs:
        scores["preference_accuracy"] = right_pairs / pairs
    if len(dataset):
        scores["action_accuracy"] = right_actions / len(dataset)
    return scores


def predicted_actions(out: dict[str, torch.Tensor], threshold: float) -> torch.Tensor:
    """(B,) ACTION_CODES the network chooses, as ``Policy`` does: the folding head once the
    smoothed score passes the threshold, else the unfolding head."""
    codes = {name: torch.tensor([ACTION_CODES[a] for a in stage])
             for name, stage in (("unfold", UNFOLDING_ACTIONS), ("fold", FOLDING_ACTIONS))}
    unfold = codes["unfold"][out[keys.UNFOLD_LOGITS].argmax(-1).cpu()]
    fold = codes["fold"][out[keys.FOLD_LOGITS].argmax(-1).cpu()]
    smoothed = torch.sigmoid(out[keys.SMOOTHED_LOGIT]).cpu() > threshold
    return torch.where(smoothed, fold, unfold).to(out[keys.UNFOLD_LOGITS].device)


def validation_scores(model: UFONet, demo: DemonstrationDataset | None, feedback: FeedbackDataset | None,
                      demo_terms: dict[str, float] | None = None, units: Units | None = None) -> dict[str, float]:
    """Every score the gate compares, on whichever held-out data exists (``units``: item by item)."""
    scores: dict[str, float] = {}
    if demo is not None and len(demo):
        scores.update(demo_scores(model, demo, terms=demo_terms, units=units))
    if feedback is not None and len(feedback):
        scores.update(feedback_scores(model, feedback, units=units))
    return scores


@dataclass(frozen=True)
class GateTolerance:
    """How much worse than the current checkpoint a candidate may score and still be published:
    accuracies by an absolute amount, the demonstration loss by a fraction of the current one."""

    accuracy: float = 0.05
    demo_loss_fraction: float = 0.10

    def __post_init__(self) -> None:
        if self.accuracy < 0 or self.demo_loss_fraction < 0:
            raise ValueError(f"tolerances must be >= 0, got {self}")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def regression(name: str, new: float, old: float, *, higher_is_better: bool, allowed: float,
               against: str = "current") -> str | None:
    """The one rule by which a checkpoint is worse than the one it would replace (the gate's, and
    the simulation check's before a rollback): why ``new`` is worse than ``old`` by more than
    ``allowed``, or None. A NaN on either side is worse: a broken score never passes."""
    worse_by = old - new if higher_is_better else new - old
    if worse_by <= allowed:  # False for NaN
        return None
    return f"{name} {new:.4g} vs {against} {old:.4g} (worse by {worse_by:.4g}, tolerance {allowed:.4g})"


def bootstrap(values: list[float], rng: np.random.Generator, draws: int = 2000) -> tuple[float, float, float]:
    """Mean and its 95 % percentile-bootstrap interval: over evaluation episodes, or over the
    per-episode differences of two checkpoints run on the same episodes (a paired comparison)."""
    data = np.asarray(values, dtype=float)
    means = rng.choice(data, (draws, len(data))).mean(axis=1)
    return float(data.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def noise(differences: list[float], seed: int = 0) -> float:
    """Half the width of the paired 95 % interval of ``differences``: a change smaller than this is
    what the same two checkpoints could show on other episodes, so it is no reason to act."""
    if len(differences) < 2:
        return 0.0
    _, low, high = bootstrap(differences, np.random.default_rng(seed))
    return (high - low) / 2


def paired_noise(candidate: Units, current: Units) -> dict[str, float]:
    """Per gated score, the noise of the candidate - current differences item by item (``noise``);
    a score whose items do not pair (other held-out data) has none."""
    return {name: noise([a - b for a, b in zip(candidate[name], current[name])])
            for name in SCORES if name in candidate and name in current and len(candidate[name]) == len(current[name])}


def gate(candidate: dict[str, float], current: dict[str, float], tolerance: GateTolerance,
         noise: dict[str, float] | None = None) -> list[str]:
    """Why the candidate may not be published (empty: publish). A score either side lacks (no
    held-out feedback yet) is not compared. A score is allowed to be worse by its tolerance or by
    its paired ``noise`` on the same held-out items (``paired_noise``), whichever is larger: on 50
    held-out comparisons two networks that rank equally well differ by more than 0.05 by chance."""
    reasons = []
    for name, higher_is_better in SCORES.items():
        if name not in candidate or name not in current:
            continue
        old = current[name]
        allowed = tolerance.accuracy if higher_is_better else tolerance.demo_loss_fraction * abs(old)
        allowed = max(allowed, (noise or {}).get(name, 0.0))
        reason = regression(name, candidate[name], old, higher_is_better=higher_is_better, allowed=allowed)
        if reason is not None:
            reasons.append(reason)
    return reasons


def summary(scores: dict[str, Any]) -> str:
    """One log line's worth of the gate's scores."""
    return ", ".join(f"{name} {scores[name]:.4g}" for name in SCORES if name in scores)
