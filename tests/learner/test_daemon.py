"""The stage-2 daemon: it trains when due, gates, publishes or rejects, and survives SIGKILL."""

from __future__ import annotations

import dataclasses
import signal
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from learner.daemon import LearnerConfig, due, finish_pending, run, train_once, watermark_of
from learner.datasets import SplitRule
from learner.evaluation import GateTolerance, gate, paired_noise
from store.checkpoints import current_checkpoint, request_training
from store.enums import CheckpointStatus
from store.models import AuditEvent, Checkpoint
from tests.learner.store_data import (
    CATEGORY,
    KILL_TRAIN,
    LENIENT,
    make_demonstrations,
    make_feedback,
    publish_untrained,
    run_python,
)

HARNESS = Path(__file__).with_name("kill_harness.py")


@pytest.fixture
def store(db, blobs, annotators):
    make_demonstrations(db, blobs, episodes=3)
    make_feedback(db, blobs, annotators[0], samples=3, episodes=2)  # 6 annotations
    publish_untrained(db, blobs)
    return db, blobs


def config(tmp_path: Path, **overrides) -> LearnerConfig:
    return LearnerConfig(CATEGORY, **{"min_new": 4, "train": KILL_TRAIN, "tolerance": LENIENT,
                                      "state_dir": tmp_path / "state", **overrides})


def test_the_gate_compares_every_shared_score_within_its_tolerance():
    tolerance = GateTolerance(accuracy=0.05, demo_loss_fraction=0.1)
    current = {"preference_accuracy": 0.70, "action_accuracy": 0.9, "demo_loss": 2.0}
    assert gate({"preference_accuracy": 0.66, "action_accuracy": 0.9, "demo_loss": 2.19}, current, tolerance) == []
    reasons = gate({"preference_accuracy": 0.60, "action_accuracy": 0.9, "demo_loss": 2.3}, current, tolerance)
    assert [r.split()[0] for r in reasons] == ["preference_accuracy", "demo_loss"]
    assert gate({"demo_loss": 1.0}, current, tolerance) == []  # no held-out feedback: not compared
    assert gate({**current, "demo_loss": float("nan")}, current, tolerance)


def test_a_drop_within_the_paired_noise_of_the_held_out_items_is_no_rejection():
    tolerance = GateTolerance(accuracy=0.05, demo_loss_fraction=0.1)
    current_units = {"preference_accuracy": [1.0] * 35 + [0.0] * 15}  # 0.70 on 50 held-out comparisons
    # 8 comparisons now wrong and 4 now right, in no pattern: 0.62, within the noise of 50 pairs
    noisy = [0.0] * 8 + [1.0] * 27 + [1.0] * 4 + [0.0] * 11
    noise = paired_noise({"preference_accuracy": noisy}, current_units)
    assert noise["preference_accuracy"] > 0.08
    candidate, current = {"preference_accuracy": float(np.mean(noisy))}, {"preference_accuracy": 0.70}
    assert gate(candidate, current, tolerance) and gate(candidate, current, tolerance, noise) == []
    # every held-out batch's demonstration loss 30 % higher: a real drop, whatever its spread
    worse = paired_noise({"demo_loss": [1.3 * x for x in (2.0, 2.2, 1.8, 2.1)]}, {"demo_loss": [2.0, 2.2, 1.8, 2.1]})
    assert [r.split()[0] for r in gate({"demo_loss": 2.6}, {"demo_loss": 2.0}, tolerance, worse)] == ["demo_loss"]


def test_the_daemon_trains_when_due_and_publishes_with_its_summary(store, tmp_path):
    db, blobs = store
    cfg = config(tmp_path)
    assert due(db, dataclasses.replace(cfg, min_new=7)) is None  # 6 annotations, 7 asked for
    assert "6 new annotations" in due(db, cfg)
    run(db, blobs, cfg, once=True)
    current = current_checkpoint(db, CATEGORY)
    assert current.version == 2 and current.parent_version == 1
    summary = current.training_summary
    assert summary["steps"] == KILL_TRAIN.max_steps and summary["annotations"] > 0
    assert watermark_of(current) > 0 and summary["split"]["holdout_every"] == 5
    assert set(current.validation_metrics["scores"]) >= {"demo_loss", "preference_accuracy", "action_accuracy"}
    gate_record = current.validation_metrics["gate"]
    assert {key: gate_record[key] for key in ("decision", "reasons", "tolerance")} == {
        "decision": "publish", "reasons": [], "tolerance": LENIENT.to_dict()}
    assert set(gate_record["noise"]) == {"demo_loss", "preference_accuracy", "action_accuracy"}
    assert due(db, cfg) is None  # nothing new since v2
    assert not cfg.state_path.exists()
    request_training(db, CATEGORY, actor="operator")  # "train now" on the checkpoints page
    assert "train now" in due(db, cfg)


def test_a_candidate_made_worse_on_purpose_is_rejected_with_its_reason(store, tmp_path):
    db, blobs = store
    cfg = config(tmp_path, tolerance=GateTolerance())
    # a learning rate far too large wrecks the network in five steps
    outcome = train_once(db, blobs, cfg, train_config=dataclasses.replace(KILL_TRAIN, lr=5.0))
    assert not outcome.published and any("demo_loss" in reason for reason in outcome.reasons)
    assert current_checkpoint(db, CATEGORY).version == 1
    with db.session() as session:
        rejected = session.scalar(select(Checkpoint).where(Checkpoint.version == outcome.version))
        event = session.scalar(select(AuditEvent).where(AuditEvent.action == "checkpoint.reject"))
    assert rejected.status is CheckpointStatus.rejected
    assert rejected.validation_metrics["gate"]["decision"] == "reject"
    assert "demo_loss" in event.details["reason"]
    assert set(outcome.seconds) == {"data", "train", "scorer", "validation", "publish"}


