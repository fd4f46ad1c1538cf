"""Learning curve: does human feedback make the policy fold better than the same episodes without it?

    .venv/bin/python -m bench.learning_curve --out var/bench/learning_curve [--budget 300] [--per-step 50]

Every arm starts from the same stage-1 checkpoint (``foldloop pretrain``, made and evaluated once
in a base store and copied) and collects the same number of episodes per step with the current
checkpoint, all on the same cloth grid (``--sim-spacing``, stage 1's):

- ``rollout`` / ``quick`` / ``keypoints``: the simulated annotator (``foldloop annotate-sim``'s client, over
  HTTP against a served ``foldloop web``, with people's noise and can't-tell rates) answers up to
  ``per_step`` of the new samples; the learner's own ``train_once`` fine-tunes on the hybrid loss
  and publishes (or its gate rejects) as in production;
- ``ablation``: no feedback; the learner fine-tunes on the demonstration loss only;
- ``expert``: the scripted expert, the ceiling (evaluated once).

After each step the current checkpoint is evaluated on the held-out (test) garments with fixed
seeds (``learner.sim_eval``): coverage after unfolding, IoU and success (both folds within 10
steps), each with a bootstrap 95 % interval over the evaluation episodes. Every arm and every
point runs the same episodes (garment ``i % n`` with seed ``seed + i``), so arms are compared
**paired**: the per-episode differences of a feedback arm and the ablation at the same step,
with a bootstrap 95 % interval of their mean (unpaired intervals of 20 episodes were +-0.1 wide,
too wide to see the effects that matter). It prints both tables and writes ``curve.png`` (the
scores, and below them the paired differences) and ``curve.json`` under ``--out``.

Arms can run side by side, one process each (``--arms keypoints`` ...), and ``--report`` prints
and plots what they recorded.

Resumable: each arm's store (SQLite + blobs) and its points live under ``--out/<arm>``; a step
whose point is recorded is not run again, a round half collected is finished, the learner resumes
its own training state. Not part of ``make test``: a full run takes hours on a CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from learner.evaluation import bootstrap

log = logging.getLogger("bench.learning_curve")

ARMS = ("rollout", "quick", "keypoints", "ablation", "expert")
FEEDBACK_ARMS = ("rollout", "quick", "keypoints")
BASELINE_ARM = "ablation"  # what a feedback arm is compared with, episode by episode
METRICS = ("coverage", "iou", "success")


@dataclass(frozen=True)
class CurveConfig:
    out: Path
    category: str = "long_sleeve"
    budget: int = 300  # feedback samples per feedback arm, in all
    per_step: int = 50  # feedback samples between two checkpoints
    episodes_per_step: int = 10  # episodes collected per step, the same in every arm
    eval_episodes: int = 40
    noise: float = 0.1  # people's label noise and can't-tell rates for the simulated annotator
    cant_tell: float = 0.1
    pretrain_episodes: int = 20
    pretrain_minutes: float = 20.0
    pretrain_workers: int = 2  # processes collecting the expert episodes for stage 1
    sim_spacing: float = 0.04  # the cloth grid step (m) of every episode: stage 1's, the arms' and the evaluation's
    seed: int = 0

    @property
    def steps(self) -> int:
        return -(-self.budget // self.per_step)


# ---- stores --------------------------------------------------------------------------------


def store_env(root: Path) -> dict[str, str]:
    return {**os.environ, "FOLDLOOP_DATABASE_URL": f"sqlite:///{root / 'foldloop.db'}",
            "FOLDLOOP_BLOB_DIR": str(root / "blobs"), "OMP_WAIT_POLICY": "PASSIVE"}


def foldloop(root: Path, *args: str) -> None:
    from foldloop.up import foldloop_command

    subprocess.run([*foldloop_command(), *args], env=store_env(root), cwd=root, check=True)


def base_store(config: CurveConfig) -> Path:
    """The store every arm is copied from: garments, the stage-1 checkpoint and its evaluation,
    every arm's first point (made once)."""
    root = config.out / "base"
    if (root / "ready").exists():
        return root
    root.mkdir(parents=True, exist_ok=True)
    if not (root / "pretrained").exists():
        foldloop(root, "db", "upgrade")
        foldloop(root, "sim", "garments")
        foldloop(root, "pretrain", "--category", config.category, "--episodes", str(config.pretrain_episodes),
                 "--workers", str(config.pretrain_workers), "--minutes", str(config.pretrain_minutes),
                 "--sim-spacing", str(config.sim_spacing), "--eval-episodes", "0")
        (root / "pretrained").touch()
    from learner.sim_eval import evaluate_checkpoint

    db, blobs = open_store(root)
    started = time.monotonic()
    scores = evaluate_checkpoint(db, blobs, 1, evaluation(config))
    db.dispose()
    (root / "first_point.json").write_text(json.dumps(point(scores, 0, 1, time.monotonic() - started, config.seed)))
    (root / "ready").touch()
    return root


