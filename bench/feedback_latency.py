"""Feedback latency: from the M-th new annotation committed to the new checkpoint published and
loaded by a worker, with the real store, simulator, worker, learner and tiny UFONet on this CPU.

    .venv/bin/python -m bench.feedback_latency                 # M = 20, 60 training steps
    .venv/bin/python -m bench.feedback_latency --min-new 10 --steps 30

Setup (not timed): a throwaway store in a temporary folder, the simulator's garments, a short
stage 1 (expert episodes + a few training steps, published as v1), a UFONet round whose samples
are then annotated through the store's lease/submit operations with answers on the questions the
annotate page would ask. Timed: the learner's look (``due``), its training (data loading,
training steps, the scorer pass, validation, publish), and a worker's checkpoint cache loading the new version.
The daemon polls every ``--poll`` seconds, so a running daemon adds up to that much on top.
Also prints stage-2 training samples/s against ``bench.policy_speed``'s training figure (the
bare forward + backward of one loss on one batch) as the baseline. The load average is printed:
the machine is shared, so absolute seconds are pessimistic.
"""

from __future__ import annotations

import os

import argparse
import dataclasses
import random
import tempfile
import time
from pathlib import Path

import torch
from sqlalchemy import func, select

from bench.policy_speed import train_rate
from learner.daemon import STAGE2_TRAIN, LearnerConfig, due, train_once
from learner.pretrain import STAGE1_TRAIN, PretrainConfig, pretrain
from policy.config import TINY
from policy.ufonet import UFONet
from robot_worker.episode import EpisodeConfig
from robot_worker.sim.garment import garment_set
from robot_worker.worker import CheckpointCache, Worker, WorkerConfig
from store.accounts import create_user
from store.blobs import LocalBlobStore
from store.db import Database
from store.enums import Backend, GarmentCategory, Role, RoundPolicy, Split
from store.leasing import lease_next_sample, submit_annotation
from store.migrate import upgrade
from store.models import CollectionRound, Episode, Garment, Sample
from store.questions import questions_for
from store.rounds import RoundSpec, start_round

CATEGORY = GarmentCategory.long_sleeve
SPACING = 0.05


def _garments(db: Database) -> list[int]:
    with db.transaction() as session:
        rows = [Garment(name=f"bench-{split.value}-{i}", category=CATEGORY, split=split, width_m=0.7, length_m=0.8,
                        template_params=template.params)
                for split in Split for i, template in enumerate(garment_set(CATEGORY, split, 2))]
        session.add_all(rows)
        session.flush()
        return [g.id for g in rows if g.split is Split.train]


def _policy_samples(db: Database, blobs: LocalBlobStore, garment_ids: list[int], wanted: int) -> None:
    """Run UFONet episodes (the current checkpoint, 5 % exploration) until ``wanted`` samples."""
    while True:
        with db.session() as session:  # samples UFONet logged, each waiting for one annotation
            have = session.scalar(select(func.count(Sample.id)).join(Episode).join(CollectionRound).where(
                CollectionRound.policy == RoundPolicy.checkpoint, Sample.annotations_needed > 0))
        if have >= wanted:
            return
        spec = RoundSpec(category=CATEGORY, garment_ids=garment_ids, target_episodes=2, backend=Backend.sim,
                         policy=RoundPolicy.checkpoint, seed=have)
        round_id = start_round(db, spec, actor="bench").id
        Worker(db, blobs, WorkerConfig(round_id=round_id, once=True, sim_spacing=SPACING,
                                       episode=EpisodeConfig(max_steps=10))).run()


