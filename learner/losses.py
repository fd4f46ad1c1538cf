"""UFONet's losses, one function per equation of the paper (UniFolding, CoRL 2023, appendix C).

Each takes tensors and returns a scalar. Per-sample masks (``weights``, 0/1 of shape (B,)) select the
samples a loss applies to (e.g. only fling samples train the fling head); the loss is the mean over
the selected samples and an exact 0 (still differentiable) when none are selected.
``ufonet_losses`` turns ``UFONet.forward``'s outputs and a targets dict into the weighted sum.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn.functional as F

from policy import keys
from policy.types import POINT_ACTIONS
from policy.ufonet import FOLDING_ACTIONS, UNFOLDING_ACTIONS
from store.enums import ActionType, ComparisonLabel

HUBER_DELTA = 0.1
# Smooth-L1 of pick/place points switches from quadratic to linear at 2 cm. PyTorch's default
# beta (1 m) on errors of centimetres is MSE / 2 throughout, so an annotator's stray click pulled
# as hard as it was wrong. The paper says Smooth-L1 without a beta and the authors' released code
# uses MSE on x, y; 2 cm is our choice, at the scale of a grasp's tolerance.
POINT_SMOOTH_L1_BETA_M = 0.02

# Preference labels as ints: the position in ComparisonLabel (first_better 0, second_better 1,
# equal 2, cant_tell 3). Soft targets (P[first], P[second]); cant_tell has none: it is excluded.
COMPARISON_CODES: dict[ComparisonLabel, int] = {label: i for i, label in enumerate(ComparisonLabel)}
_SOFT_TARGETS = torch.tensor([[0.85, 0.15], [0.15, 0.85], [0.5, 0.5]])

# ActionType as ints for targets["action"]: the position in ActionType.
ACTION_CODES: dict[ActionType, int] = {a: i for i, a in enumerate(ActionType)}

# Relative weights (the authors': cls 0.1, keypoints 100, NOCS 100, offsets 10, R_A 0.2). The
# smoothed BCE is ours at 10: at the authors' 0.1 (their cls weight covered it), 90 steps of a
# tiny model on tests/learner/test_smoothed.py's shirts scored crumpled 0.42 and flat 0.43; at 10,
# 0.00002 and 0.99999.
DEFAULT_WEIGHTS: dict[str, float] = {
    "variety_nocs": 100.0, "variety_xyz": 10.0, "candidate_bce": 0.1, "nocs": 100.0,
    "action_points": 10.0, "classification": 0.1, "smoothed": 10.0, "reward_c": 1.0, "reward_a": 0.2,
    "preference": 1.0,
}


def encode_comparisons(labels: Iterable[ComparisonLabel | str]) -> torch.Tensor:
    """ComparisonLabel values -> (P,) int64 codes for ``preference_loss``."""
    return torch.tensor([COMPARISON_CODES[ComparisonLabel(v)] for v in labels], dtype=torch.int64)


def _masked_mean(per_sample: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """Mean of (B,) values over samples with weight 1; 0 (with gradient) when none."""
    if weights is None:
        return per_sample.mean()
    w = weights.to(per_sample.dtype)
    return (per_sample * w).sum() / w.sum().clamp(min=1.0)


def _huber(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Elementwise Huber with delta 0.1, averaged over the last (coordinate) axis."""
    return F.huber_loss(pred, target, delta=HUBER_DELTA, reduction="none").mean(dim=-1)


