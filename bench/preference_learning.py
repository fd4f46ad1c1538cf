"""Preference learning: does one production stage-2 update learn to rank the comparisons people
answer? Held-out pairwise accuracy of R_CA before and after it, on comparisons of episodes the
update never saw.

    .venv/bin/python -m bench.preference_learning --quick       # about 10 minutes on 2 cores
    .venv/bin/python -m bench.preference_learning --out var/bench/preference --episodes 30

It builds its own store under ``--out`` (a temporary folder by default): the simulator's
garments, a stage-1 checkpoint (``foldloop pretrain`` on expert episodes), a round of episodes
with that checkpoint run by ``--workers`` worker processes, and answers to every logged sample
from the simulated annotator over HTTP against a served ``foldloop web`` (``--oracle``, the
``keypoints`` oracle by default: cheap, and the ranking the issue measured with). Then the
learner's own ``train_once`` fine-tunes on everything (``STAGE2_TRAIN`` and the scorer pass,
as the daemon runs it) and scores both checkpoints on the held-out comparisons (the split of
``learner.datasets.SplitRule``: whole episodes by id, and test garments). The baseline is the
parent checkpoint scored on the same comparisons in the same process; the last line reads
``held-out pairwise accuracy: BEFORE -> AFTER (N held-out comparisons)``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import tempfile
import time
from pathlib import Path

from bench.learning_curve import CurveConfig, annotate, foldloop, open_store, store_env

CATEGORY = "long_sleeve"


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    out: Path
    pretrain_episodes: int = 16
    pretrain_minutes: float = 10.0
    pretrain_steps: int = 300
    fling_states: int = 48  # stage 1b's flung states (foldloop pretrain --fling-states)
    episodes: int = 30  # episodes with the stage-1 checkpoint whose samples are answered
    workers: int = 2  # worker processes, for stage 1's collection and for the round
    oracle: str = "keypoints"
    noise: float = 0.0  # the simulated annotator's label noise and can't-tell rates
    cant_tell: float = 0.0
    sim_spacing: float = 0.04
    seed: int = 0


# stage 1b off: its flings would take the quick run's whole budget
QUICK = {"pretrain_episodes": 6, "pretrain_minutes": 3.0, "pretrain_steps": 120, "fling_states": 0, "episodes": 30}


def stage1(config: BenchConfig) -> None:
    """Garments and a published stage-1 checkpoint (made once per ``--out``)."""
    if (config.out / "pretrained").exists():
        return
    foldloop(config.out, "db", "upgrade")
    foldloop(config.out, "sim", "garments")
    foldloop(config.out, "pretrain", "--category", CATEGORY, "--episodes", str(config.pretrain_episodes),
             "--workers", str(config.workers), "--minutes", str(config.pretrain_minutes),
             "--steps", str(config.pretrain_steps), "--fling-states", str(config.fling_states),
             "--sim-spacing", str(config.sim_spacing), "--eval-episodes", "0")
    (config.out / "pretrained").touch()


def collect(config: BenchConfig) -> int:
    """A round of ``config.episodes`` episodes with the current checkpoint, run to the end by
    ``config.workers`` worker processes; its id (a rerun finishes the round it started)."""
    from sqlalchemy import select

    from foldloop.up import foldloop_command
    from store.enums import Backend, GarmentCategory, Split
    from store.models import CollectionRound, Garment
    from store.rounds import RoundSpec, start_round

    db, _ = open_store(config.out)
    name = "preference bench"
    with db.session() as session:
        round_id = session.scalar(select(CollectionRound.id).where(CollectionRound.name == name))
        garments = list(session.scalars(select(Garment.id).where(Garment.category == GarmentCategory(CATEGORY),
                                                                 Garment.split == Split.train)))
    if round_id is None:
        round_id = start_round(db, RoundSpec(category=GarmentCategory(CATEGORY), garment_ids=garments,
                                             target_episodes=config.episodes, backend=Backend.sim, name=name,
                                             seed=config.seed), actor="bench").id
    db.dispose()
    workers = [subprocess.Popen([*foldloop_command(), "worker", "--round", str(round_id), "--once",
                                 "--sim-spacing", str(config.sim_spacing), "--worker-id", f"preference-{i}"],
                                env=store_env(config.out), cwd=config.out, stdout=subprocess.DEVNULL)
               for i in range(config.workers)]
    for worker in workers:
        if worker.wait() != 0:
            raise SystemExit(f"a worker of round {round_id} exited with {worker.returncode}")
    return round_id


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="the store's folder, kept (default: a temporary one)")
    parser.add_argument("--quick", action="store_true", help=f"a smaller store: {QUICK}")
    for field in dataclasses.fields(BenchConfig):
        if field.name != "out":
            parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default), default=None,
                                help=f"default {field.default}")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="foldloop-preference-") as scratch:
        overrides = {**(QUICK if args.quick else {}),
                     **{f.name: getattr(args, f.name) for f in dataclasses.fields(BenchConfig)
                        if f.name != "out" and getattr(args, f.name) is not None}}
        config = BenchConfig(out=(args.out or Path(scratch)).resolve(), **overrides)
        config.out.mkdir(parents=True, exist_ok=True)
        run(config)


def run(config: BenchConfig) -> None:
    import torch

    from learner.daemon import LearnerConfig, train_once
    from learner.evaluation import GateTolerance
    from store.checkpoints import get_checkpoint
    from store.enums import GarmentCategory

    torch.set_num_threads(1)
    started = time.monotonic()
    marks = {}
    stage1(config)
    marks["stage 1"] = time.monotonic()
    collect(config)
    marks["episodes"] = time.monotonic()
    db, blobs = open_store(config.out)
    answers = CurveConfig(out=config.out, category=CATEGORY, noise=config.noise, cant_tell=config.cant_tell,
                          seed=config.seed)
    answered = annotate(config.out, db, answers, config.oracle, until=10**9)
    marks["answers"] = time.monotonic()
    # the gate is not what is measured here: the update is scored whatever it decides
    learner = LearnerConfig(GarmentCategory(CATEGORY), min_new=1, state_dir=config.out / "learner",
                            tolerance=GateTolerance(accuracy=1.0, demo_loss_fraction=1e9))
    outcome = train_once(db, blobs, learner)
    marks["update"] = time.monotonic()
    metrics = get_checkpoint(db, outcome.version).validation_metrics
    before, after = metrics["parent_scores"], metrics["scores"]
    load = os.getloadavg()
    previous = started
    print(f"\n{answered} answers ({config.oracle} oracle, noise {config.noise}, can't tell {config.cant_tell}); "
          f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    for name, mark in marks.items():
        print(f"  {name:<9} {mark - previous:7.1f} s")
        previous = mark
    print(f"  update: {outcome.train.steps} hybrid steps in {outcome.seconds['train']:.1f} s, scorer pass "
          f"{outcome.seconds['scorer']:.1f} s; held-out action accuracy {before.get('action_accuracy', float('nan')):.3f}"
          f" -> {after.get('action_accuracy', float('nan')):.3f}, demonstration loss "
          f"{before.get('demo_loss', float('nan')):.4g} -> {after.get('demo_loss', float('nan')):.4g}")
    terms = sorted((name for name in after if name.startswith("demo_") and name != "demo_loss" and name in before),
                   key=lambda name: -abs(after[name] - before[name]))
    print("  demonstration loss by term (most changed first): "
          + ", ".join(f"{name[5:]} {before[name]:.3g} -> {after[name]:.3g}" for name in terms))
    if "preference_accuracy" not in after:
        raise SystemExit("no held-out comparisons: collect more episodes (--episodes)")
    print(f"held-out pairwise accuracy: {before['preference_accuracy']:.3f} -> {after['preference_accuracy']:.3f} "
          f"({int(after['comparisons'])} held-out comparisons)")


if __name__ == "__main__":
    main()
