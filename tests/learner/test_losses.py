"""Each loss against a direct, loop-by-loop computation of its equation on hand-made tensors."""

import math

import pytest
import torch

from learner.losses import (
    ACTION_CODES, COMPARISON_CODES, action_points_loss, candidate_bce_loss, classification_loss, encode_comparisons,
    point_regression_loss, preference_loss, reward_regression_loss, smoothed_loss, symmetric_nocs_loss,
    ufonet_losses, variety_loss,
)
from policy import keys
from policy.types import POINT_ACTIONS
from store.enums import ActionType, ComparisonLabel


def huber(a: float, b: float, delta: float = 0.1) -> float:
    d = abs(a - b)
    return 0.5 * d * d if d <= delta else delta * (d - 0.5 * delta)


def dist(p, q) -> float:
    return sum(huber(a, b) for a, b in zip(p, q)) / 3


def test_variety_loss_is_min_over_k_and_winner_changes():
    cand = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5]]])
    targets = torch.tensor([[[0.9, 1.0, 1.0], [0.1, 0.0, 0.0]]])
    loss, winners = variety_loss(cand, targets)
    expect = (min(dist(c, targets[0, 0].tolist()) for c in cand[0].tolist())
              + min(dist(c, targets[0, 1].tolist()) for c in cand[0].tolist())) / 2
    assert loss.item() == pytest.approx(expect, rel=1e-6)
    assert winners.tolist() == [[1, 0]]
    # move the left target next to candidate 2: the minimum switches winner and value
    targets2 = torch.tensor([[[0.5, 0.5, 0.45], [0.1, 0.0, 0.0]]])
    loss2, winners2 = variety_loss(cand, targets2)
    assert winners2.tolist() == [[2, 0]]
    assert loss2.item() == pytest.approx((dist([0.5] * 3, [0.5, 0.5, 0.45]) + dist([0.0] * 3, [0.1, 0, 0])) / 2)


def test_variety_loss_gradient_reaches_only_winners_and_mask_drops_samples():
    cand = torch.rand(2, 4, 3, requires_grad=True)
    targets = torch.rand(2, 2, 3)
    loss, winners = variety_loss(cand, targets, torch.tensor([1.0, 0.0]))
    loss.backward()
    touched = (cand.grad.abs().sum(-1) > 0)
    assert not touched[1].any()
    assert set(touched[0].nonzero().flatten().tolist()) == set(winners[0].tolist())


def test_candidate_bce_winners_are_positives():
    logits = torch.tensor([[2.0, -1.0, 0.5]])
    winners = torch.tensor([[0, 0]])
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    expect = -(math.log(sig(2.0)) + math.log(1 - sig(-1.0)) + math.log(1 - sig(0.5))) / 3
    assert candidate_bce_loss(logits, winners).item() == pytest.approx(expect, rel=1e-6)


def test_symmetric_nocs_loss_mirrored_target_gives_zero():
    target = torch.rand(2, 50, 3)
    mirrored = torch.stack([1 - target[..., 0], target[..., 1], 1 - target[..., 2]], dim=-1)
    assert symmetric_nocs_loss(mirrored, target).item() == pytest.approx(0.0, abs=1e-7)
    assert symmetric_nocs_loss(target, target).item() == pytest.approx(0.0, abs=1e-7)
    # a y-flip is not a symmetry of the garment
    assert symmetric_nocs_loss(torch.stack([target[..., 0], 1 - target[..., 1], target[..., 2]], -1),
                               target).item() > 1e-3


def test_symmetric_nocs_loss_matches_direct_per_sample_min():
    pred, target = torch.rand(3, 7, 3), torch.rand(3, 7, 3)
    total = 0.0
    for b in range(3):
        direct = sum(dist(pred[b, n].tolist(), target[b, n].tolist()) for n in range(7)) / 7
        sym = [[1 - t[0], t[1], 1 - t[2]] for t in target[b].tolist()]
        mirrored = sum(dist(pred[b, n].tolist(), sym[n]) for n in range(7)) / 7
        total += min(direct, mirrored)
    assert symmetric_nocs_loss(pred, target).item() == pytest.approx(total / 3, rel=1e-5)


def smooth_l1(d: float, beta: float) -> float:
    return 0.5 * d * d / beta if abs(d) < beta else abs(d) - 0.5 * beta


