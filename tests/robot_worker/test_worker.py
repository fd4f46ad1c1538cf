"""The worker in this process: rounds end to end (simulator and mock rig), checkpoints reloaded
hot or kept when a new one is broken, round pause / resume / abort mid-episode, heartbeats."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from click.testing import CliRunner
from factories import episode_samples, round_episodes
from mocks.mock_rig import MockRig, publish_tiny, sim_garment, start

from foldloop.cli import main
from robot_worker.episode import EpisodeConfig
from robot_worker.rig import ACTION_POINT_COUNTS
from robot_worker.worker import Refused, Worker, WorkerConfig
from store.checkpoints import add_checkpoint, publish_checkpoint
from store.enums import ActionType, Backend, EpisodeStatus, GarmentCategory, RoundPolicy, RoundStatus
from store.models import CollectionRound, WorkerHeartbeat
from store.rounds import change_round

FAST = WorkerConfig(backend=Backend.sim, worker_id="w1", once=True, poll_seconds=0.1, heartbeat_seconds=0.2,
                    episode=EpisodeConfig(max_steps=2, max_unfold_steps=1), sim_spacing=0.035, image_scale=0.25)
FINISHED = {EpisodeStatus.succeeded, EpisodeStatus.failed}
OBSERVATION_ARRAYS = {"xyz", "rgb", "image", "depth", "mask", "nocs", "vertex", "sim_state"}


def _mock_worker(db, blobs, rigs, **config):
    """A worker whose n-th claimed episode runs on ``rigs[n]``."""
    claimed = iter(rigs)
    return Worker(db, blobs, dataclasses.replace(FAST, **config), make_rig=lambda _claim: next(claimed))


def test_one_worker_runs_a_round_of_three(any_db, blobs):
    """Every episode finished once by this worker, every step logged once with the contract's
    arrays and the checkpoint version, the prediction's per-point arrays beside them."""
    garment = sim_garment(any_db)
    version = publish_tiny(any_db, blobs)
    collection_round = start(any_db, garment, episodes=3)
    _mock_worker(any_db, blobs, [MockRig(seed=i) for i in range(3)]).run()
    episodes = round_episodes(any_db, collection_round.id)
    assert all(e.status in FINISHED for e in episodes)
    assert all(e.worker_id == "w1" and e.checkpoint_version == version and e.steps == 2 for e in episodes)
    for episode in episodes:
        samples = episode_samples(any_db, episode.id)
        assert [s.step for s in samples] == list(range(len(samples))) and len(samples) >= 2
        for sample in samples:
            assert OBSERVATION_ARRAYS | {"pred_nocs", "pred_index"} <= set(sample.blobs)
            assert sample.checkpoint_version == version and sample.prediction is not None
            assert set(sample.camera) == {"intrinsics", "extrinsics", "width", "height"}
            assert 0.0 <= sample.metrics_before["coverage"] and "fold2" in sample.metrics_after
    with any_db.session() as session:
        assert session.get(CollectionRound, collection_round.id).status is RoundStatus.done
        beat = session.get(WorkerHeartbeat, "w1")
        assert beat.state == "stopped" and beat.checkpoint_version == version


@pytest.mark.slow
def test_the_simulator_runs_a_checkpoint_episode(db, blobs):
    garment = sim_garment(db)
    version = publish_tiny(db, blobs)
    collection_round = start(db, garment, episodes=1)
    Worker(db, blobs, dataclasses.replace(FAST, episode=EpisodeConfig(max_steps=1))).run()
    (episode,) = round_episodes(db, collection_round.id)
    (sample,) = episode_samples(db, episode.id)
    assert episode.status is EpisodeStatus.failed and episode.checkpoint_version == version
    assert OBSERVATION_ARRAYS | {"pred_nocs", "pred_index"} <= set(sample.blobs)
    assert 0 < sample.metrics_before["coverage"] <= 1.5 and sample.prediction["action_type"]


@pytest.mark.slow
def test_an_expert_round_logs_demonstrations_in_the_stores_point_order(db, blobs):
    garment = sim_garment(db, category="short_sleeve")
    collection_round = start(db, garment, episodes=1, policy=RoundPolicy.expert, seed=2)
    Worker(db, blobs, dataclasses.replace(FAST, episode=EpisodeConfig(max_steps=3))).run()
    (episode,) = round_episodes(db, collection_round.id)
    samples = episode_samples(db, episode.id)
    assert episode.status in (EpisodeStatus.succeeded, EpisodeStatus.failed) and samples
    for sample in samples:
        assert sample.prediction is None and sample.checkpoint_version is None
        assert sample.annotations_needed == 0  # demonstrations train directly, nobody annotates them
        points = np.array(sample.action_points).reshape(-1, 3)
        # fling (left, right) or (left pick, right pick, left place, right place): left at smaller x
        assert len(points) == ACTION_POINT_COUNTS[sample.action_type]
        assert sample.action_type is ActionType.done or points[0, 0] <= points[1, 0]
    vertex = blobs.get_array(samples[0].blobs["vertex"])
    assert blobs.get_array(samples[0].blobs["sim_state"]).shape[1] == 3 and vertex.dtype == np.int32


