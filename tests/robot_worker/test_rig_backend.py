"""The rig backend end to end: a checkpoint-policy round run by ``foldloop worker --backend rig``'s
worker on the example lab rig (the simulator behind a camera and arms, its ground truth hidden:
frames segmented from RGB-D with the calibration file, no NOCS, no metrics), on SQLite and
PostgreSQL; its samples annotated and read by the learner's dataset; the rig opened once and
closed on every way out (an emergency stop hands the episode back and stops the worker)."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mocks import lab_rigs
from mocks.lab_rigs import calibration_file
from mocks.mock_rig import MockRig, publish_tiny, start

from factories import episode_samples, make_accounts, make_garment, round_episodes
from foldloop.cli import main
from learner.datasets import FeedbackDataset, SplitRule, feedback_records
from policy import TINY
from robot_worker.episode import EpisodeConfig
from robot_worker.rig import RigStopped, connected
from robot_worker.worker import Refused, RigHalted, Worker, WorkerConfig
from store.enums import Backend, EpisodeStatus, GarmentCategory, RoundPolicy, RoundStatus
from store.leasing import lease_next_sample, submit_annotation
from store.models import CollectionRound, Sample, WorkerHeartbeat

RIG = WorkerConfig(backend=Backend.rig, rig="mocks.lab_rigs:coarse", worker_id="lab-1", once=True,
                   poll_seconds=0.1, heartbeat_seconds=0.2, episode=EpisodeConfig(max_steps=2, max_unfold_steps=1))
GROUND_TRUTH = {"nocs", "vertex", "sim_state"}
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_a_checkpoint_round_runs_on_a_lab_rig_without_ground_truth(any_db, blobs, tmp_path):
    garment = make_garment(any_db)  # a real garment: no simulator template
    version = publish_tiny(any_db, blobs)
    collection_round = start(any_db, garment, episodes=2, backend=Backend.rig)
    calibration = calibration_file(tmp_path)
    lab_rigs.EVENTS.clear()
    worker = Worker(any_db, blobs, dataclasses.replace(RIG, calibration=calibration))
    worker.run()
    assert lab_rigs.EVENTS == ["connect", "close"]  # one rig for the worker's life, both episodes on it
    episodes = round_episodes(any_db, collection_round.id)
    assert [e.status in (EpisodeStatus.succeeded, EpisodeStatus.failed) for e in episodes] == [True, True]
    assert all(e.worker_id == "lab-1" and e.checkpoint_version == version for e in episodes)
    assert all(e.final_coverage is None and e.final_iou is None for e in episodes)  # nothing to measure them by
    for episode in episodes:
        samples = episode_samples(any_db, episode.id)
        assert samples and [s.step for s in samples] == list(range(len(samples)))
        for sample in samples:
            assert {"xyz", "rgb", "image", "depth", "mask", "pred_nocs"} <= set(sample.blobs)
            assert not GROUND_TRUTH & set(sample.blobs)
            assert sample.metrics_before is None and sample.metrics_after is None
            assert sample.prediction is not None and sample.checkpoint_version == version
            assert sample.camera["width"] == 160 and sample.camera["table_plane"] == [0.0, 0.0, 1.0, 0.0]
            assert sample.camera["calibration"]["file"] == "calibration.yaml"
            assert len(blobs.get_array(sample.blobs["xyz"])) == blobs.get_array(sample.blobs["mask"]).sum() > 100
    with any_db.session() as session:
        assert session.get(CollectionRound, collection_round.id).status is RoundStatus.done
        assert session.get(WorkerHeartbeat, "lab-1").backend is Backend.rig

    # a person annotates a sample of the rig, and the learner reads the answer
    annotator = make_accounts(any_db, annotators=1).annotators[0].id
    grant = lease_next_sample(any_db, annotator)
    xyz = blobs.get_array(_sample(any_db, grant.sample_id).blobs["xyz"])
    left, right = xyz[np.argmin(xyz[:, 0])], xyz[np.argmax(xyz[:, 0])]
    submit_annotation(any_db, blobs, grant.token, annotator,
                      {"action": "fling", "action_points": [left.tolist(), right.tolist()], "best_vs_all": False}, "k1")
    records = feedback_records(any_db, GarmentCategory.long_sleeve, SplitRule(holdout_every=1000))["train"]
    assert [r.sample_id for r in records] == [grant.sample_id]
    item = FeedbackDataset(records, blobs, TINY, seed=0)[0]
    assert item["xyz"].shape == (TINY.num_points, 3)


def _sample(db, sample_id):
    with db.session() as session:
        return session.get(Sample, sample_id)


class _StopsOnFling(lab_rigs.CountingLabRig):
    """The emergency stop is pressed as the first primitive starts, whichever it is."""

    def _move(self, points, motion):
        raise RigStopped("emergency stop pressed")


def stops_on_fling(settings):
    rig = lab_rigs.coarse(settings)
    return _StopsOnFling(rig.camera, rig.arms, rig.calibration)


def test_an_emergency_stop_hands_the_episode_back_closes_the_rig_and_stops_the_worker(db, blobs, tmp_path,
                                                                                        monkeypatch):
    monkeypatch.setattr(lab_rigs, "stops_on_fling", stops_on_fling, raising=False)
    publish_tiny(db, blobs)
    collection_round = start(db, make_garment(db), episodes=2, backend=Backend.rig)
    lab_rigs.EVENTS.clear()
    config = dataclasses.replace(RIG, rig="mocks.lab_rigs:stops_on_fling", calibration=calibration_file(tmp_path))
    with pytest.raises(RigHalted, match="the rig stopped: emergency stop pressed; episode 1 was handed back"):
        Worker(db, blobs, config).run()
    assert lab_rigs.EVENTS == ["connect", "close"]
    first, second, fresh = round_episodes(db, collection_round.id)
    assert first.status is EpisodeStatus.abandoned and second.status is fresh.status is EpisodeStatus.pending
    assert (fresh.seed, fresh.init_recipe) == (first.seed, first.init_recipe)


class _Crashes(lab_rigs.CountingLabRig):
    def observe(self):
        raise ZeroDivisionError("a bug in the lab's camera code")


def crashes(settings):
    rig = lab_rigs.coarse(settings)
    return _Crashes(rig.camera, rig.arms, rig.calibration)


def test_a_crash_hands_the_episode_back_and_closes_the_rig(db, blobs, tmp_path, monkeypatch):
    monkeypatch.setattr(lab_rigs, "crashes", crashes, raising=False)
    publish_tiny(db, blobs)
    collection_round = start(db, make_garment(db), episodes=1, backend=Backend.rig)
    lab_rigs.EVENTS.clear()
    config = dataclasses.replace(RIG, rig="mocks.lab_rigs:crashes", calibration=calibration_file(tmp_path))
    with pytest.raises(ZeroDivisionError):
        Worker(db, blobs, config).run()
    assert lab_rigs.EVENTS == ["connect", "close"]
    old, fresh = round_episodes(db, collection_round.id)
    assert old.status is EpisodeStatus.abandoned and fresh.status is EpisodeStatus.pending


def test_the_expert_is_refused_on_a_rig_in_words(db, blobs, tmp_path, monkeypatch):
    collection_round = start(db, make_garment(db), episodes=1, backend=Backend.sim, policy=RoundPolicy.expert)
    with db.transaction() as session:  # a round the store would refuse today, left from before the rule
        session.get(CollectionRound, collection_round.id).backend = Backend.rig
    config = dataclasses.replace(RIG, round_id=collection_round.id, calibration=calibration_file(tmp_path))
    with pytest.raises(Refused, match="reads the simulator's ground truth, which a lab's rig has none of"):
        Worker(db, blobs, config).run()
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", db.url)
    result = CliRunner().invoke(main, ["rounds", "start", "--category", "long_sleeve", "--episodes", "1",
                                       "--backend", "rig", "--policy", "expert"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "not on rig: it reads the simulator's ground truth" in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["--backend", "rig"], "the rig backend needs the lab's rig factory: --rig MODULE:FACTORY (or FOLDLOOP_RIG)"),
    (["--backend", "rig", "--rig", "nosuch:make"], "no module named 'nosuch'"),
    (["--backend", "sim", "--rig", "mocks.lab_rigs:coarse"], "--rig names a lab's rig; it is for --backend rig"),
    (["--backend", "rig", "--rig", "mocks.lab_rigs:coarse", "--calibration", "missing.yaml"],
     "cannot read the calibration missing.yaml"),
])
def test_the_worker_cli_refuses_a_rig_it_cannot_run_in_one_line(db, monkeypatch, args, message):
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", db.url)
    monkeypatch.delenv("FOLDLOOP_RIG", raising=False)
    result = CliRunner().invoke(main, ["worker", "--once", *args])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    (line,) = result.output.strip().splitlines()
    assert line.startswith("Error: ") and message in line


def test_the_worker_finds_its_rig_in_the_environment(db, monkeypatch, tmp_path):
    """FOLDLOOP_RIG names the rig (here one that does not connect: the worker says so and stops)."""
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", db.url)
    monkeypatch.setenv("FOLDLOOP_RIG", "mocks.lab_rigs:unplugged_connect")
    monkeypatch.setattr(lab_rigs, "unplugged_connect", _unplugged_connect, raising=False)
    result = CliRunner().invoke(main, ["worker", "--once", "--backend", "rig",
                                       "--calibration", str(calibration_file(tmp_path))])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1] == (
        "Error: the rig could not be opened: connect() raised ConnectionRefusedError: arm controller 10.0.0.2")


class _NoController(lab_rigs.CountingLabRig):
    def connect(self):
        raise ConnectionRefusedError("arm controller 10.0.0.2")


def _unplugged_connect(settings):
    rig = lab_rigs.coarse(settings)
    return _NoController(rig.camera, rig.arms, rig.calibration)


@pytest.mark.slow
def test_ctrl_c_finishes_the_step_hands_the_episode_back_and_closes_the_rig(db, blobs, tmp_path):
    """``foldloop worker --backend rig`` as a process, interrupted (SIGINT) once it logged a step."""
    publish_tiny(db, blobs)
    collection_round = start(db, make_garment(db), episodes=1, backend=Backend.rig)
    env = {**os.environ, "FOLDLOOP_DATABASE_URL": db.url, "FOLDLOOP_BLOB_DIR": str(tmp_path / "blobs"),
           "FOLDLOOP_RIG": "mocks.lab_rigs:coarse", "PYTHONPATH": f"{ROOT}{os.pathsep}{ROOT / 'tests'}"}
    command = [str(Path(sys.executable).parent / "foldloop"), "worker", "--backend", "rig", "--worker-id", "lab-2",
               "--calibration", str(calibration_file(tmp_path)), "--max-steps", "8", "--heartbeat", "0.5"]
    worker = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    (episode,) = round_episodes(db, collection_round.id)
    deadline = time.monotonic() + 120
    while not episode_samples(db, episode.id):
        assert worker.poll() is None and time.monotonic() < deadline, worker.stdout.read()
        time.sleep(0.05)
    worker.send_signal(signal.SIGINT)
    log = worker.communicate(timeout=120)[0]
    assert worker.returncode == 0 and "got SIGINT: finishing the step in flight" in log, log
    assert "Traceback" not in log and log.index("given back") < log.index("rig closed")
    old, fresh = round_episodes(db, collection_round.id)
    assert old.status is EpisodeStatus.abandoned and fresh.status is EpisodeStatus.pending


class _ContextRig(MockRig):
    """A rig that is its own context manager, as LeRobot's robots are."""

    def __init__(self) -> None:
        super().__init__()
        self.events: list[str] = []

    def __enter__(self):
        self.events.append("enter")
        return self

    def __exit__(self, kind, error, traceback):
        self.events.append(f"exit {kind.__name__ if kind else None}")
        return False


def test_a_context_manager_rig_is_entered_once_and_exited_on_every_way_out():
    rig = _ContextRig()
    with connected(rig):
        pass
    with pytest.raises(RigStopped), connected(rig):
        raise RigStopped("emergency stop")
    assert rig.events == ["enter", "exit None", "enter", "exit RigStopped"]