def variety_loss(candidates: torch.Tensor, targets: torch.Tensor,
                 weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. variety_loss_dual: (L_kp(P, p*_left) + L_kp(P, p*_right)) / 2, L_kp = min over K of d.

    Args:
        candidates: (B, K, 3) predicted keypoints (NOCS or task space).
        targets: (B, 2, 3) left and right targets in the same space.
        weights: (B,) 0/1, which samples count.
    Returns:
        the loss and the winners (B, 2) int64: index of the closest candidate to left and right.
    """
    if candidates.ndim != 3 or targets.shape != (candidates.shape[0], 2, candidates.shape[2]):
        raise ValueError(f"variety_loss wants (B, K, 3) and (B, 2, 3), got "
                         f"{tuple(candidates.shape)} and {tuple(targets.shape)}")
    b, k, _ = candidates.shape
    d = _huber(candidates[:, None].expand(b, 2, k, -1), targets[:, :, None].expand(b, 2, k, -1))  # (B, 2, K)
    best, winners = d.min(dim=2)  # (B, 2)
    return _masked_mean(best.mean(dim=1), weights), winners


def candidate_bce_loss(logits: torch.Tensor, winners: torch.Tensor,
                       weights: torch.Tensor | None = None) -> torch.Tensor:
    """BCE on the K candidate logits (B, K): the variety-loss winners (B, 2) are positives."""
    target = torch.zeros_like(logits).scatter_(1, winners, 1.0)
    per = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dim=1)
    return _masked_mean(per, weights)


def symmetric_target(nocs: torch.Tensor) -> torch.Tensor:
    """The garment turned over (DESIGN.md §6): (x, y, z) -> (1 - x, y, 1 - z)."""
    return nocs * nocs.new_tensor([-1.0, 1.0, -1.0]) + nocs.new_tensor([1.0, 0.0, 1.0])


def symmetric_nocs_loss(pred: torch.Tensor, target: torch.Tensor,
                        weights: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. nocs_loss: per sample min(mean_n Huber(c, c*), mean_n Huber(c, c*_sym)); pred, target (B, N, 3)."""
    if pred.shape != target.shape or pred.ndim != 3:
        raise ValueError(f"NOCS prediction and target must both be (B, N, 3), got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")
    direct = _huber(pred, target).mean(dim=1)  # (B,)
    mirrored = _huber(pred, symmetric_target(target)).mean(dim=1)
    return _masked_mean(torch.minimum(direct, mirrored), weights)


def point_regression_loss(pred: torch.Tensor, target: torch.Tensor,
                          weights: torch.Tensor | None = None) -> torch.Tensor:
    """Smooth-L1 (beta ``POINT_SMOOTH_L1_BETA_M``) on pick/place points: pred, target (B, ..., 3)
    in metres; mean per sample, masked over B."""
    if pred.shape != target.shape:
        raise ValueError(f"point shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    per = F.smooth_l1_loss(pred, target, reduction="none", beta=POINT_SMOOTH_L1_BETA_M).flatten(1).mean(dim=1)
    return _masked_mean(per, weights)


def classification_loss(unfold_logits: torch.Tensor, fold_logits: torch.Tensor,
                        action: torch.Tensor, smoothed: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the action's stage head.

    Args:
        unfold_logits: (B, 3) over UNFOLDING_ACTIONS; fold_logits: (B, 4) over FOLDING_ACTIONS.
        action: (B,) ACTION_CODES. smoothed: (B,) 0/1 whether the garment lies smooth
            (``learner.datasets._smoothed``).
    The head is the action's: fling and pick_and_place are unfolding's, fold1, fold2 and done
    folding's, and a drag (in both) is folding's when the garment is smoothed. ``smoothed`` is
    not the stage: a folded garment is in the folding stage and does not lie smooth.
    """
    b = action.shape[0]
    unfold_idx = _stage_index(action, UNFOLDING_ACTIONS)
    fold_idx = _stage_index(action, FOLDING_ACTIONS)
    folding = (unfold_idx < 0) | ((fold_idx >= 0) & (smoothed > 0.5))
    ce_u = F.cross_entropy(unfold_logits, unfold_idx.clamp(min=0), reduction="none")
    ce_f = F.cross_entropy(fold_logits, fold_idx.clamp(min=0), reduction="none")
    return torch.where(folding, ce_f, ce_u).sum() / max(b, 1)


def smoothed_loss(logit: torch.Tensor, smoothed: torch.Tensor) -> torch.Tensor:
    """BCE of the smoothed logit (B,) against ``smoothed`` (B,) 0/1, in which the positives and
    the negatives of the batch weigh half each (a plain mean when the batch has only one kind).
    Smooth states are the rarer kind (about 1 step in 5 of an expert episode), and a plain mean
    pulls every score towards that base rate."""
    target = smoothed.to(logit.dtype)
    per = F.binary_cross_entropy_with_logits(logit, target, reduction="none")
    positive = target > 0.5
    if bool(positive.all()) or not bool(positive.any()):
        return per.mean()
    return 0.5 * (per[positive].mean() + per[~positive].mean())


def _stage_index(action: torch.Tensor, stage: tuple[ActionType, ...]) -> torch.Tensor:
    """(B,) ACTION_CODES -> (B,) position in ``stage`` or -1."""
    table = torch.full((len(ACTION_CODES),), -1, dtype=torch.int64)
    for i, a in enumerate(stage):
        table[ACTION_CODES[a]] = i
    return table[action]


def reward_regression_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 of predicted R_C or R_A against the simulator's value; any matching shape."""
    if pred.shape != target.shape:
        raise ValueError(f"reward shapes differ: {tuple(pred.shape)} vs {tuple(target.shape)}")
    return F.smooth_l1_loss(pred, target)


def preference_loss(r_ca1: torch.Tensor, r_ca2: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Eq. ranking_loss with P[s1 > s2] = exp R1 / (exp R1 + exp R2), averaged over labelled pairs.

    Args:
        r_ca1, r_ca2: R_CA of pair 1 and pair 2, any equal shape.
        labels: same shape, COMPARISON_CODES ints. ``cant_tell`` (3) pairs are left out of the sum and
            of the count; with none left the loss is 0.
    Whether the gradient reaches the backbone is decided upstream, by
    ``UFONetConfig.preference_reaches_backbone`` (the scorer sees detached features otherwise).
    """
    if not r_ca1.shape == r_ca2.shape == labels.shape:
        raise ValueError(f"R_CA and label shapes differ: {tuple(r_ca1.shape)}, "
                         f"{tuple(r_ca2.shape)}, {tuple(labels.shape)}")
    if ((labels < 0) | (labels > 3)).any():
        raise ValueError(f"comparison codes must be 0..3 ({COMPARISON_CODES}), got {labels.unique().tolist()}")
    keep = labels != COMPARISON_CODES[ComparisonLabel.cant_tell]
    logp = torch.log_softmax(torch.stack([r_ca1[keep], r_ca2[keep]], dim=-1), dim=-1)  # (P', 2)
    mu = _SOFT_TARGETS.to(logp)[labels[keep]]  # (P', 2)
    return -(mu * logp).sum() / keep.sum().clamp(min=1)


def action_points_loss(points: torch.Tensor, target: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Point regression of each sample's own action: ``points`` (B, len(POINT_ACTIONS), 2, 2, 3)
    from UFONet, ``target`` (B, 2, 2, 3) pick/place x left/right, ``action`` (B,) ACTION_CODES.
    Samples whose action has no points (fling, done) are left out."""
    mine, has_points = own_action_points(points, action)
    return point_regression_loss(mine, target, has_points)


def own_action_points(points: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each sample's own action's points out of UFONet's ``ACTION_POINTS`` (B, len(POINT_ACTIONS),
    2, 2, 3): (B, 2, 2, 3), and (B,) whether its action has points at all."""
    slot = _stage_index(action, POINT_ACTIONS)  # (B,) position in POINT_ACTIONS or -1
    return points[torch.arange(points.shape[0]), slot.clamp(min=0)], slot >= 0


def ufonet_losses(out: dict[str, torch.Tensor], targets: dict[str, torch.Tensor],
                  weights: dict[str, float] | None = None) -> dict[str, torch.Tensor]:
    """Every loss whose targets are present, plus ``total`` = their weighted sum.

    Keys are ``policy.keys``'. Targets (all optional, batch-first): ``ACTION`` (B,) ACTION_CODES
    and ``SMOOTHED`` (B,) 0/1; ``NOCS_TARGET`` (B, N, 3); ``FLING_NOCS`` / ``FLING_XYZ`` (B, 2, 3)
    left/right (fling samples only); ``POINTS_TARGET`` (B, 2, 2, 3) pick/place x left/right of the
    sample's own action (with ``ACTION``; trains that action's slot of ``ACTION_POINTS``);
    ``SIM_PAIRS`` (B, P, 2, 3) with ``SIM_R_C_TARGET`` / ``SIM_R_A_TARGET`` (B, P);
    ``PREF_PAIRS1`` / ``PREF_PAIRS2`` (B, P, 2, 3) with ``PREF_LABELS`` (B, P) COMPARISON_CODES.
    An unknown target key is a ``ValueError`` (a misspelt target would otherwise train nothing).
    """
    unknown = sorted(set(targets) - keys.TARGETS)
    if unknown:
        raise ValueError(f"unknown targets {unknown}; known: {sorted(keys.TARGETS)}")
    w = {**DEFAULT_WEIGHTS, **(weights or {})}
    losses: dict[str, torch.Tensor] = {}
    action = targets.get(keys.ACTION)
    if keys.SMOOTHED in targets:
        losses["smoothed"] = smoothed_loss(out[keys.SMOOTHED_LOGIT], targets[keys.SMOOTHED])
        if action is not None:
            losses["classification"] = classification_loss(out[keys.UNFOLD_LOGITS], out[keys.FOLD_LOGITS], action,
                                                            targets[keys.SMOOTHED])
    if keys.NOCS_TARGET in targets:
        losses["nocs"] = symmetric_nocs_loss(out[keys.NOCS], targets[keys.NOCS_TARGET])
    is_fling = None if action is None else action == ACTION_CODES[ActionType.fling]
    if keys.FLING_NOCS in targets:
        losses["variety_nocs"], winners = variety_loss(out[keys.CANDIDATES_NOCS], targets[keys.FLING_NOCS], is_fling)
        losses["candidate_bce"] = candidate_bce_loss(out[keys.CANDIDATE_LOGITS], winners, is_fling)
    if keys.FLING_XYZ in targets:
        losses["variety_xyz"], _ = variety_loss(out[keys.CANDIDATES_XYZ], targets[keys.FLING_XYZ], is_fling)
    if keys.POINTS_TARGET in targets and action is not None:
        losses["action_points"] = action_points_loss(out[keys.ACTION_POINTS], targets[keys.POINTS_TARGET], action)
    if keys.SIM_R_C_TARGET in targets:
        losses["reward_c"] = reward_regression_loss(out[keys.SIM_R_C], targets[keys.SIM_R_C_TARGET])
        losses["reward_a"] = reward_regression_loss(out[keys.SIM_R_A], targets[keys.SIM_R_A_TARGET])
    if keys.PREF_LABELS in targets:
        losses["preference"] = preference_loss(out[keys.PREF_R_CA1], out[keys.PREF_R_CA2], targets[keys.PREF_LABELS])
    if not losses:
        raise ValueError(f"no loss applies to targets {sorted(targets)}")
    losses["total"] = sum(w[name] * value for name, value in losses.items())
    return losses