def _two_episodes_publishing(db, blobs, publish):
    """Run a 2-episode round from a fresh tiny checkpoint; ``publish()`` runs once, during the
    first episode. Returns the worker, the round's episodes and the first checkpoint's version."""
    first = publish_tiny(db, blobs)
    collection_round = start(db, sim_garment(db), episodes=2)
    rigs = [MockRig(seed=0), MockRig(seed=1)]
    rigs[0].on_execute = lambda rig, n: publish() if n == 1 else None
    worker = _mock_worker(db, blobs, rigs)
    worker.run()
    return worker, round_episodes(db, collection_round.id), first


def test_a_checkpoint_published_mid_round_is_used_from_the_next_episode(db, blobs):
    published = []
    publish = lambda: published.append(publish_tiny(db, blobs, seed=1))  # noqa: E731
    _, (one, two), first = _two_episodes_publishing(db, blobs, publish)
    assert (one.checkpoint_version, two.checkpoint_version) == (first, published[0])
    assert {s.checkpoint_version for s in episode_samples(db, one.id)} == {first}
    assert {s.checkpoint_version for s in episode_samples(db, two.id)} == {published[0]}


def test_a_checkpoint_that_fails_to_load_leaves_the_previous_one_in_use(db, blobs):
    broken = []

    def publish_broken():
        data = b"FOLDLOOP-UFONET\n" + b"\x00" * 40  # right magic, no usable header
        broken.append(add_checkpoint(db, blobs, data, category=GarmentCategory.long_sleeve, config_name="tiny").version)
        publish_checkpoint(db, broken[0], actor="test")

    worker, episodes, good = _two_episodes_publishing(db, blobs, publish_broken)
    assert [e.checkpoint_version for e in episodes] == [good, good]
    assert f"checkpoint v{broken[0]} failed to load" in worker.checkpoints.problem
    with db.session() as session:
        assert f"still using v{good}" in session.get(WorkerHeartbeat, "w1").message


def test_without_a_usable_checkpoint_the_worker_refuses_the_round(db, blobs, monkeypatch):
    garment = sim_garment(db)
    collection_round = start(db, garment, episodes=1)
    with pytest.raises(Refused, match="no published long_sleeve checkpoint"):
        _mock_worker(db, blobs, [MockRig()], round_id=collection_round.id).run()
    assert round_episodes(db, collection_round.id)[0].status is EpisodeStatus.pending  # nothing claimed
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", db.url)
    result = CliRunner().invoke(main, ["worker", "--round", str(collection_round.id), "--once"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.output.strip().splitlines()[-1].startswith("Error: no published long_sleeve checkpoint")


def test_a_paused_round_finishes_its_episode_and_claims_nothing_until_resumed(db, blobs):
    garment = sim_garment(db)
    publish_tiny(db, blobs)
    collection_round = start(db, garment, episodes=2)

    def pause(rig, n):
        if n == 1:
            change_round(db, collection_round.id, "pause", actor="test")

    rigs = [MockRig(seed=0), MockRig(seed=1)]
    rigs[0].on_execute = pause
    worker = _mock_worker(db, blobs, rigs)
    worker.run()
    one, two = round_episodes(db, collection_round.id)
    assert one.status in FINISHED and one.steps == 2  # ran to its end
    assert two.status is EpisodeStatus.pending and len(worker.results) == 1
    change_round(db, collection_round.id, "resume", actor="test")
    _mock_worker(db, blobs, rigs[1:]).run()
    assert round_episodes(db, collection_round.id)[1].status in FINISHED


def test_an_aborted_round_stops_after_the_step_in_flight(db, blobs):
    garment = sim_garment(db)
    publish_tiny(db, blobs)
    collection_round = start(db, garment, episodes=2)
    seen = {}

    def abort_and_look(rig, n):
        deadline = time.monotonic() + 10
        while not seen.get("episode") and time.monotonic() < deadline:  # the heartbeat thread reports it
            with db.session() as session:
                beat = session.get(WorkerHeartbeat, "w1")
                if beat is not None:
                    seen.update(state=beat.state, episode=beat.episode_id, step=beat.step)
            time.sleep(0.05)
        change_round(db, collection_round.id, "abort", actor="test")

    rig = MockRig()
    rig.on_execute = abort_and_look
    worker = _mock_worker(db, blobs, [rig], episode=EpisodeConfig(max_steps=5), heartbeat_seconds=0.05)
    worker.run()
    one, two = round_episodes(db, collection_round.id)
    assert one.status is EpisodeStatus.aborted and one.steps == 1 and len(episode_samples(db, one.id)) == 1
    assert two.status is EpisodeStatus.aborted and len(rig.calls) == 1
    assert seen == {"state": "running", "episode": one.id, "step": 0}
