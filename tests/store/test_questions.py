"""The rules of an annotation (store.questions): which pairs are asked, what best-vs-all means."""

import copy
import itertools

import numpy as np
import pytest
from factories import CountedCloud, make_accounts, make_samples, prediction, tshirt_cloud
from sqlalchemy import func, select, update

from store import questions
from store.enums import ActionType, ComparisonLabel
from store.errors import InvalidInput
from store.leasing import amend_annotation, annotation_by_key, lease_next_sample, submit_annotation
from store.models import Annotation, Sample
from store.payloads import parse_annotation
from store.samples import SampleFields, log_sample


@pytest.fixture
def predicted():
    rng = np.random.default_rng(3)
    xyz, _ = tshirt_cloud(rng, 5000)
    return prediction(xyz, rng)


def _distance(predicted, pair):
    candidates = np.asarray(predicted["candidates_xyz"])
    return np.linalg.norm(candidates[pair[0]] - candidates[pair[1]])


def test_sixteen_distinct_comparisons_of_safe_top_ranked_pairs(predicted):
    offered = questions.choose_comparisons(predicted, seed=7)
    ranked = questions.ranked_pairs(predicted)
    assert len(offered) == 16
    asked = {frozenset((q.first, q.second)) for q in offered}
    assert len(asked) == 16
    used = {pair for q in offered for pair in (q.first, q.second)}
    # drawn from the smallest top slice that makes 16 distinct comparisons (7 pairs)
    assert used <= set(ranked[:7])
    assert all(_distance(predicted, pair) >= questions.UNSAFE_PAIR_DISTANCE_M for pair in used)


def test_ranked_pairs_are_sorted_by_r_ca_in_their_better_orientation(predicted):
    # the policy now logs an exactly symmetric R_CA, where either orientation scores the same;
    # the store reads predictions as logged, and one logged before that can favour one orientation
    skew = np.random.default_rng(0).normal(0, 0.5, (8, 8))
    r_ca = [[None if value is None else value + skew[j, k] for k, value in enumerate(row)]
            for j, row in enumerate(predicted["r_ca"])]
    predicted = {**predicted, "r_ca": r_ca}
    ranked = questions.ranked_pairs(predicted)
    assert any(j > k for j, k in ranked) and any(j < k for j, k in ranked)
    scores = [r_ca[j][k] for j, k in ranked]
    assert scores == sorted(scores, reverse=True)
    assert all(r_ca[j][k] >= r_ca[k][j] for j, k in ranked)
    assert len({frozenset(pair) for pair in ranked}) == len(ranked)


def test_choice_is_seeded_and_display_order_is_randomised(predicted):
    assert questions.choose_comparisons(predicted, 11) == questions.choose_comparisons(predicted, 11)
    assert questions.choose_comparisons(predicted, 11) != questions.choose_comparisons(predicted, 12)
    shown = [q.shown_first for seed in range(10) for q in questions.choose_comparisons(predicted, seed)]
    assert 0.3 < shown.count("first") / len(shown) < 0.7


def test_near_duplicate_and_close_candidates_are_skipped(predicted):
    candidates = np.asarray(predicted["candidates_xyz"])
    candidates[5] = candidates[2] + [0.005, 0.0, 0.0]  # a near-duplicate of candidate 2
    predicted = {**predicted, "candidates_xyz": candidates.tolist(), "unsafe": None}
    ranked = questions.ranked_pairs(predicted)
    assert all(5 not in pair for pair in ranked)
    assert any(2 in pair for pair in ranked)
    assert all(_distance(predicted, pair) >= questions.UNSAFE_PAIR_DISTANCE_M for pair in ranked)


def test_too_few_safe_pairs_offers_every_distinct_comparison(predicted):
    k = len(predicted["candidates_xyz"])
    unsafe = np.ones((k, k), bool)
    for j, m in [(0, 1), (0, 2), (1, 2)]:
        unsafe[j, m] = unsafe[m, j] = False
    predicted = {**predicted, "unsafe": unsafe.tolist()}
    safe = [pair for pair in questions.ranked_pairs(predicted)]
    offered = questions.choose_comparisons(predicted, 1)
    assert len(offered) == len(list(itertools.combinations(safe, 2))) <= 3


def test_best_vs_all_yes_is_one_win_per_predicted_pair_and_no_is_nothing(predicted):
    own = [[0.1, 0.2, 0.0], [-0.2, 0.1, 0.0]]
    wins = questions.best_vs_all(predicted, own, True)
    assert len(wins) == len(questions.ranked_pairs(predicted))
    assert all(c.label is ComparisonLabel.first_better and c.source == "best_vs_all" for c in wins)
    assert all(c.first.candidates is None and [list(p) for p in c.first.xyz] == own for c in wins)
    assert {c.second.candidates for c in wins} == set(questions.ranked_pairs(predicted))
    assert questions.best_vs_all(predicted, own, False) == []


