"""Stage 1 end to end on the simulator, and the simulation evaluation with its rollback."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from learner.datasets import SplitRule
from learner.fling_stage import FlingStageConfig
from learner.pretrain import PretrainConfig, _pretrain_round, collect, pretrain
from learner.sim_eval import SimEvalConfig, check_current, worse_by
from learner.scorer import ScorerConfig
from learner.train import TrainConfig
from store.checkpoints import add_checkpoint, current_checkpoint, load_checkpoint_bytes, publish_checkpoint, record_metrics
from store.enums import CheckpointStatus, RoundPolicy, RoundStatus
from store.errors import Conflict
from store.models import AuditEvent, Checkpoint
from store.rounds import change_round
from tests.learner.store_data import CATEGORY, publish_untrained, register_sim_garments

SIM = SimEvalConfig(episodes=1, max_steps=2, sim_spacing=0.05)


@pytest.mark.slow
def test_stage1_on_a_handful_of_expert_episodes_beats_the_untrained_network(db, blobs, tmp_path):
    register_sim_garments(db)
    config = PretrainConfig(CATEGORY, episodes=3, max_steps=4, sim_spacing=0.05, sim_eval=None,
                            split=SplitRule(holdout_every=3), state_dir=tmp_path,
                            fling=FlingStageConfig(states=3, pairs=2, scorer=ScorerConfig(steps=5)),
                            train=TrainConfig(max_steps=15, batch_size=4, lr=1e-3, save_every=10, accelerator="cpu"))
    assert collect(db, blobs, config) == 3
    assert collect(db, blobs, config) == 0  # a restarted pretrain collects only what is missing
    result = pretrain(db, blobs, config)
    assert result.version == 1 and current_checkpoint(db, CATEGORY).version == 1
    assert result.scores["demo_loss"] < result.untrained_scores["demo_loss"]
    summary = current_checkpoint(db, CATEGORY).training_summary
    assert summary["stage"] == 1 and summary["steps"] == 15 and summary["demonstrations"] > 0
    assert summary["held_out"]["demonstrations"] > 0
    # stage 1b flung two pairs from each of three logged states in the simulator, and kept nothing after
    fling = summary["fling_stage"]
    assert fling["states"] == 3 and fling["flings"] == 6 and fling["held_out_states"] >= 1
    assert 0 < fling["losses"]["scorer/items"] <= 6 - 2 * fling["held_out_states"]
    assert not list(tmp_path.glob("fling-*"))
    with pytest.raises(Conflict, match="already has checkpoints"):
        pretrain(db, blobs, config)


def _record_sim(db, version: int, score: float) -> None:
    record_metrics(db, version, "sim", {"coverage_after_unfolding": score, "iou_after_unfolding": score,
                                        "success_rate": score, "config": SIM.to_dict()}, actor="test")


def _child_of(db, blobs, parent: int) -> int:
    data = load_checkpoint_bytes(db, blobs, parent)
    child = add_checkpoint(db, blobs, data, category=CATEGORY, config_name="tiny", parent_version=parent)
    publish_checkpoint(db, child.version, actor="test")
    return child.version


@pytest.mark.slow
def test_a_checkpoint_worse_in_simulation_than_its_parent_is_rolled_back(db, blobs):
    register_sim_garments(db)
    parent = publish_untrained(db, blobs)
    _record_sim(db, parent, 1.0)  # the parent unfolded and folded everything
    child = _child_of(db, blobs, parent)
    assert check_current(db, blobs, CATEGORY, SIM) == parent
    assert current_checkpoint(db, CATEGORY).version == parent
    with db.session() as session:
        retired = session.scalar(select(Checkpoint).where(Checkpoint.version == child))
        event = session.scalar(select(AuditEvent).where(AuditEvent.action == "checkpoint.sim_rollback"))
    assert retired.status is CheckpointStatus.retired
    assert retired.validation_metrics["sim"]["episodes"] == 1  # really evaluated, and recorded
    assert event.details["back_to"] == parent and event.details["reasons"]


@pytest.mark.slow
def test_a_checkpoint_no_worse_than_its_parent_stays(db, blobs):
    register_sim_garments(db)
    parent = publish_untrained(db, blobs)
    _record_sim(db, parent, 0.0)
    child = _child_of(db, blobs, parent)
    assert check_current(db, blobs, CATEGORY, SIM) is None
    assert current_checkpoint(db, CATEGORY).version == child


def test_worse_by_names_each_score_beyond_the_tolerance():
    parent = {"coverage_after_unfolding": 0.8, "iou_after_unfolding": 0.6, "success_rate": 0.5}
    child = {"coverage_after_unfolding": 0.7, "iou_after_unfolding": 0.58, "success_rate": 0.5}
    assert [r.split()[0] for r in worse_by(child, parent, 0.05)] == ["coverage_after_unfolding"]
    assert worse_by(parent, child, 0.05) == []
    broken = {**parent, "success_rate": float("nan")}  # a NaN score never passes, either side
    assert [r.split()[0] for r in worse_by(broken, parent, 0.05)] == ["success_rate"]
    assert [r.split()[0] for r in worse_by(parent, broken, 0.05)] == ["success_rate"]


def _scores(success: list[bool], seed: int = 10_000) -> dict:
    coverage = [0.8] * len(success)
    return {"coverage_after_unfolding": 0.8, "iou_after_unfolding": 0.5, "success_rate": float(np.mean(success)),
            "seed": seed, "per_episode": {"coverage": coverage, "iou": [0.5] * len(success), "success": success}}


def test_a_drop_within_the_paired_noise_of_the_same_episodes_is_no_rollback():
    parent = _scores([True] * 6 + [False] * 6)
    # one fold in 12 that landed otherwise: 1/12 lower, within the paired interval of its episodes
    one_off = _scores([True] * 5 + [False] * 7)
    assert worse_by(one_off, parent, 0.05) == []
    # five of the parent's six folds lost: beyond any noise of 12 paired episodes
    worse = _scores([True] + [False] * 11)
    assert [r.split()[0] for r in worse_by(worse, parent, 0.05)] == ["success_rate"]
    # not the same episodes: no pairing, the tolerance alone decides
    assert [r.split()[0] for r in worse_by(_scores([True] * 5 + [False] * 7, seed=1), parent, 0.05)] == ["success_rate"]


def test_an_interrupted_pretrain_goes_on_with_its_round(db, tmp_path):
    register_sim_garments(db)
    config = PretrainConfig(CATEGORY, episodes=4, state_dir=tmp_path)
    first = _pretrain_round(db, config)
    assert first.target_episodes == 4 and first.policy is RoundPolicy.expert and first.name == "pretrain long_sleeve"
    assert _pretrain_round(db, config).id == first.id  # not a second round
    change_round(db, first.id, "pause", actor="operator")
    resumed = _pretrain_round(db, config)
    assert resumed.id == first.id and resumed.status is RoundStatus.running
    change_round(db, first.id, "abort", actor="operator")  # nothing finished: all four again, in a new round
    assert _pretrain_round(db, config).target_episodes == 4