def _annotate(db: Database, blobs: LocalBlobStore, user_id: int, count: int, rng: random.Random) -> float:
    """``count`` answers through lease + submit; the perf_counter time the last one committed."""
    committed = 0.0
    for n in range(count):
        grant = lease_next_sample(db, user_id)
        if grant is None:
            raise SystemExit(f"only {n} samples to annotate; collect more")
        with db.session() as session:
            prediction = session.get(Sample, grant.sample_id).prediction
        if prediction is None:  # an episode's last step: nothing was predicted, the garment is folded
            answer = {"action": "done"}
        else:
            own = [list(map(float, p)) for p in prediction["best_pair_xyz"]]
            answer = {"action": "fling", "action_points": own, "best_vs_all": rng.random() < 0.3,
                      "comparisons": [{**q, "label": rng.choice(["first_better", "second_better", "equal"])}
                                      for q in questions_for(prediction, seed=grant.sample_id)]}
        submit_annotation(db, blobs, grant.token, user_id, answer, f"bench-{n}")
        committed = time.perf_counter()
    return committed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--min-new", type=int, default=20, help="M, annotations that start a training")
    parser.add_argument("--steps", type=int, default=STAGE2_TRAIN.max_steps, help="stage-2 training steps")
    parser.add_argument("--max-seconds", type=float, default=STAGE2_TRAIN.max_seconds,
                        help="stage-2 training seconds at most (the learner's default)")
    parser.add_argument("--batch-size", type=int, default=STAGE2_TRAIN.batch_size)
    parser.add_argument("--poll", type=float, default=10.0, help="the daemon's poll interval (reported)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="foldloop-bench-") as folder:
        url = f"sqlite:///{Path(folder) / 'foldloop.db'}"
        upgrade(url)
        db, blobs = Database(url), LocalBlobStore(Path(folder) / "blobs")
        train_garments = _garments(db)
        print("setup: stage 1 on 3 expert episodes, then UFONet episodes to annotate ...", flush=True)
        pretrain(db, blobs, PretrainConfig(CATEGORY, episodes=3, max_steps=6, sim_spacing=SPACING, sim_eval=None,
                                           state_dir=Path(folder) / "state",
                                           train=dataclasses.replace(STAGE1_TRAIN, max_steps=20, batch_size=4)))
        _policy_samples(db, blobs, train_garments, args.min_new)
        annotator = create_user(db, "bench-annotator", "bench-password", Role.annotator)
        config = LearnerConfig(CATEGORY, min_new=args.min_new, state_dir=Path(folder) / "state",
                               train=dataclasses.replace(STAGE2_TRAIN, max_steps=args.steps,
                                                         batch_size=args.batch_size, max_seconds=args.max_seconds))
        cache = CheckpointCache(db, blobs)
        cache.policy_for(CATEGORY, None)  # the worker holds v1, as a running worker would
        t0 = _annotate(db, blobs, annotator.id, args.min_new, random.Random(args.seed))
        reason = due(db, config)
        noticed = time.perf_counter()
        outcome = train_once(db, blobs, config)
        trained = time.perf_counter()
        _, loaded_version = cache.policy_for(CATEGORY, None)
        loaded = time.perf_counter()
        baseline = train_rate(UFONet(TINY), steps=3, batch=args.batch_size)
    load = os.getloadavg()
    rows = [("look (due)", noticed - t0), ("data loading", outcome.seconds["data"]),
            ("training steps", outcome.seconds["train"] - outcome.train.data_seconds),
            ("scorer pass", outcome.seconds["scorer"]), ("validation", outcome.seconds["validation"]),
            ("publish", outcome.seconds["publish"]),
            ("worker loads it", loaded - trained)]
    print(f"\nM = {args.min_new} annotations ({reason}); {outcome.train.steps} of at most {args.steps} steps "
          f"(at most {args.max_seconds:g} s) of batch {args.batch_size} per source; load average "
          f"{load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    for name, seconds in rows:
        print(f"  {name:<16} {seconds:7.1f} s")
    verdict = "published" if outcome.published else "rejected (" + "; ".join(outcome.reasons) + ")"
    print(f"  {'total':<16} {loaded - t0:7.1f} s   v{outcome.version} {verdict}; the worker now holds "
          f"v{loaded_version} (+ up to {args.poll:g} s of daemon polling)")
    print(f"stage-2 hybrid training {outcome.train.samples_per_second:.1f} samples/s (two sources per step) vs "
          f"bench.policy_speed's training {baseline:.1f} samples/s (tiny, batch {args.batch_size}, 1 thread)")


if __name__ == "__main__":
    main()
