"""The demonstration and feedback datasets against hand-made store contents."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.datasets import (
    CANT_TELL,
    HAS_POINTS,
    HAS_REWARD,
    DemonstrationDataset,
    FeedbackDataset,
    SplitRule,
    collate,
    demo_records,
    feedback_records,
    make_loader,
)
from learner.losses import ACTION_CODES, COMPARISON_CODES
from policy import keys
from robot_worker.sim.metrics import REWARD_SCALE
from store.enums import ActionType, AnnotationAction, ComparisonLabel, GarmentCategory, RoundPolicy, Split
from store.leasing import amend_annotation
from tests.learner.store_data import (
    CONFIG,
    add_garment,
    annotate,
    log_expert_episode,
    log_policy_sample,
    shirt_nocs,
    start_episodes,
)


@pytest.fixture
def db(any_db):
    """This module's store on both databases: the learner reads it with queries of its own."""
    return any_db

CATEGORY = GarmentCategory.long_sleeve


@pytest.fixture
def demos(db, blobs):
    """Five expert episodes (two garments: train, test) and one UFONet episode."""
    rng = np.random.default_rng(0)
    train, test = add_garment(db, "ls-train", Split.train), add_garment(db, "ls-test", Split.test)
    episodes = start_episodes(db, [train, test], 5, RoundPolicy.expert)
    for episode in episodes:
        log_expert_episode(db, blobs, episode, rng)
    log_policy_sample(db, blobs, start_episodes(db, [train], 1, RoundPolicy.checkpoint)[0], 0, rng)
    return episodes


def test_demonstrations_are_the_expert_rounds_split_by_garment_and_episode(db, blobs, demos):
    parts = demo_records(db, CATEGORY, SplitRule(holdout_every=4))
    train, validation = parts["train"], parts["validation"]
    assert len(train) + len(validation) == 5 * 4  # the UFONet round's sample is no demonstration
    test_garment = {d.garment_id for d in validation} - {d.garment_id for d in train}
    assert test_garment, "the test garment's episodes must all be held out"
    assert {d.episode_id for d in train}.isdisjoint({d.episode_id for d in validation})
    assert all(d.episode_id % 4 != 3 for d in train)
    assert not demo_records(db, GarmentCategory.short_sleeve, SplitRule())["train"]


def test_demonstration_items_carry_the_expert_targets(db, blobs, demos):
    records = demo_records(db, CATEGORY, SplitRule())["train"]
    dataset = DemonstrationDataset(records, blobs, CONFIG, seed=3)
    fling, fold1 = dataset[0], dataset[2]
    n = CONFIG.num_points
    assert fling[keys.XYZ].shape == (n, 3) and fling[keys.NOCS_TARGET].shape == (n, 3)
    # the sampled points' NOCS are the ground truth of exactly those points
    np.testing.assert_allclose(fling[keys.NOCS_TARGET].numpy(), shirt_nocs(fling[keys.XYZ].numpy()), atol=1e-6)
    assert int(fling[keys.ACTION]) == ACTION_CODES[ActionType.fling] and float(fling[keys.SMOOTHED]) == 0.0
    # the fling pair's NOCS target is the ground truth at the grasped points
    np.testing.assert_allclose(fling[keys.FLING_NOCS].numpy(), shirt_nocs(fling[keys.FLING_XYZ].numpy()), atol=1e-6)
    assert fling[keys.FLING_NOCS][:, 1].min() > 0.8  # shoulders
    # R_C, R_A from the metrics before and after: canonicalisation fell 0.1, alignment 0.05
    assert float(fling[HAS_REWARD]) == 1.0
    assert float(fling[keys.SIM_R_C_TARGET][0]) == pytest.approx(0.1 / REWARD_SCALE, rel=1e-5)
    assert float(fling[keys.SIM_R_A_TARGET][0]) == pytest.approx(0.05 / REWARD_SCALE, rel=1e-5)
    assert torch.equal(fling[keys.SIM_PAIRS][0], fling[keys.FLING_XYZ])
    # fold1 (the garment smooth, coverage 0.9): pick (left, right) then place (left, right) in the store's order
    assert int(fold1[keys.ACTION]) == ACTION_CODES[ActionType.fold1] and float(fold1[keys.SMOOTHED]) == 1.0
    assert float(fold1[HAS_POINTS]) == 1.0 and float(fold1[HAS_REWARD]) == 0.0
    logged = np.asarray(records[2].points, np.float32)
    np.testing.assert_allclose(fold1[keys.POINTS_TARGET].numpy(), logged.reshape(2, 2, 3))
    # fold2's garment is folded (coverage 0.7), not smooth, though it is in the folding stage
    assert float(dataset[3][keys.SMOOTHED]) == 0.0
    # a fixed seed samples the same points again; training (no seed) samples afresh
    assert torch.equal(dataset[0][keys.XYZ], fling[keys.XYZ])
    fresh = DemonstrationDataset(records, blobs, CONFIG)
    assert not torch.equal(fresh[0][keys.XYZ], fresh[0][keys.XYZ])


@pytest.fixture
def feedback(db, blobs, annotators):
    """Six annotated UFONet samples of one episode on the train garment."""
    rng = np.random.default_rng(1)
    garment = add_garment(db, "ls-train", Split.train)
    episode = start_episodes(db, [garment], 1, RoundPolicy.checkpoint)[0]
    return [log_policy_sample(db, blobs, episode, step, rng) for step in range(6)]