def test_point_regression_is_smooth_l1_with_a_2_cm_beta():
    """Caught: beta back at PyTorch's 1 m (the 5 cm error would cost 0.00125, not 0.04)."""
    pred, target = torch.tensor([[0.01, 0.05, 0.5]]), torch.tensor([[0.0, 0.0, 0.5]])
    expect = (smooth_l1(0.01, 0.02) + smooth_l1(0.05, 0.02) + 0.0) / 3  # (0.0025 + 0.04) / 3
    assert point_regression_loss(pred, target).item() == pytest.approx(expect, rel=1e-5)
    assert point_regression_loss(pred, target, torch.tensor([0.0])).item() == 0.0


def test_reward_regression_is_smooth_l1_with_beta_1_as_the_authors():
    pred, target = torch.tensor([[0.0, 2.0, 0.5]]), torch.tensor([[0.5, 0.0, 0.5]])
    expect = (smooth_l1(0.5, 1.0) + smooth_l1(2.0, 1.0) + 0.0) / 3
    assert reward_regression_loss(pred, target).item() == pytest.approx(expect)


def test_classification_uses_the_stage_head():
    unfold = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    fold = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 0.0]])
    action = torch.tensor([ACTION_CODES[ActionType.fling], ACTION_CODES[ActionType.fold1]])
    ce0 = -math.log(math.exp(2) / (math.exp(2) + 2))
    ce1 = -math.log(math.exp(3) / (math.exp(3) + 3))
    got = classification_loss(unfold, fold, action, torch.tensor([0.0, 1.0]))
    assert got.item() == pytest.approx((ce0 + ce1) / 2, rel=1e-6)


def test_the_head_is_the_actions_and_a_drag_goes_by_smoothed():
    """fold2 on a folded (not smoothed) garment still trains the folding head; a drag, in both
    heads, trains folding's when the garment is smoothed and unfolding's when not."""
    unfold = torch.tensor([[0.0, 1.0, 0.0]] * 3)  # drag is 1 in unfolding ...
    fold = torch.tensor([[0.0, 0.0, 2.0, 0.0]] * 3)  # ... fold2 is 2 in folding
    action = torch.tensor([ACTION_CODES[ActionType.fold2], ACTION_CODES[ActionType.drag],
                           ACTION_CODES[ActionType.drag]])
    ce_fold2 = -math.log(math.exp(2) / (math.exp(2) + 3))
    ce_drag_folding = -math.log(1 / (math.exp(2) + 3))
    ce_drag_unfolding = -math.log(math.exp(1) / (math.exp(1) + 2))
    got = classification_loss(unfold, fold, action, torch.tensor([0.0, 1.0, 0.0]))
    assert got.item() == pytest.approx((ce_fold2 + ce_drag_folding + ce_drag_unfolding) / 3, rel=1e-6)


def test_the_smoothed_bce_weighs_the_positives_and_the_negatives_half_each():
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    logit = torch.tensor([2.0, -1.0, 0.5, 0.0])
    positive, negatives = -math.log(sig(2.0)), [-math.log(1 - sig(x)) for x in (-1.0, 0.5, 0.0)]
    got = smoothed_loss(logit, torch.tensor([1.0, 0.0, 0.0, 0.0]))
    assert got.item() == pytest.approx(0.5 * positive + 0.5 * sum(negatives) / 3, rel=1e-6)
    # one kind only: the plain mean
    assert smoothed_loss(logit[1:], torch.zeros(3)).item() == pytest.approx(sum(negatives) / 3, rel=1e-6)
    out = {keys.SMOOTHED_LOGIT: logit}
    assert ufonet_losses(out, {keys.SMOOTHED: torch.tensor([1.0, 0.0, 0.0, 0.0])})["smoothed"].item() \
        == pytest.approx(got.item())


def pref_direct(r1, r2, labels):
    soft = {0: (0.85, 0.15), 1: (0.15, 0.85), 2: (0.5, 0.5)}
    terms = []
    for a, b, lab in zip(r1, r2, labels):
        if lab == 3:
            continue
        p1 = math.exp(a) / (math.exp(a) + math.exp(b))
        terms.append(-(soft[lab][0] * math.log(p1) + soft[lab][1] * math.log(1 - p1)))
    return sum(terms) / len(terms)


def test_preference_loss_matches_equation_and_cant_tell_changes_nothing():
    r1, r2 = [0.3, -1.0, 2.0], [0.1, 0.5, 2.0]
    labels = [0, 1, 2]
    got = preference_loss(torch.tensor(r1), torch.tensor(r2), torch.tensor(labels))
    assert got.item() == pytest.approx(pref_direct(r1, r2, labels), rel=1e-6)
    with_cant = preference_loss(torch.tensor(r1 + [5.0, -3.0]), torch.tensor(r2 + [-5.0, 9.0]),
                                torch.tensor(labels + [3, 3]))
    assert with_cant.item() == pytest.approx(got.item(), rel=1e-6)
    only_cant = preference_loss(torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([3]))
    assert only_cant.item() == 0.0


