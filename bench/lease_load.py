"""Annotators hammering the store: each client process leases and submits in a loop, as the
web app does for people. Shared by ``bench/store_throughput.py`` (speed) and the store's
concurrency tests (correctness), so both measure the same thing."""

from __future__ import annotations

import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import insert

from store.accounts import create_user
from store.blobs import LocalBlobStore
from store.db import Database
from store.enums import Backend, GarmentCategory, Role, Split
from store.leasing import lease_next_sample, release_lease, submit_annotation
from store.models import Garment, Sample
from store.rounds import RoundSpec, claim_next_episode, start_round

ANSWER = {"action": "fling", "action_points": [[0.1, 0.2, 0.0], [0.4, 0.2, 0.0]], "best_vs_all": False}
# every sample's cloud: a flat 0.5 x 0.4 m sheet at 1 cm spacing that ANSWER's points lie on, so
# each submit reads and checks a cloud as a real one does
CLOUD = np.stack(np.meshgrid(np.arange(0, 0.5, 0.01), np.arange(0, 0.4, 0.01), [0.0]), -1).reshape(-1, 3).astype(np.float32)


@dataclass
class ClientResult:
    user_id: int
    latencies: list[float] = field(default_factory=list)  # seconds per lease+submit cycle
    annotations: list[tuple[int, int]] = field(default_factory=list)  # (sample id, annotation id)
    retried_same: int = 0  # resubmissions with the same key that returned the same annotation
    skipped: int = 0
    ran_dry: bool = False
    began: float = 0.0  # wall-clock seconds when its cycles began (all clients at once) and ended
    ended: float = 0.0


def seed_pool(db: Database, blobs: LocalBlobStore, samples: int, annotators: int, *, needed: int = 1) -> list[int]:
    """A round with one episode of ``samples`` samples that share one small cloud (this is
    about leasing) and ``annotators`` accounts; their user ids."""
    cloud = blobs.put_array(CLOUD)
    with db.transaction() as session:
        garment = Garment(name="load", category=GarmentCategory.long_sleeve, split=Split.train, width_m=0.7, length_m=0.8)
        session.add(garment)
    start_round(db, RoundSpec(name="load", category=garment.category, garment_ids=[garment.id], target_episodes=1,
                              backend=Backend.sim), actor="bench")
    episode = claim_next_episode(db, "bench")
    with db.transaction() as session:
        session.execute(
            insert(Sample),
            [{"episode_id": episode.id, "step": step, "blobs": {"xyz": cloud}, "annotations_needed": needed,
              "uncertainty": random.random()} for step in range(samples)],
        )
    users = [create_user(db, f"load{i}", f"password-{i}", Role.annotator) for i in range(annotators)]
    return [user.id for user in users]


def run_client(url: str, blob_root: str, user_id: int, cycles: int, seed: int, start: Any = None,
               skip_rate: float = 0.05, retry_rate: float = 0.1) -> ClientResult:
    """One annotator: ``cycles`` times lease, sometimes skip first, submit, sometimes submit
    again with the same idempotency key (a double click). With a ``start`` barrier, the cycles
    begin when every client is ready (a process takes seconds to start and import)."""
    db, blobs = Database(url), LocalBlobStore(Path(blob_root))
    rng = random.Random(seed)
    result = ClientResult(user_id)
    if start is not None:
        start.wait()
    result.began = time.time()
    try:
        for cycle in range(cycles):
            started = time.perf_counter()
            grant = lease_next_sample(db, user_id)
            while grant is not None and rng.random() < skip_rate:
                release_lease(db, grant.token, user_id)
                result.skipped += 1
                grant = lease_next_sample(db, user_id)
            if grant is None:
                result.ran_dry = True
                break
            key = f"u{user_id}-c{cycle}"
            annotation = submit_annotation(db, blobs, grant.token, user_id, ANSWER, key)
            result.latencies.append(time.perf_counter() - started)
            result.annotations.append((grant.sample_id, annotation.id))
            if rng.random() < retry_rate:
                again = submit_annotation(db, blobs, grant.token, user_id, ANSWER, key)
                result.retried_same += again.id == annotation.id
    finally:
        result.ended = time.time()
        db.dispose()
    return result


def run_clients(url: str, blob_root: Path, user_ids: list[int], cycles: int) -> list[ClientResult]:
    """One process per client (not threads: separate connections, pools and GILs, as in
    production), their cycles started together behind a barrier."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager, context.Pool(len(user_ids)) as pool:
        start = manager.Barrier(len(user_ids))
        return pool.starmap(run_client, [(url, str(blob_root), user_id, cycles, index, start)
                                         for index, user_id in enumerate(user_ids)])
