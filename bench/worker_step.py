"""Where a robot worker's step goes: simulation, predict, logging, and the worker itself.

    .venv/bin/python -m bench.worker_step [--episodes 1] [--steps 3] [--config tiny --config paper]
                                          [--database sqlite --database postgresql] [--spacing 0.035]

Runs real ``Worker`` episodes (untrained checkpoint of each UFONet config, the simulator, the
store on SQLite and on PostgreSQL at 127.0.0.1:5432) and prints, per step, the wall seconds of
reset/observe (rig set-up, crumple, render, metrics), predict, execute (simulation), logging
(blobs + sample row) and the rest: the worker's own overhead is logging plus the rest, which
should stay under 10 % of a step. Baselines from the same process: ``Policy.predict`` called
directly on the worker's last observation (what bench.policy_speed measures), and a fling on a
fresh rig outside the worker (what bench.sim_speed measures). Torch runs on one thread, as the
worker does.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

import robot_worker.worker as worker_module
from bench.store_throughput import _fresh  # a migrated empty SQLite or PostgreSQL database
from policy import PRESETS, Observation, Policy, UFONet, checkpoint_bytes
from robot_worker.episode import EpisodeConfig
from robot_worker.sim.garment import garment_set
from robot_worker.sim.rig import SimRig
from robot_worker.worker import Worker, WorkerConfig
from store.blobs import LocalBlobStore
from store.checkpoints import add_checkpoint, publish_checkpoint
from store.db import Database
from store.enums import Backend, GarmentCategory, Split
from store.models import Garment
from store.rounds import RoundSpec, start_round


class Clock:
    """Seconds per bucket; ``timed(bucket, f)`` wraps a callable."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def timed(self, bucket: str, f):
        def run(*args, **kwargs):
            start = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                self.seconds[bucket] += time.perf_counter() - start
        return run


class TimedRig:
    """A SimRig whose calls are charged to the clock's buckets (the worker sees a plain Rig)."""

    def __init__(self, rig: SimRig, clock: Clock) -> None:
        self.rig = rig
        for name in ("reset", "observe", "metrics"):
            setattr(self, name, clock.timed("reset/observe", getattr(rig, name)))
        for name in ("fling", "pick_and_place", "drag"):
            setattr(self, name, clock.timed("execute", getattr(rig, name)))
        self.reachable = clock.timed("rest", rig.reachable)

    @property
    def positions(self):
        return self.rig.positions


def run(config_name: str, kind: str, episodes: int, steps: int, spacing: float) -> dict[str, float]:
    clock, folder = Clock(), Path(tempfile.mkdtemp(prefix="worker_step_"))
    url, drop = _fresh(kind, folder)
    db, blobs = Database(url), LocalBlobStore(folder / "blobs")
    template = garment_set("short_sleeve", "train", 1)[0]
    with db.transaction() as session:
        garment = Garment(name="bench", category=GarmentCategory.short_sleeve, split=Split.train, width_m=0.6,
                          length_m=0.7, template_params=template.params)
        session.add(garment)
    torch.manual_seed(0)
    version = add_checkpoint(db, blobs, checkpoint_bytes(UFONet(PRESETS[config_name])),
                             category=GarmentCategory.short_sleeve, config_name=config_name).version
    publish_checkpoint(db, version, actor="bench")
    start_round(db, RoundSpec(category=GarmentCategory.short_sleeve, garment_ids=[garment.id],
                              target_episodes=episodes, exploration_rate=0.05, seed=1), actor="bench")
    config = WorkerConfig(backend=Backend.sim, worker_id="bench", once=True, heartbeat_seconds=5.0,
                          episode=EpisodeConfig(max_steps=steps, max_unfold_steps=max(1, steps - 2)),
                          sim_spacing=spacing or None)
    worker = Worker(db, blobs, config)
    worker.make_rig = clock.timed("reset/observe", lambda claimed: TimedRig(worker._rig(claimed), clock))
    worker._run = clock.timed("episode", worker._run)
    original_predict, original_log = Policy.predict, worker_module.log_sample
    Policy.predict = clock.timed("predict", Policy.predict)
    worker_module.log_sample = clock.timed("logging", worker_module.log_sample)
    try:
        worker.run()
    finally:
        Policy.predict, worker_module.log_sample = original_predict, original_log
    executed = sum(result.steps for result in worker.results)
    observed = executed + sum(result.status.value == "succeeded" for result in worker.results)  # done steps
    split = {name: clock.seconds[name] / max(executed, 1) for name in ("reset/observe", "predict", "execute", "logging")}
    split["rest"] = clock.seconds["episode"] / max(executed, 1) - sum(split.values())
    split["step"] = clock.seconds["episode"] / max(executed, 1)
    split["steps"], split["samples"] = executed, observed
    policy = worker.checkpoints.loaded[GarmentCategory.short_sleeve][1]
    rig = SimRig(dataclasses.replace(template, spacing=spacing) if spacing else template, 7)
    rig.reset("random_lift")
    frame = rig.observe()
    direct = []
    for _ in range(3):
        start = time.perf_counter()
        policy.predict(Observation(frame.points_xyz), seed=0)
        direct.append(time.perf_counter() - start)
    split["predict direct"] = statistics.median(direct)
    split["fling direct"] = rig.fling(frame.points_xyz[frame.points_xyz[:, 0].argmin()].astype(float),
                                      frame.points_xyz[frame.points_xyz[:, 0].argmax()].astype(float)).wall_seconds
    db.dispose()
    drop()
    return split


def warm_up(spacing: float) -> None:
    """One crumple and one predict before any timing: numba compiles the cloth kernels on first
    use (tens of seconds after the source changed) and torch's first call is slow."""
    template = garment_set("short_sleeve", "train", 1)[0]
    rig = SimRig(dataclasses.replace(template, spacing=spacing) if spacing else template, 0)
    rig.reset("corner_pick_and_place")
    torch.manual_seed(0)
    Policy(UFONet(PRESETS["tiny"])).predict(Observation(rig.observe().points_xyz), seed=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3, help="executed actions per episode (the step limit)")
    parser.add_argument("--config", choices=sorted(PRESETS), action="append", help="default: tiny and paper")
    parser.add_argument("--database", choices=["sqlite", "postgresql"], action="append",
                        help="default: both")
    parser.add_argument("--spacing", type=float, default=0.035,
                        help="cloth grid step in metres (0: each garment's own ~2 cm)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warm_up(args.spacing)
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores, shared)")
    header = ("config", "db", "steps", "step s", "reset/obs", "predict", "execute", "logging", "rest",
              "overhead %", "predict direct", "fling direct")
    print(" | ".join(header))
    for config_name in args.config or ["tiny", "paper"]:
        for kind in args.database or ["sqlite", "postgresql"]:
            s = run(config_name, kind, args.episodes, args.steps, args.spacing)
            overhead = 100 * (s["logging"] + s["rest"]) / s["step"]
            print(f"{config_name} | {kind} | {s['steps']:.0f} | {s['step']:.2f} | {s['reset/observe']:.2f} | "
                  f"{s['predict']:.3f} | {s['execute']:.2f} | {s['logging']:.3f} | {s['rest']:.3f} | "
                  f"{overhead:.1f} | {s['predict direct']:.3f} | {s['fling direct']:.2f}", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