def test_comparison_encoding():
    assert encode_comparisons(["first_better", ComparisonLabel.cant_tell, "equal"]).tolist() == [0, 3, 2]
    assert COMPARISON_CODES[ComparisonLabel.second_better] == 1
    with pytest.raises(ValueError, match="comparison codes"):
        preference_loss(torch.zeros(1), torch.zeros(1), torch.tensor([7]))


def test_ufonet_losses_needs_some_target():
    with pytest.raises(ValueError, match="no loss applies"):
        ufonet_losses({}, {})


def test_action_points_loss_trains_each_samples_own_action():
    points = torch.zeros(3, len(POINT_ACTIONS), 2, 2, 3)
    points[0, POINT_ACTIONS.index(ActionType.drag)] = 0.2  # the drag sample's own slot is off by 0.2
    points[0, POINT_ACTIONS.index(ActionType.fold1)] = 5.0  # another action's slot: not its business
    points[2] = 9.0  # a fling sample has no points to learn
    target = torch.zeros(3, 2, 2, 3)
    action = torch.tensor([ACTION_CODES[a] for a in (ActionType.drag, ActionType.pick_and_place, ActionType.fling)])
    # smooth-L1 of 0.2 everywhere for sample 0, 0 for sample 1, sample 2 excluded: mean over 2 samples
    one = point_regression_loss(torch.full((1, 2, 2, 3), 0.2), torch.zeros(1, 2, 2, 3)).item()
    assert action_points_loss(points, target, action).item() == pytest.approx(one / 2, rel=1e-6)
    out = {keys.ACTION_POINTS: points}
    got = ufonet_losses(out, {keys.POINTS_TARGET: target, keys.ACTION: action})
    assert got["action_points"].item() == pytest.approx(one / 2, rel=1e-6)


def test_unknown_target_keys_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown targets \\['fold_points'\\]"):
        ufonet_losses({}, {"fold_points": torch.zeros(1)})


def _masked_terms(selected: list[bool]) -> dict[str, torch.Tensor]:
    """Every per-item-masked loss on one fixed batch of 4 items, ``selected`` saying which items
    carry the term's label (a fling for the fling terms, points for the point terms, a definite
    comparison for the preference); the inputs are leaves, so gradients can be checked."""
    torch.manual_seed(0)
    sel = torch.tensor(selected)
    cand = torch.rand(4, 5, 3, requires_grad=True)
    logits = torch.randn(4, 5, requires_grad=True)
    nocs = torch.rand(4, 6, 3, requires_grad=True)
    points = torch.rand(4, len(POINT_ACTIONS), 2, 2, 3, requires_grad=True)
    r1, r2 = torch.randn(4, 2, requires_grad=True), torch.randn(4, 2, requires_grad=True)
    action = torch.tensor([ACTION_CODES[ActionType.drag if s else ActionType.fling] for s in selected])
    labels = torch.where(sel[:, None], torch.tensor([[0, 2]]), COMPARISON_CODES[ComparisonLabel.cant_tell])
    variety, winners = variety_loss(cand, torch.rand(4, 2, 3), sel.float())
    return {"variety": variety, "candidate_bce": candidate_bce_loss(logits, winners, sel.float()),
            "nocs": symmetric_nocs_loss(nocs, torch.rand(4, 6, 3), sel.float()),
            "action_points": action_points_loss(points, torch.rand(4, 2, 2, 3), action),
            "preference": preference_loss(r1, r2, labels)}


@pytest.mark.parametrize("term", ["variety", "candidate_bce", "nocs", "action_points", "preference"])
def test_masked_losses_average_over_the_items_that_carry_the_label_and_none_is_zero(term):
    only_first = _masked_terms([True, False, False, False])[term]
    first_and_second = _masked_terms([True, True, False, False])[term]
    second = _masked_terms([False, True, False, False])[term]
    # a mean over the labelled items: over the batch, one item of four would weigh a quarter
    assert first_and_second.item() == pytest.approx((only_first.item() + second.item()) / 2, rel=1e-5)
    none = _masked_terms([False] * 4)[term]
    none.backward()
    assert none.item() == 0.0 and none.requires_grad