def test_prediction_without_scores_is_refused(predicted):
    with pytest.raises(InvalidInput, match="R_CA"):
        questions.ranked_pairs({**predicted, "r_ca": None})


# --- every rule is the store's: submit_annotation refuses what the web view used to -----------


@pytest.fixture
def leased(db, blobs):
    """A fling sample leased to an annotator: (db, blobs, user id, lease token, prediction)."""
    user = make_accounts(db, annotators=1).annotators[0]
    make_samples(db, blobs, 1, points=2000)
    grant = lease_next_sample(db, user.id)
    with db.session() as session:
        predicted = session.get(Sample, grant.sample_id).prediction
    return db, blobs, user.id, grant.token, predicted


def _pair(predicted, i, j):
    return {"xyz": [predicted["candidates_xyz"][i], predicted["candidates_xyz"][j]], "candidates": [i, j]}


def _fling(predicted, **changes):
    """A valid fling answer: the model's best pair and one ranking comparison of two pairs."""
    i, j = predicted["best_pair"]
    answer = {"action": "fling", "action_points": [predicted["candidates_xyz"][i], predicted["candidates_xyz"][j]],
              "comparisons": [{"first": _pair(predicted, 0, 1), "second": _pair(predicted, 2, 3), "label": "equal"}],
              "best_vs_all": False}
    return answer | changes


def _bad(predicted, kind):
    answer = copy.deepcopy(_fling(predicted))
    comparison = answer["comparisons"][0]
    if kind == "point off the cloud":
        answer["action_points"][0] = [3.0, 3.0, 0.0]
    elif kind == "unknown candidate":
        comparison["second"]["candidates"] = [2, 99]
    elif kind == "moved candidate":
        comparison["first"]["xyz"][0] = [0.9, 0.9, 0.0]
    elif kind == "pair without candidate indices":
        comparison["first"]["candidates"] = None
    elif kind == "client-made best_vs_all":
        comparison["source"] = "best_vs_all"
    elif kind == "comparisons on a fold":
        answer |= {"action": "fold1", "best_vs_all": None, "action_points": predicted["fold1_pick"] + predicted["fold1_place"]}
    return answer


@pytest.mark.parametrize(("kind", "message"), [
    ("point off the cloud", "m from the garment's cloud"),
    ("unknown candidate", "names candidate 99 but this sample has 8"),
    ("moved candidate", "are not those candidates'"),
    ("pair without candidate indices", "names its pairs' candidate indices"),
    ("client-made best_vs_all", "send best_vs_all as true/false"),
    ("comparisons on a fold", "belong to fling answers only"),
])
def test_submit_annotation_itself_refuses_each_bad_answer(leased, kind, message):
    """A caller that bypasses the web app (a script, the simulated annotator) meets every rule."""
    db, blobs, user_id, token, predicted = leased
    with pytest.raises(InvalidInput, match=message):
        submit_annotation(db, blobs, token, user_id, _bad(predicted, kind), f"bad-{kind}")
    with db.session() as session:
        assert session.scalar(select(func.count(Annotation.id))) == 0
    submit_annotation(db, blobs, token, user_id, _fling(predicted), "good")  # the lease survived


def test_submit_annotation_refuses_a_key_it_cannot_store(leased):
    db, blobs, user_id, token, predicted = leased
    with pytest.raises(InvalidInput, match="idempotency key of 1 to 128 characters"):
        submit_annotation(db, blobs, token, user_id, _fling(predicted), "k" * 129)


def test_submit_annotation_stores_best_vs_all_as_the_comparisons_it_stands_for(leased):
    db, blobs, user_id, token, predicted = leased
    stored = submit_annotation(db, blobs, token, user_id, _fling(predicted, best_vs_all=True), "yes")
    wins = [c for c in stored.comparisons if c["source"] == "best_vs_all"]
    assert len(wins) == len(questions.ranked_pairs(predicted)) and len(stored.comparisons) == len(wins) + 1
    assert submit_annotation(db, blobs, token, user_id, _fling(predicted, best_vs_all=True), "yes").id == stored.id
    assert annotation_by_key(db, user_id, "yes").id == stored.id and annotation_by_key(db, user_id, "no") is None