def test_feedback_drops_cant_tell_superseded_and_invalid_and_keeps_every_annotator(db, blobs, feedback, annotators):
    a, b, c = annotators
    first = annotate(db, feedback[0], a, ["first_better", "cant_tell", "equal"])
    annotate(db, feedback[0], b, ["second_better"])  # a second annotator on the same sample
    old = annotate(db, feedback[1], a, ["first_better"])
    amended = amend_annotation(db, blobs, old.id, a, {
        "action": "fling", "action_points": old.action_points,
        "comparisons": [{"first": old.comparisons[0]["first"], "second": old.comparisons[0]["second"],
                         "label": "second_better"}]}, "amend-1")
    annotate(db, feedback[2], c, [], action=AnnotationAction.invalid)
    annotate(db, feedback[3], c, ["cant_tell"])
    records = feedback_records(db, CATEGORY, SplitRule(holdout_every=1000))["train"]
    by_id = {r.annotation_id: r for r in records}
    assert old.id not in by_id and amended.id in by_id  # the correction counts, not the original
    assert [label for *_, label in by_id[amended.id].comparisons] == [COMPARISON_CODES[ComparisonLabel.second_better]]
    assert [label for *_, label in by_id[first.id].comparisons] == [
        COMPARISON_CODES[ComparisonLabel.first_better], COMPARISON_CODES[ComparisonLabel.equal]]
    assert sorted(r.sample_id for r in records) == sorted([feedback[0].id, feedback[0].id, feedback[1].id,
                                                            feedback[3].id])
    assert all(r.action is not ActionType.done for r in records)  # invalid answers are left out
    assert next(r for r in records if r.sample_id == feedback[3].id).comparisons == ()
    # up_to_annotation: the watermark a checkpoint records
    assert [r.annotation_id for r in feedback_records(db, CATEGORY, SplitRule(1000), up_to_annotation=first.id)["train"]] == [first.id]


def test_feedback_items_expand_best_vs_all_and_pad_with_cant_tell(db, blobs, feedback, annotators):
    own = [[0.3, 0.2, 0.01], [-0.3, 0.2, 0.01]]
    annotate(db, feedback[0], annotators[0], ["equal"], best_vs_all=True, points=own)
    annotate(db, feedback[1], annotators[0], ["first_better"])
    dataset = FeedbackDataset(feedback_records(db, CATEGORY, SplitRule(1000))["train"], blobs, CONFIG, seed=0)
    item = dataset[0]
    assert item[keys.PREF_PAIRS1].shape == (1 + 28, 2, 3)  # one ranking + one per candidate pair
    best = item[keys.PREF_LABELS][1:]
    assert (best == COMPARISON_CODES[ComparisonLabel.first_better]).all()
    assert torch.allclose(item[keys.PREF_PAIRS1][1:], torch.tensor(own).expand(28, 2, 3))
    assert torch.allclose(item[keys.FLING_XYZ], torch.tensor(own))
    batch = collate([dataset[0], dataset[1]])
    assert batch[keys.PREF_LABELS].shape == (2, 29)
    assert (batch[keys.PREF_LABELS][1, 1:] == CANT_TELL).all()  # padding is left out of every loss
    assert batch[keys.XYZ].shape == (2, CONFIG.num_points, 3)


def test_feedback_split_holds_out_whole_episodes_and_test_garments(db, blobs, annotators):
    rng = np.random.default_rng(2)
    train, test = add_garment(db, "ls-train", Split.train), add_garment(db, "ls-test", Split.test)
    episodes = start_episodes(db, [train, test], 6, RoundPolicy.checkpoint)  # garments alternate
    for episode in episodes:
        for step in range(2):
            annotate(db, log_policy_sample(db, blobs, episode, step, rng), annotators[0], ["first_better"])
    rule = SplitRule(holdout_every=3)
    parts = feedback_records(db, CATEGORY, rule)
    by_part = {name: {r.episode_id for r in records} for name, records in parts.items()}
    assert by_part["train"].isdisjoint(by_part["validation"])
    assert {episodes[1].id, episodes[3].id, episodes[5].id} <= by_part["validation"]  # the test garment's
    assert {e.id for e in episodes if e.id % 3 == 2} <= by_part["validation"]
    assert len(parts["train"]) + len(parts["validation"]) == 12
    assert by_part["train"]
    assert rule.to_dict()["holdout_every"] == 3
    with pytest.raises(ValueError, match="holdout_every"):
        SplitRule(holdout_every=1)


def test_recency_weights_favour_new_annotations_and_the_pool_loads_in_parallel(db, blobs, feedback, annotators):
    for sample in feedback:
        annotate(db, sample, annotators[0], ["first_better"])
    dataset = FeedbackDataset(feedback_records(db, CATEGORY, SplitRule(1000))["train"], blobs, CONFIG)
    weights = dataset.recency_weights(half_life=2)
    newest = int(np.argmax([r.annotation_id for r in dataset.records]))
    assert float(weights[newest]) == 1.0 and float(weights.min()) == pytest.approx(0.5 ** 2.5)
    batches = list(make_loader(dataset, batch_size=3, num_workers=1))
    assert [b[keys.XYZ].shape[0] for b in batches] == [3, 3]
