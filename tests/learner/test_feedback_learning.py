"""Learnability of the production stage-2 update, on answers that follow a known rule, measured
on held-out episodes it never saw: comparisons (the wider grasp is the better fling) must be
ranked better than by the checkpoint it started from, and fold answers (the sleeve ends laid
inwards) must move the network's fold points towards the annotators'. Before the scorer pass and
the demonstrations' reward terms at 0, the same update left held-out ranking accuracy near
chance (0.37 -> 0.48-0.53 here)."""

from __future__ import annotations

import dataclasses

import pytest

from learner.daemon import STAGE2_TRAIN, LearnerConfig, train_once
from store.checkpoints import get_checkpoint
from tests.learner.store_data import (
    CATEGORY,
    LENIENT,
    make_demonstrations,
    make_fold_feedback,
    make_ranked_feedback,
    publish_untrained,
)

# the production update bound by its step count, not by seconds a loaded machine makes fewer steps of
BY_STEPS = dataclasses.replace(STAGE2_TRAIN, max_seconds=600.0)


@pytest.mark.slow
def test_the_production_update_learns_held_out_rankings(db, blobs, annotators, tmp_path):
    make_demonstrations(db, blobs, episodes=5)
    make_ranked_feedback(db, blobs, annotators[0], episodes=10, samples=4)
    publish_untrained(db, blobs)
    config = LearnerConfig(CATEGORY, min_new=1, tolerance=LENIENT, state_dir=tmp_path / "state")
    outcome = train_once(db, blobs, config, train_config=BY_STEPS)
    metrics = get_checkpoint(db, outcome.version).validation_metrics
    before, after = metrics["parent_scores"], metrics["scores"]
    assert after["comparisons"] >= 50
    assert after["preference_accuracy"] >= 0.65
    assert after["preference_accuracy"] >= before["preference_accuracy"] + 0.10
    # the gate's demonstration loss is the one stage 2 trains: the demonstrations' reward terms
    # (off in stage 2) are not counted, though the held-out demonstrations have flings
    assert after["demo_variety_xyz"] > 0 and "demo_reward_c" not in after and "demo_reward_c" not in before


@pytest.mark.slow
def test_fold_answers_train_the_fold_points(db, blobs, annotators, tmp_path):
    make_demonstrations(db, blobs, episodes=5)
    make_fold_feedback(db, blobs, annotators[0], episodes=10, samples=3)
    publish_untrained(db, blobs)
    outcome = train_once(db, blobs, LearnerConfig(CATEGORY, min_new=1, tolerance=LENIENT, state_dir=tmp_path / "state"),
                         train_config=BY_STEPS)
    metrics = get_checkpoint(db, outcome.version).validation_metrics
    before, after = metrics["parent_scores"], metrics["scores"]
    assert after["pointed"] >= 6
    assert after["point_error"] <= 0.5 * before["point_error"]
    assert after["action_accuracy"] > before["action_accuracy"]


def test_the_scorer_pass_computes_features_of_at_most_max_items_drawn_by_recency(db, blobs, annotators):
    from learner.datasets import FeedbackDataset, SplitRule, feedback_records
    from learner.scorer import comparisons
    from policy.ufonet import UFONet
    from tests.learner.store_data import CONFIG

    make_ranked_feedback(db, blobs, annotators[0], episodes=2, samples=5)
    records = feedback_records(db, CATEGORY, SplitRule(holdout_every=1000))["train"]
    dataset = FeedbackDataset(records, blobs, CONFIG, seed=0)
    every = comparisons(UFONet(CONFIG), dataset, half_life=200.0)
    assert len(every) == sum(len(r.comparisons) for r in records)
    newest = max(records, key=lambda r: r.annotation_id)
    # a half-life of a tenth of an answer: the draw of 1 is the newest answer
    one = comparisons(UFONet(CONFIG), dataset, half_life=0.1, max_items=1)
    assert len(one) == len(newest.comparisons) and bool((one.weights == 1).all())