def arm_store(config: CurveConfig, arm: str) -> Path:
    """The arm's own copy of the base store (copied once, then kept)."""
    root = config.out / arm
    if not (root / "copied").exists():
        base = base_store(config)
        root.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(base / "foldloop.db", root / "foldloop.db")
        shutil.copytree(base / "blobs", root / "blobs", dirs_exist_ok=True)
        (root / "copied").touch()
    return root


def open_store(root: Path):  # -> (Database, BlobStore)
    from store.blobs import LocalBlobStore
    from store.db import Database

    return Database(f"sqlite:///{root / 'foldloop.db'}"), LocalBlobStore(root / "blobs")


# ---- one step ------------------------------------------------------------------------------


def collect(db, blobs, config: CurveConfig, step: int) -> None:  # noqa: ANN001
    """This step's round with the current checkpoint, run (or finished) by a worker here."""
    from sqlalchemy import select

    from robot_worker.worker import Worker, WorkerConfig
    from store.enums import Backend, GarmentCategory, RoundStatus, Split
    from store.models import CollectionRound, Garment
    from store.rounds import RoundSpec, start_round
    from store.workers import DEFAULT_SILENT_SECONDS

    name = f"curve step {step}"
    category = GarmentCategory(config.category)
    with db.session() as session:
        round_id = session.scalar(select(CollectionRound.id).where(CollectionRound.name == name))
        garments = list(session.scalars(select(Garment.id).where(Garment.category == category,
                                                                 Garment.split == Split.train)))
    if round_id is None:
        round_id = start_round(db, RoundSpec(category=category, garment_ids=garments,
                                             target_episodes=config.episodes_per_step, backend=Backend.sim,
                                             name=name, seed=config.seed * 1000 + step), actor="bench").id
    # its own worker id: a run killed mid-episode left that episode running under the old id,
    # which a worker takes back (requeues) only once that id has been silent DEFAULT_SILENT_SECONDS
    worker = WorkerConfig(backend=Backend.sim, worker_id=f"curve-{step}-{os.getpid()}", round_id=round_id,
                          sim_spacing=config.sim_spacing, once=True)
    while True:
        Worker(db, blobs, worker).run()
        with db.session() as session:
            status = session.get(CollectionRound, round_id).status
        if status is RoundStatus.done:
            return
        if status is not RoundStatus.running:
            raise RuntimeError(f"round {round_id} ({name}) is {status.value}; the curve needs it run to the end")
        log.info("round %d waits for an episode of a silent worker to be taken back", round_id)
        time.sleep(DEFAULT_SILENT_SECONDS / 4)


@contextmanager
def web(root: Path) -> Iterator[str]:
    """``foldloop web`` on the arm's store, on a free port, until the block ends."""
    from foldloop.up import Child, foldloop_command

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = subprocess.Popen([*foldloop_command(), "web", "--port", str(port), "--no-viewer"],
                               env=store_env(root), cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not Child("web", [], wait_for=("127.0.0.1", port)).ready():
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"foldloop web did not start (exit {process.poll()})")
            time.sleep(0.5)
        yield f"http://127.0.0.1:{port}"
    finally:
        process.terminate()
        process.wait(timeout=60)