def test_an_amendment_is_held_to_the_same_rules(leased):
    db, blobs, user_id, token, predicted = leased
    first = submit_annotation(db, blobs, token, user_id, _fling(predicted), "first")
    with pytest.raises(InvalidInput, match="m from the garment's cloud"):
        amend_annotation(db, blobs, first.id, user_id, _bad(predicted, "point off the cloud"), "amend")
    assert amend_annotation(db, blobs, first.id, user_id, _fling(predicted, best_vs_all=True), "amend").supersedes_id == first.id


def test_a_sample_without_a_cloud_or_candidates_takes_no_points_or_best_vs_all(db, blobs):
    """A demonstration step logged without a model's prediction and without a cloud."""
    user = make_accounts(db, annotators=1).annotators[0]
    episode = make_samples(db, blobs, 1, points=200)[0].episode_id
    log_sample(db, blobs, episode, 1, {}, SampleFields(action_type=ActionType.fling))
    with db.transaction() as session:  # the one with the prediction is answered already
        session.execute(update(Sample).where(Sample.step == 0).values(annotations_done=1))
    grant = lease_next_sample(db, user.id)
    answer = {"action": "fling", "action_points": [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]]}
    with pytest.raises(InvalidInput, match="no point cloud"):
        submit_annotation(db, blobs, grant.token, user.id, answer, "points")
    with pytest.raises(InvalidInput, match="no point cloud"):
        submit_annotation(db, blobs, grant.token, user.id, answer | {"best_vs_all": True}, "best")
    assert questions.questions_for(None, 1) == []
    with pytest.raises(InvalidInput, match="no fling candidates"):
        questions.checked_answer(parse_annotation(answer | {"best_vs_all": True}), None,
                                 np.asarray(answer["action_points"], np.float32))
    assert submit_annotation(db, blobs, grant.token, user.id, {"action": "done"}, "done").action.value == "done"


def _problems_measured_against_every_point(points, cloud, targets=()):
    """point_problems as it was: every point measured against the whole cloud."""
    problems = []
    for i, point in enumerate(points):
        distance = float(np.min(np.linalg.norm(cloud - np.asarray(point, dtype=np.float32), axis=1)))
        if distance <= questions.MAX_POINT_OFF_CLOUD_M:
            problems.append(None)
        elif i not in targets:
            problems.append("off")
        elif abs(point[2]) <= questions.TABLE_HEIGHT_TOLERANCE_M and distance <= questions.MAX_TARGET_REACH_M:
            problems.append(None)
        else:
            problems.append("off")
    return problems


def test_point_problems_answer_as_measuring_against_every_point():
    """The coarse first pass changes no answer: points on the cloth, just off it, beside the
    limit, far off, and place targets on the table, near and far."""
    rng = np.random.default_rng(3)
    cloud, _ = tshirt_cloud(rng, 20_000)
    on = cloud[rng.choice(len(cloud), 40)]
    near = on + rng.normal(0, 0.03, on.shape).astype(np.float32)
    far = on + np.float32([0.0, 0.0, 0.3])
    table = np.concatenate([on[:, :2] + rng.uniform(-0.7, 0.7, (40, 2)), np.zeros((40, 1))], axis=1)
    for points in (on, near, far, table):
        for chunk in np.array_split(points.astype(np.float32), 10):
            targets = (1, 3)
            got = questions.point_problems(chunk.tolist(), cloud, targets)
            expected = _problems_measured_against_every_point(chunk.tolist(), cloud, targets)
            assert [problem is None for problem in got] == [problem is None for problem in expected]
    # a point right at the limit from its nearest cloud point, along an axis
    lonely = np.float32([[0.0, 0.0, 0.0], [5.0, 5.0, 5.0]])
    for gap in (0.049, 0.0499999, 0.05, 0.0500001, 0.051):
        point = [gap, 0.0, 0.0]
        assert (questions.point_problems([point], lonely) == [None]) == (
            _problems_measured_against_every_point([point], lonely) == [None]), gap


def test_points_on_the_cloth_are_not_measured_against_the_whole_cloud():
    """Issue 29 item 7. Before: each point was measured against every point of the cloud, and
    /api/sample asks for its 18 suggested points on every request (2.4x slower sample requests:
    7.1 instead of 10.1 cycles/s with 8 HTTP clients). Points on the cloth now cost a sixteenth."""
    rng = np.random.default_rng(4)
    cloud, _ = tshirt_cloud(rng, 20_000)
    points = (cloud[rng.choice(len(cloud), 18)] + rng.normal(0, 0.005, (18, 3))).astype(np.float32)
    CountedCloud.touched = 0
    assert questions.point_problems(points.tolist(), cloud.view(CountedCloud), (2, 3)) == [None] * 18
    assert CountedCloud.touched <= 0.1 * len(points) * cloud.size, (CountedCloud.touched, len(points) * cloud.size)
