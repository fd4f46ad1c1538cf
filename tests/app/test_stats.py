import pytest
from factories import make_samples

from app.stats import (
    Pairing,
    Thresholds,
    annotator_report,
    cohen_kappa,
    comparison_labels,
    median_seconds,
    point_error_cm,
)
from store.gold import mark_gold
from store.leasing import lease_next_sample, submit_annotation

F, S, E, C = "first_better", "second_better", "equal", "cant_tell"


def comparison(first, second, label, candidates_xyz=None):
    xyz = candidates_xyz or [[0.1 * i, 0.0, 0.0] for i in range(8)]
    return {
        "first": {"xyz": [xyz[first[0]], xyz[first[1]]], "candidates": list(first)},
        "second": {"xyz": [xyz[second[0]], xyz[second[1]]], "candidates": list(second)},
        "label": label,
        "shown_first": "first",
        "source": "ranking",
    }


def test_kappa_matches_a_hand_computed_value_with_ties_as_their_own_category():
    # 10 items: 7 agreements; each rater used F 5x, S 3x, E 2x
    # p_o = 0.7, p_e = (25 + 9 + 4) / 100 = 0.38, kappa = 0.32 / 0.62
    pairs = [(F, F)] * 4 + [(S, S)] * 2 + [(E, E)] + [(F, S), (S, E), (E, F)]
    assert cohen_kappa(pairs) == pytest.approx(0.32 / 0.62)


def test_kappa_is_undefined_without_items_or_with_one_shared_category():
    assert cohen_kappa([]) is None
    assert cohen_kappa([(E, E)] * 5) is None
    assert cohen_kappa([(F, S), (S, F)]) == pytest.approx(-1.0)


def test_cant_tell_is_not_a_kappa_category():
    with pytest.raises(ValueError, match="cant_tell"):
        cohen_kappa([(F, C)])


def test_comparisons_match_in_either_stored_order_and_cant_tell_is_set_aside():
    mine = comparison_labels([
        comparison((0, 1), (2, 3), F),
        comparison((4, 5), (6, 7), S),
        comparison((0, 2), (1, 3), E),
        comparison((1, 0), (5, 4), C),
    ])
    theirs = comparison_labels([
        comparison((3, 2), (1, 0), S),  # the first item stored the other way round: agrees
        comparison((4, 5), (6, 7), F),
        comparison((0, 2), (1, 3), E),
        comparison((0, 1), (4, 5), F),
        comparison((6, 7), (2, 3), F),  # only they judged it
    ])
    pairing = Pairing()
    pairing.add(mine, theirs)
    assert sorted(pairing.pairs) == sorted([(F, F), (S, F), (E, E)])
    assert pairing.cant_tell == 1
    assert pairing.agreement() == pytest.approx(2 / 3)


def test_best_vs_all_comparisons_take_no_part():
    own = {"xyz": [[0, 0, 0], [1, 0, 0]], "candidates": None}
    assert comparison_labels([{**comparison((0, 1), (2, 3), F), "first": own, "source": "best_vs_all"}]) == {}


def test_point_error_is_the_mean_distance_in_cm():
    assert point_error_cm([[0, 0, 0], [1, 0, 0]], [[0, 0.03, 0], [1, 0, 0.01]]) == pytest.approx(2.0)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        point_error_cm([[0, 0, 0]], [[0, 0, 0], [1, 0, 0]])


def test_median_seconds_ignores_unknown_times():
    assert median_seconds([None, 10.0, 30.0, 20.0]) == 20.0
    assert median_seconds([None]) is None


def test_thresholds_refuse_unknown_names_and_non_numbers():
    assert Thresholds.from_mapping({"min_kappa": "0.5"}).min_kappa == 0.5
    with pytest.raises(ValueError, match="unknown thresholds"):
        Thresholds.from_mapping({"min_speed": 1})
    with pytest.raises(ValueError, match="must be a number"):
        Thresholds.from_mapping({"min_kappa": "high"})


def _answer(db, blobs, user, payload, key):
    grant = lease_next_sample(db, user.id, gold_rate=1.0)
    assert grant is not None
    return grant, submit_annotation(db, blobs, grant.token, user.id, payload, key)


def test_report_scores_gold_answers_and_agreement_from_the_database(db, blobs, accounts):
    samples = make_samples(db, blobs, 2, points=300)
    candidates = samples[-1].prediction["candidates_xyz"]  # the newest, leased first, becomes gold
    admin, good, bad = accounts.admin, *accounts.annotators
    items = [((0, 1), (2, 3)), ((0, 2), (1, 3)), ((0, 3), (1, 2)), ((1, 4), (2, 5)), ((3, 4), (5, 6))]

    def fling(points, labels, seconds, flip_second=False):
        comparisons = [comparison(a, b, label, candidates) for (a, b), label in zip(items, labels)]
        if flip_second:  # the same judgement, stored the other way round
            comparisons[1] = comparison(items[1][1], items[1][0], {F: S, S: F}.get(labels[1], labels[1]), candidates)
        return {"action": "fling", "action_points": points, "comparisons": comparisons, "seconds_spent": seconds}

    reference_points = [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]]
    grant, reference = _answer(db, blobs, admin, fling(reference_points, [F, S, E, F, F], 30.0), "ref")
    mark_gold(db, grant.sample_id, reference.id, actor="admin")

    # 2 cm off on both points; labels F S E S cant_tell against the reference's F S E F F
    _answer(db, blobs, good, fling([[0.0, 0.02, 0.0], [0.2, 0.0, 0.02]], [F, S, E, S, C], 20.0, flip_second=True), "g")
    fold = {"action": "fold1", "action_points": [[0.0, 0.0, 0.0]] * 4, "seconds_spent": 50.0}
    _answer(db, blobs, bad, fold, "b")

    report = {stats.username: stats for stats in annotator_report(db)}
    assert report["annotator0"].action_accuracy == 1.0
    assert report["annotator0"].point_error_cm == pytest.approx(2.0)
    assert report["annotator0"].gold_comparisons.agreement() == pytest.approx(3 / 4)
    assert report["annotator0"].gold_comparisons.cant_tell == 1
    # pairs (F,F) (S,S) (E,E) (S,F): p_o = 3/4, p_e = (1*2 + 2*1 + 1*1) / 16
    assert report["annotator0"].kappa == pytest.approx((0.75 - 5 / 16) / (1 - 5 / 16))
    assert report["annotator0"].cant_tell_share == pytest.approx(1 / 5)
    assert report["annotator0"].median_seconds == 20.0
    assert report["annotator0"].flags == []
    assert report["annotator1"].action_accuracy == 0.0
    assert report["annotator1"].flags == ["gold action accuracy 0% < 80%"]
    assert report["admin"].gold_answered == 0  # nobody is examined against their own reference
    strict = {s.username: s for s in annotator_report(db, Thresholds(max_point_error_cm=1.0, min_kappa=0.7))}
    assert strict["annotator0"].flags == ["gold point error 2.0 cm > 1.0 cm", "kappa with others 0.64 < 0.70"]