def answered(db) -> int:  # noqa: ANN001
    """How many answers the simulated annotator has given in this store (its account's annotations)."""
    from sqlalchemy import func, select

    from foldloop.up import ANNOTATOR_USER
    from store.models import Annotation, User

    with db.session() as session:
        return session.scalar(select(func.count(Annotation.id)).join(User, Annotation.user_id == User.id)
                              .where(User.username == ANNOTATOR_USER)) or 0


def annotate(root: Path, db, config: CurveConfig, oracle: str, until: int) -> int:  # noqa: ANN001
    """Answers from the simulated annotator over HTTP until it has given ``until`` in all (a
    resumed step asks only for the rest) or nothing is left; how many it has given in all."""
    from foldloop.up import annotator_token
    from learner.sim_annotator import AnnotatorConfig, SimAnnotator

    wanted = until - answered(db)
    if wanted <= 0:
        return answered(db)
    _, token = annotator_token(db)
    with web(root) as url:
        summary = SimAnnotator(AnnotatorConfig(url=url, token=token, oracle=oracle, noise=config.noise,
                                               cant_tell=config.cant_tell, max_samples=wanted,
                                               stop_when_empty=True, audit_every=0, seed=config.seed)).run()
    for line in summary.lines():
        log.info("%s: %s", oracle, line)
    return answered(db)


def learn(db, blobs, config: CurveConfig, root: Path, feedback: bool):  # noqa: ANN001
    """The learner's own training step and gate (its ``Outcome``: the candidate, published or
    rejected); the ablation weighs only the demonstration loss."""
    from learner.daemon import STAGE2_TRAIN, LearnerConfig, train_once
    from store.enums import GarmentCategory

    settings = STAGE2_TRAIN if feedback else dataclasses.replace(STAGE2_TRAIN, demo_weight=1.0, feedback_weight=0.0)
    learner = LearnerConfig(GarmentCategory(config.category), min_new=1, train=settings,
                            state_dir=root / "learner")
    return train_once(db, blobs, learner)  # trains with learner.train


def evaluation(config: CurveConfig):  # -> SimEvalConfig
    from learner.sim_eval import SimEvalConfig

    return SimEvalConfig(episodes=config.eval_episodes, seed=10_000 + config.seed, sim_spacing=config.sim_spacing)


