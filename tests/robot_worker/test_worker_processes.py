"""``foldloop worker`` as separate processes on one store: three at once never run the same
episode; one SIGKILLed mid-episode is given back after the silence timeout and finished by
another; SIGTERM finishes the step in flight, gives the episode back and exits 0. They run the
replay backend on synthetic frames, so the test pays for processes and the store, not physics."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from factories import make_garment
from mocks.mock_rig import publish_tiny, start, write_frames
from sqlalchemy import func, select

from store.enums import Backend, EpisodeStatus, RoundStatus
from store.models import CollectionRound, Episode, Sample, WorkerHeartbeat

pytestmark = pytest.mark.slow


def _recordings(tmp_path: Path, frames: int) -> Path:
    root = tmp_path / "recordings"
    for i in range(2):
        write_frames(root / f"episode-{i}", frames, seed=10 * i)
    return root


def _worker(db, tmp_path: Path, replay: Path, name: str, *args: str) -> subprocess.Popen:
    env = {**os.environ, "FOLDLOOP_DATABASE_URL": db.url, "FOLDLOOP_BLOB_DIR": str(tmp_path / "blobs")}
    command = [str(Path(sys.executable).parent / "foldloop"), "worker", "--backend", "replay", "--replay", str(replay),
               "--worker-id", name, "--poll", "0.2", "--heartbeat", "0.5", *args]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_for(predicate, timeout: float, every: float = 0.2) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(every)


def _count_samples(db, episode_id: int) -> int:
    with db.session() as session:
        return session.scalar(select(func.count(Sample.id)).where(Sample.episode_id == episode_id))


def test_worker_processes_share_a_round(any_db, blobs, tmp_path):
    """Three processes on SQLite, four on PostgreSQL (the lab's shared store), one round."""
    count = 3 if any_db.dialect == "sqlite" else 4
    replay = _recordings(tmp_path, frames=3)
    version = publish_tiny(any_db, blobs)
    collection_round = start(any_db, make_garment(any_db), episodes=count, backend=Backend.replay)
    procs = [_worker(any_db, tmp_path, replay, f"p{i}", "--once", "--max-steps", "2") for i in range(count)]
    logs = [proc.communicate(timeout=240)[0] for proc in procs]
    assert [proc.returncode for proc in procs] == [0] * count, logs
    claims = [int(m) for log in logs for m in re.findall(r"claimed episode (\d+)", log)]
    with any_db.session() as session:
        episodes = list(session.scalars(select(Episode).where(Episode.round_id == collection_round.id)))
        assert sorted(claims) == sorted(e.id for e in episodes)  # each claimed by exactly one process
        assert session.get(CollectionRound, collection_round.id).status is RoundStatus.done
        for episode in episodes:
            assert episode.status in (EpisodeStatus.succeeded, EpisodeStatus.failed)
            assert episode.checkpoint_version == version and episode.worker_id in {f"p{i}" for i in range(count)}
            steps = list(session.scalars(select(Sample.step).where(Sample.episode_id == episode.id)))
            assert sorted(steps) == list(range(len(steps))) and len(steps) >= 2
            assert session.scalar(select(func.count(Sample.id)).where(
                Sample.episode_id == episode.id, Sample.checkpoint_version != version)) == 0


def _worker_mid_episode(db, blobs, tmp_path: Path, name: str):
    """(worker process, round, its episode id, recordings) once the worker has logged a step,
    frozen (SIGSTOP) there: a replayed step takes well under a second on a quiet machine, so an
    unfrozen worker could finish its whole episode before the test's signal arrives. Send the
    signal under test, then SIGCONT."""
    replay = _recordings(tmp_path, frames=8)
    publish_tiny(db, blobs)
    collection_round = start(db, make_garment(db), episodes=1, backend=Backend.replay)
    (episode_id,) = [e.id for e in _episodes(db, collection_round.id)]
    worker = _worker(db, tmp_path, replay, name, "--max-steps", "8")
    _wait_for(lambda: _count_samples(db, episode_id) >= 1, timeout=120, every=0.01)
    worker.send_signal(signal.SIGSTOP)
    [episode] = _episodes(db, collection_round.id)
    assert episode.status is EpisodeStatus.running, "the worker finished its episode before it could be stopped"
    return worker, collection_round, episode_id, replay


def test_a_killed_workers_episode_is_given_back_and_finished_by_another(db, blobs, tmp_path):
    doomed, collection_round, episode_id, replay = _worker_mid_episode(db, blobs, tmp_path, "doomed")
    doomed.send_signal(signal.SIGKILL)  # a stopped process dies of SIGKILL at once
    doomed.wait(timeout=10)
    kept = _count_samples(db, episode_id)
    time.sleep(2.5)  # longer than the survivor's --silent-after
    survivor = _worker(db, tmp_path, replay, "survivor", "--once", "--max-steps", "2", "--silent-after", "2")
    log = survivor.communicate(timeout=180)[0]
    assert survivor.returncode == 0, log
    old, fresh = _episodes(db, collection_round.id)
    assert old.status is EpisodeStatus.abandoned and old.worker_id == "doomed"
    assert _count_samples(db, old.id) == kept >= 1  # what it logged stays
    assert (fresh.seed, fresh.init_recipe, fresh.garment_id) == (old.seed, old.init_recipe, old.garment_id)
    assert fresh.worker_id == "survivor" and fresh.status in (EpisodeStatus.succeeded, EpisodeStatus.failed)


def test_sigterm_finishes_the_step_in_flight_and_gives_the_episode_back(db, blobs, tmp_path):
    worker, collection_round, _, _ = _worker_mid_episode(db, blobs, tmp_path, "polite")
    worker.send_signal(signal.SIGTERM)
    worker.send_signal(signal.SIGCONT)
    log = worker.communicate(timeout=60)[0]
    assert worker.returncode == 0 and "got SIGTERM: finishing the step in flight" in log, log
    assert "Traceback" not in log
    old, fresh = _episodes(db, collection_round.id)
    assert old.status is EpisodeStatus.abandoned and fresh.status is EpisodeStatus.pending
    steps = _count_samples(db, old.id)
    assert log.count("logged sample") == steps >= 1
    with db.session() as session:
        assert session.get(WorkerHeartbeat, "polite").state == "stopped"


def _episodes(db, round_id):
    with db.session() as session:
        return list(session.scalars(select(Episode).where(Episode.round_id == round_id).order_by(Episode.index)))
