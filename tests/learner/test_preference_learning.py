"""Learnability of the production stage-2 update: trained on comparisons whose labels follow a
known rule (the wider grasp is the better fling), it must rank held-out comparisons, from
episodes it never saw, better than the checkpoint it started from. Before the scorer pass and
the demonstrations' reward terms at 0, the same update left held-out accuracy near chance
(0.37 -> 0.48-0.53 here)."""

from __future__ import annotations

import pytest

from learner.daemon import LearnerConfig, train_once
from learner.evaluation import GateTolerance
from store.checkpoints import get_checkpoint
from tests.learner.store_data import CATEGORY, make_demonstrations, make_ranked_feedback, publish_untrained


@pytest.mark.slow
def test_the_production_update_learns_held_out_rankings(db, blobs, annotators, tmp_path):
    make_demonstrations(db, blobs, episodes=5)
    make_ranked_feedback(db, blobs, annotators[0], episodes=10, samples=4)
    publish_untrained(db, blobs)
    config = LearnerConfig(CATEGORY, min_new=1, tolerance=GateTolerance(accuracy=1.0, demo_loss_fraction=100.0),
                           state_dir=tmp_path / "state")
    outcome = train_once(db, blobs, config)
    metrics = get_checkpoint(db, outcome.version).validation_metrics
    before, after = metrics["parent_scores"], metrics["scores"]
    assert after["comparisons"] >= 50
    assert after["preference_accuracy"] >= 0.65
    assert after["preference_accuracy"] >= before["preference_accuracy"] + 0.10
    # the gate's demonstration loss is the one stage 2 trains: the demonstrations' reward terms
    # (off in stage 2) are not counted, though the held-out demonstrations have flings
    assert after["demo_variety_xyz"] > 0 and "demo_reward_c" not in after and "demo_reward_c" not in before