def point(scores: dict[str, Any], feedback: int, version: int | None, seconds: float, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    per = scores["per_episode"]
    values = {"coverage": per["coverage"], "iou": per["iou"], "success": [float(s) for s in per["success"]]}
    return {"feedback": feedback, "version": version, "seconds": round(seconds, 1), "per_episode": values,
            **{name: bootstrap(values[name], rng) for name in METRICS}}


def paired(arm: list[dict[str, Any]], baseline: list[dict[str, Any]], seed: int = 0) -> list[dict[str, Any]]:
    """Per step both arms reached: the mean per-episode difference arm - baseline of each metric
    with its bootstrap 95 % interval (the same evaluation episodes, so the pairs match)."""
    rng = np.random.default_rng(seed)
    rows = []
    for mine, theirs in zip(arm, baseline):
        if "per_episode" not in mine or "per_episode" not in theirs:
            continue  # a point recorded before per-episode values were kept
        row: dict[str, Any] = {"feedback": mine["feedback"], "episodes": len(mine["per_episode"]["success"])}
        for name in METRICS:
            a, b = np.asarray(mine["per_episode"][name], float), np.asarray(theirs["per_episode"][name], float)
            if a.shape != b.shape:
                raise ValueError(f"step at {mine['feedback']} feedback: {len(a)} and {len(b)} evaluation episodes "
                                 "cannot be paired; run the arms with the same --eval-episodes")
            row[name] = bootstrap(list(a - b), rng)
        rows.append(row)
    return rows


def run_arm(config: CurveConfig, arm: str) -> list[dict[str, Any]]:
    """The arm's curve, resuming from ``curve.json``: one point before feedback, one per step.

    A step's point scores the learner's candidate of that step whether its gate published it or
    not (``published`` says which; ``current`` is the version the next step's episodes run), so
    the curve shows what the feedback taught and, apart from it, what production would serve."""
    from learner.sim_eval import evaluate, evaluate_checkpoint, held_out_garments
    from robot_worker.decide import ExpertDecider
    from store.checkpoints import current_checkpoint
    from store.enums import GarmentCategory

    root = arm_store(config, arm)
    path = root / "curve.json"
    points: list[dict[str, Any]] = json.loads(path.read_text()) if path.exists() else []
    db, blobs = open_store(root)
    category = GarmentCategory(config.category)
    steps = 0 if arm == "expert" else config.steps
    for step in tqdm(range(len(points), steps + 1), desc=arm, initial=len(points), total=steps + 1):
        started = time.monotonic()
        if arm == "expert":
            scores = evaluate(ExpertDecider, held_out_garments(db, category), evaluation(config))
            points.append(point(scores, 0, None, time.monotonic() - started, config.seed))
        elif step == 0:  # the stage-1 checkpoint every arm starts from, evaluated once
            points.append({**json.loads((config.out / "base" / "first_point.json").read_text()),
                           "published": True, "current": 1})
        else:
            collect(db, blobs, config, step)
            until = min(points[-1]["feedback"] + config.per_step, config.budget)
            if arm in FEEDBACK_ARMS:
                feedback = annotate(root, db, config, arm, until)
            else:
                feedback = until  # the budget the feedback arms spent by this step
            outcome = learn(db, blobs, config, root, feedback=arm != "ablation")
            scores = evaluate_checkpoint(db, blobs, outcome.version, evaluation(config))
            points.append({**point(scores, feedback, outcome.version, time.monotonic() - started, config.seed + step),
                           "published": outcome.published, "current": current_checkpoint(db, category).version})
        path.write_text(json.dumps(points, indent=1))
    db.dispose()
    return points


# ---- report --------------------------------------------------------------------------------


def table(curves: dict[str, list[dict[str, Any]]]) -> str:
    """One row per point: the candidate scored, the gate's decision, and the version then serving."""
    lines = [f"{'arm':<10} {'feedback':>8} {'version':>7} {'gate':>9} {'serving':>7} "
             + " ".join(f"{name:>21}" for name in METRICS) + f" {'wall s':>8}"]
    for arm, points in curves.items():
        for p in points:
            version, gate, serving = ("", "", "") if arm == "expert" else (
                p["version"], "published" if p["published"] else "rejected", p["current"])
            cells = " ".join(f"{p[name][0]:.3f} [{p[name][1]:.3f},{p[name][2]:.3f}]" for name in METRICS)
            lines.append(f"{arm:<10} {p['feedback']:>8} {version:>7} {gate:>9} {serving:>7} {cells} {p['seconds']:>8.0f}")
    differences = paired_differences(curves)
    if differences:
        lines.append(f"\npaired, per evaluation episode: arm - {BASELINE_ARM} (mean [95 % bootstrap interval])")
        lines.append(f"{'arm':<10} {'feedback':>8} {'episodes':>8} " + " ".join(f"{name:>24}" for name in METRICS))
        for arm, rows in differences.items():
            for row in rows:
                cells = " ".join(f"{row[name][0]:+.3f} [{row[name][1]:+.3f},{row[name][2]:+.3f}]" for name in METRICS)
                lines.append(f"{arm:<10} {row['feedback']:>8} {row['episodes']:>8} {cells}")
    return "\n".join(lines)


def paired_differences(curves: dict[str, list[dict[str, Any]]]) -> dict[str, list[dict[str, Any]]]:
    """Each feedback arm's paired differences from the baseline arm, when both were run."""
    if BASELINE_ARM not in curves:
        return {}
    return {arm: paired(curves[arm], curves[BASELINE_ARM]) for arm in curves if arm in FEEDBACK_ARMS}


def plot(curves: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """The scores per arm (top row) and, when the ablation ran, each feedback arm's paired
    difference from it (bottom row, 0 dashed): what the feedback changed, episode by episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    differences = paired_differences(curves)
    rows = 2 if any(differences.values()) else 1
    figure, axes = plt.subplots(rows, len(METRICS), figsize=(5 * len(METRICS), 4 * rows), constrained_layout=True,
                                squeeze=False)
    learning = [arm for arm in curves if arm != "expert"]
    widest = max((p["feedback"] for arm in learning for p in curves[arm]), default=0) or 1
    colours = {arm: f"C{i}" for i, arm in enumerate(learning)}
    for axis, name in zip(axes[0], METRICS):
        for arm, points in curves.items():
            if arm == "expert":
                mean, low, high = points[0][name]
                axis.axhspan(low, high, color="grey", alpha=0.2)
                axis.axhline(mean, color="grey", linestyle="--", label="expert")
                continue
            x = [p["feedback"] + _dodge(arm, learning, widest) for p in points]
            mean = np.array([p[name][0] for p in points])
            error = np.array([[p[name][0] - p[name][1], p[name][2] - p[name][0]] for p in points]).T
            axis.errorbar(x, mean, yerr=error, marker="o", capsize=3, label=arm, color=colours[arm])
            rejected = [k for k, p in enumerate(points) if not p["published"]]
            axis.plot([x[k] for k in rejected], mean[rejected], "o", markerfacecolor="white",
                      markeredgecolor=colours[arm], zorder=3)
        axis.set_xlabel("feedback samples (hollow: the gate rejected that candidate)")
        axis.set_title({"coverage": "coverage after unfolding", "iou": "IoU after unfolding",
                        "success": "success (both folds, <= 10 steps)"}[name])
        axis.set_ylim(0, 1)
    axes[0][0].legend()
    if rows == 2:
        for axis, name in zip(axes[1], METRICS):
            axis.axhline(0.0, color="grey", linestyle="--")
            for arm, diffs in differences.items():
                x = [row["feedback"] + _dodge(arm, learning, widest) for row in diffs]
                mean = np.array([row[name][0] for row in diffs])
                error = np.array([[row[name][0] - row[name][1], row[name][2] - row[name][0]] for row in diffs]).T
                axis.errorbar(x, mean, yerr=error, marker="o", capsize=3, label=f"{arm} - {BASELINE_ARM}",
                              color=colours[arm])
            axis.set_xlabel("feedback samples")
            axis.set_title(f"{name} minus the {BASELINE_ARM}, paired (95 %)")
        axes[1][0].legend()
    figure.savefig(path, dpi=120)


def _dodge(arm: str, learning: list[str], widest: int) -> float:
    """A small x offset per arm, so arms at one x stay apart."""
    return (learning.index(arm) - (len(learning) - 1) / 2) * 0.012 * widest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("var/bench/learning_curve"))
    parser.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, of {', '.join(ARMS)}")
    parser.add_argument("--report", action="store_true",
                        help="run nothing: the table and plot of the points the arms recorded (arms run apart)")
    for field in dataclasses.fields(CurveConfig):
        if field.name not in ("out",):
            parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default), default=field.default)
    args = parser.parse_args()
    arms = [arm for arm in args.arms.split(",") if arm]
    unknown = sorted(set(arms) - set(ARMS))
    if unknown:
        parser.error(f"unknown arm {', '.join(unknown)}; choose from {', '.join(ARMS)}")
    values = {field.name: getattr(args, field.name) for field in dataclasses.fields(CurveConfig)}
    config = CurveConfig(**{**values, "out": args.out.resolve()})
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.report:
        recorded = {arm: config.out / arm / "curve.json" for arm in arms}
        missing = [arm for arm, path in recorded.items() if not path.exists()]
        if missing:
            parser.error(f"no points recorded under {config.out} for {', '.join(missing)}")
        curves = {arm: json.loads(path.read_text()) for arm, path in recorded.items()}
    else:
        curves = {arm: run_arm(config, arm) for arm in arms}
    print(table(curves))
    plot(curves, config.out / "curve.png")
    (config.out / "curve.json").write_text(json.dumps(curves, indent=1))
    print(f"wrote {config.out / 'curve.png'} and {config.out / 'curve.json'}")


if __name__ == "__main__":
    main()
