"""The closed loop, end to end at tiny scale, with the commands a lab runs: ``foldloop pretrain``
publishes a tiny v1 from expert episodes, ``foldloop rounds start`` starts a round, and
``foldloop up --with-sim-annotator`` runs the web app, a simulator worker, the learner and the
simulated annotator (answering over HTTP) until the learner publishes v2 from that feedback and
the worker's next episode records v2. On SQLite and on PostgreSQL; nothing is left running."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select
from test_up import alive

from foldloop.up import ANNOTATOR_USER, foldloop_command
from store.db import Database
from store.enums import CheckpointStatus, EpisodeStatus
from store.models import Annotation, Checkpoint, Episode, Sample, User

LOOP_SECONDS = 420  # the worker's episode on v2 arrives in about two minutes on a busy 2-core machine
FINISHED = (EpisodeStatus.succeeded, EpisodeStatus.failed)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Up:
    """``foldloop up`` in the background, its output collected line by line."""

    def __init__(self, argv: list[str], env: dict[str, str], cwd: Path) -> None:
        self.lines: list[str] = []
        self.process = subprocess.Popen(argv, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def child_pids(self) -> list[int]:
        return [int(match.group(1)) for line in self.lines if (match := re.search(r"started \S+ \(pid (\d+)\)", line))]

    def stop(self) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        code = self.process.wait(timeout=120)
        self.reader.join(timeout=10)
        return code


def _episode_on(db: Database, version: int) -> Episode | None:
    """A finished episode run on ``version`` or a later one: the learner may publish v3 while an
    episode is running, so the first episode claimed after v2 can start on v3 (seen on PostgreSQL)."""
    with db.session() as session:
        return session.scalar(select(Episode).where(Episode.checkpoint_version >= version,
                                                    Episode.status.in_(FINISHED)).limit(1))


@pytest.mark.slow
def test_feedback_over_http_becomes_version_2_and_the_next_episode_uses_it(any_db: Database, tmp_path: Path) -> None:
    env = {**os.environ, "FOLDLOOP_DATABASE_URL": any_db.url, "FOLDLOOP_BLOB_DIR": str(tmp_path / "blobs"),
           "OMP_WAIT_POLICY": "PASSIVE", "FOLDLOOP_PASSWORD_HASH_METHOD": "pbkdf2:sha256:1000"}
    foldloop = foldloop_command()

    def run(*args: str) -> str:
        done = subprocess.run([*foldloop, *args], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, f"foldloop {' '.join(args)}: {done.stdout}{done.stderr}"
        return done.stdout

    run("sim", "garments", "--per-split", "1")
    assert "published v1" in run("pretrain", "--category", "long_sleeve", "--episodes", "2", "--steps", "10",
                                 "--minutes", "1", "--eval-episodes", "0")
    run("rounds", "start", "--category", "long_sleeve", "--episodes", "30", "--seed", "0")

    up = Up([*foldloop, "up", "--workers", "1", "--with-sim-annotator", "--port", str(_free_port()),
             "--viser-port", "0",
             "--worker-args", "--max-steps 2 --poll 0.5 --image-scale 0.5",
             "--learner-args", "--min-new 2 --steps 5 --eval-episodes 0 --poll 1",
             "--annotator-args", "--oracle keypoints --audit-every 0 --poll 1"], env, tmp_path)
    try:
        deadline = time.monotonic() + LOOP_SECONDS
        while _episode_on(any_db, 2) is None and up.process.poll() is None and time.monotonic() < deadline:
            time.sleep(2)
    finally:
        code = up.stop()
    output = "\n".join(up.lines)
    assert code == 0, output[-4000:]
    pids = up.child_pids()
    assert len(pids) >= 4 and not any(alive(pid) for pid in pids), "a child of foldloop up is still running"

    episode = _episode_on(any_db, 2)
    assert episode is not None, output[-4000:]
    with any_db.session() as session:
        v2 = session.scalar(select(Checkpoint).where(Checkpoint.version == 2))
        assert v2 is not None and v2.status is CheckpointStatus.published and v2.parent_version == 1
        annotator = session.scalar(select(User).where(User.username == ANNOTATOR_USER))
        answered = session.scalar(select(func.count(Annotation.id)).where(Annotation.user_id == annotator.id))
        assert answered >= 2  # the simulated annotator's, over HTTP
        steps = list(session.scalars(select(Sample.checkpoint_version).where(Sample.episode_id == episode.id)))
    assert steps and set(steps) == {episode.checkpoint_version}
    assert re.search(r"annotator +\| .*sample \d+ answered", output)
    assert re.search(r"learner +\| .*checkpoint v2 .*published", output)