def _kill(db, blobs, tmp_path: Path, when: str) -> None:
    done = run_python([str(HARNESS), db.url, str(blobs.root), str(tmp_path / "state"), when])
    assert done.returncode == -signal.SIGKILL, done.stderr[-2000:]


@pytest.mark.slow
def test_sigkill_during_training_leaves_no_checkpoint_and_the_restart_resumes(store, tmp_path):
    db, blobs = store
    _kill(db, blobs, tmp_path, "train")
    with db.session() as session:
        assert session.scalars(select(Checkpoint.version)).all() == [1]  # nothing half-visible
    cfg = config(tmp_path)
    assert cfg.state_path.is_file()
    outcome = train_once(db, blobs, cfg)
    assert outcome.train.resumed_from == 2 and outcome.train.steps == KILL_TRAIN.max_steps
    assert outcome.published and current_checkpoint(db, CATEGORY).version == 2


@pytest.mark.slow
def test_sigkill_during_publish_leaves_the_old_current_and_the_restart_finishes(store, tmp_path):
    db, blobs = store
    _kill(db, blobs, tmp_path, "publish")
    assert current_checkpoint(db, CATEGORY).version == 1  # workers still load v1
    with db.session() as session:
        left = session.scalar(select(Checkpoint).where(Checkpoint.version == 2))
    assert left.status is CheckpointStatus.candidate and left.validation_metrics["gate"]["decision"] == "publish"
    assert finish_pending(db, CATEGORY) == [2]
    assert current_checkpoint(db, CATEGORY).version == 2
    assert finish_pending(db, CATEGORY) == []


def test_a_training_the_data_cannot_support_is_logged_not_fatal(db, blobs, annotators, tmp_path, caplog):
    publish_untrained(db, blobs)
    make_feedback(db, blobs, annotators[0], samples=2)  # episode 1: held out by 1 in 2, no demonstrations
    cfg = config(tmp_path, min_new=1, split=SplitRule(holdout_every=2))
    run(db, blobs, cfg, once=True)
    assert "nothing to train on" in caplog.text
    assert current_checkpoint(db, CATEGORY).version == 1


def test_loss_term_overrides_from_the_command_line_reach_the_training(store, tmp_path):
    from click.testing import CliRunner

    from foldloop.cli import main

    db, blobs = store
    env = {"FOLDLOOP_DATABASE_URL": db.url, "FOLDLOOP_BLOB_DIR": str(blobs.root)}
    args = ["learner", "--category", CATEGORY.value, "--min-new", "1", "--once", "--steps", "2", "--batch-size", "2",
            "--eval-episodes", "0", "--state-dir", str(tmp_path / "state"), "--scorer-steps", "7"]
    refused = CliRunner().invoke(main, [*args, "--term", "demo.reward=0"], env=env)
    assert refused.exit_code == 1 and "unknown loss terms ['reward']" in refused.output
    assert current_checkpoint(db, CATEGORY).version == 1  # nothing trained
    result = CliRunner().invoke(main, [*args, "--term", "feedback.nocs=3", "--term", "demo.reward_a=0.5"], env=env)
    assert result.exit_code == 0, result.output
    with db.session() as session:
        summary = session.scalar(select(Checkpoint).where(Checkpoint.version == 2)).training_summary
    # the stage-2 default (reward_c 0) stays where the command line says nothing of it
    assert summary["train_config"]["demo_terms"] == {"reward_c": 0.0, "reward_a": 0.5}
    assert summary["train_config"]["feedback_terms"] == {"nocs": 3.0}
    assert summary["scorer"]["steps"] == 7


def test_a_rejected_candidate_is_not_retrained_from_the_same_data(store, annotators, tmp_path):
    db, blobs = store
    cfg = config(tmp_path, tolerance=GateTolerance())
    outcome = train_once(db, blobs, cfg, train_config=dataclasses.replace(KILL_TRAIN, lr=5.0))  # wrecked
    assert not outcome.published
    assert due(db, cfg) is None  # the same 6 annotations again would make the same candidate
    make_feedback(db, blobs, annotators[1], samples=4, seed=7)
    assert "4 new annotations since v2's data" in due(db, cfg)


def test_the_newest_trainings_data_counts_whatever_became_of_it(any_db, blobs, tmp_path):
    """``due``'s reads (the checkpoints' watermarks, the annotations past them) on both databases."""
    from factories import make_accounts

    from learner.daemon import latest_annotation, tried_watermark
    from store.checkpoints import add_checkpoint, reject_checkpoint

    annotator = make_accounts(any_db, annotators=1).annotators[0].id
    make_feedback(any_db, blobs, annotator, samples=3)
    publish_untrained(any_db, blobs)
    assert tried_watermark(any_db, CATEGORY) == (0, 1)
    assert "3 new annotations since v1" in due(any_db, config(tmp_path, min_new=3))
    newest = latest_annotation(any_db, CATEGORY)
    rejected = add_checkpoint(any_db, blobs, b"weights", category=CATEGORY, config_name="tiny", parent_version=1,
                              training_summary={"annotation_watermark": newest})
    reject_checkpoint(any_db, rejected.version, actor="test", reason="worse")
    assert tried_watermark(any_db, CATEGORY) == (newest, rejected.version)
    assert due(any_db, config(tmp_path, min_new=1)) is None
