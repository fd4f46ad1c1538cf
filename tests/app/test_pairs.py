import itertools

import numpy as np
import pytest
from factories import prediction, tshirt_cloud

from app import pairs
from store.enums import ComparisonLabel
from store.errors import InvalidInput


@pytest.fixture
def predicted():
    rng = np.random.default_rng(3)
    xyz, _ = tshirt_cloud(rng, 5000)
    return prediction(xyz, rng)


def _distance(predicted, pair):
    candidates = np.asarray(predicted["candidates_xyz"])
    return np.linalg.norm(candidates[pair[0]] - candidates[pair[1]])


def test_sixteen_distinct_comparisons_of_safe_top_ranked_pairs(predicted):
    offered = pairs.choose_comparisons(predicted, seed=7)
    ranked = pairs.ranked_pairs(predicted)
    assert len(offered) == 16
    questions = {frozenset((q.first, q.second)) for q in offered}
    assert len(questions) == 16
    used = {pair for q in offered for pair in (q.first, q.second)}
    # drawn from the smallest top slice that makes 16 distinct comparisons (7 pairs)
    assert used <= set(ranked[:7])
    assert all(_distance(predicted, pair) >= pairs.UNSAFE_DISTANCE_M for pair in used)


def test_ranked_pairs_are_sorted_by_r_ca_in_their_better_orientation(predicted):
    r_ca = predicted["r_ca"]
    ranked = pairs.ranked_pairs(predicted)
    scores = [r_ca[j][k] for j, k in ranked]
    assert scores == sorted(scores, reverse=True)
    assert all(r_ca[j][k] >= r_ca[k][j] for j, k in ranked)
    assert len({frozenset(pair) for pair in ranked}) == len(ranked)


def test_choice_is_seeded_and_display_order_is_randomised(predicted):
    assert pairs.choose_comparisons(predicted, 11) == pairs.choose_comparisons(predicted, 11)
    assert pairs.choose_comparisons(predicted, 11) != pairs.choose_comparisons(predicted, 12)
    shown = [q.shown_first for seed in range(10) for q in pairs.choose_comparisons(predicted, seed)]
    assert 0.3 < shown.count("first") / len(shown) < 0.7


def test_near_duplicate_and_close_candidates_are_skipped(predicted):
    candidates = np.asarray(predicted["candidates_xyz"])
    candidates[5] = candidates[2] + [0.005, 0.0, 0.0]  # a near-duplicate of candidate 2
    predicted = {**predicted, "candidates_xyz": candidates.tolist(), "unsafe": None}
    ranked = pairs.ranked_pairs(predicted)
    assert all(5 not in pair for pair in ranked)
    assert any(2 in pair for pair in ranked)
    assert all(_distance(predicted, pair) >= pairs.UNSAFE_DISTANCE_M for pair in ranked)


def test_too_few_safe_pairs_offers_every_distinct_comparison(predicted):
    k = len(predicted["candidates_xyz"])
    unsafe = np.ones((k, k), bool)
    for j, m in [(0, 1), (0, 2), (1, 2)]:
        unsafe[j, m] = unsafe[m, j] = False
    predicted = {**predicted, "unsafe": unsafe.tolist()}
    safe = [pair for pair in pairs.ranked_pairs(predicted)]
    offered = pairs.choose_comparisons(predicted, 1)
    assert len(offered) == len(list(itertools.combinations(safe, 2))) <= 3


def test_best_vs_all_yes_is_one_win_per_predicted_pair_and_no_is_nothing(predicted):
    own = [[0.1, 0.2, 0.0], [-0.2, 0.1, 0.0]]
    wins = pairs.best_vs_all(predicted, own, True)
    assert len(wins) == len(pairs.ranked_pairs(predicted))
    assert all(c.label is ComparisonLabel.first_better and c.source == "best_vs_all" for c in wins)
    assert all(c.first.candidates is None and [list(p) for p in c.first.xyz] == own for c in wins)
    assert {c.second.candidates for c in wins} == set(pairs.ranked_pairs(predicted))
    assert pairs.best_vs_all(predicted, own, False) == []


def test_prediction_without_scores_is_refused(predicted):
    with pytest.raises(InvalidInput, match="R_CA"):
        pairs.ranked_pairs({**predicted, "r_ca": None})
