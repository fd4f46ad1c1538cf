"""The worker's choices on their own: exploration among the top safe pairs, the uncertainty
score, and the drag that brings an out-of-reach garment back."""

from __future__ import annotations

import numpy as np
import pytest
from factories import prediction, tshirt_cloud
from mocks.mock_rig import MockRig

from policy.types import Prediction
from robot_worker.decide import (
    EXPLORATION_TOP_SHARE,
    OutOfWorkspace,
    choose_fling_pair,
    drag_into_reach,
    safe_pairs_by_score,
    uncertainty,
)
from robot_worker.rig import Action
from store.enums import ActionType


def _prediction(seed: int = 0, k: int = 8) -> Prediction:
    rng = np.random.default_rng(seed)
    xyz, _ = tshirt_cloud(rng, 4000)
    return Prediction.from_dict(prediction(xyz, rng, k=k))


@pytest.mark.parametrize("rate", [0.05, 0.3])
def test_exploration_is_taken_at_the_rate_and_only_among_the_top_safe_pairs(rate):
    pred = _prediction(seed=3, k=12)
    ranked = safe_pairs_by_score(pred)
    top = set(ranked[: int(np.ceil(EXPLORATION_TOP_SHARE * len(ranked)))])
    assert len(ranked) >= 10 and pred.best_pair == ranked[0]
    rng = np.random.default_rng(7)
    draws = [choose_fling_pair(pred, rate, rng) for _ in range(4000)]
    explored = [pair for pair, exploratory in draws if exploratory]
    assert abs(len(explored) / len(draws) - rate) < 4 * np.sqrt(rate * (1 - rate) / len(draws))
    assert set(explored) <= top and len(set(explored)) == len(top)  # all of the top, nothing else
    assert all(pair == pred.best_pair for pair, exploratory in draws if not exploratory)


def test_no_exploration_at_rate_zero_and_always_at_one():
    pred, rng = _prediction(), np.random.default_rng(0)
    assert not any(choose_fling_pair(pred, 0.0, rng)[1] for _ in range(200))
    assert all(choose_fling_pair(pred, 1.0, rng)[1] for _ in range(200))


def test_uncertainty_follows_the_margin_between_the_two_best_pairs():
    pred = _prediction(seed=1)
    first, second = safe_pairs_by_score(pred)[:2]
    margin = float(pred.r_ca[first] - pred.r_ca[second])
    assert uncertainty(pred, ActionType.fling) == pytest.approx(np.exp(-margin))
    r_ca = pred.r_ca.copy()
    r_ca[second] = r_ca[second[::-1]] = r_ca[first]  # a tie: the model could as well fling either
    tied = Prediction.from_dict({**pred.to_dict(), "r_ca": np.where(np.isnan(r_ca), None, r_ca).tolist()})
    assert uncertainty(tied, ActionType.fling) == pytest.approx(1.0)
    sure = Prediction.from_dict({**pred.to_dict(), "action_probabilities": {"fling": 1.0, "drag": 0.0,
                                                                             "pick_and_place": 0.0}})
    assert uncertainty(sure, ActionType.drag) == 0.0 < uncertainty(pred, ActionType.drag) < 1.0


def test_an_out_of_reach_choice_becomes_a_drag_towards_the_arms():
    rig = MockRig(offset=(0.0, 0.3), reach_y=0.4)  # the sheet spans y 0..0.6; arms reach y < 0.4
    frame = rig.observe()
    far = Action(ActionType.fling, [[-0.2, 0.55, 0.0], [0.2, 0.55, 0.0]])
    drag = drag_into_reach(rig, frame, far)
    assert drag.action_type is ActionType.drag
    picks, places = drag.points[:2], drag.points[2:]
    assert all(rig.reachable(p) for p in drag.points)
    assert picks[0][0] < picks[1][0]  # left arm's grasp first, as the store orders points
    assert np.all(places[:, 1] < picks[:, 1])  # pulled towards the arms (-y)
    assert np.linalg.norm(picks[0] - picks[1]) >= 0.1
    assert drag_into_reach(rig, frame, Action(ActionType.fling, [[-0.2, 0.1, 0.0], [0.2, 0.1, 0.0]])) is None


def test_a_garment_wholly_out_of_reach_has_left_the_workspace():
    rig = MockRig(offset=(0.0, 2.0), reach_y=0.4)
    with pytest.raises(OutOfWorkspace):
        drag_into_reach(rig, rig.observe(), Action(ActionType.fling, [[0, 2, 0], [0.3, 2, 0]]))
