"""``foldloop pretrain`` (stage 1) and ``foldloop learner`` (the stage-2 daemon).

    foldloop pretrain --category long_sleeve --config tiny --episodes 20
    foldloop learner --category long_sleeve --min-new 20 --devices auto
    torchrun --nproc-per-node 2 -m foldloop.cli learner --category long_sleeve --devices 2
"""

from __future__ import annotations

import dataclasses
import signal
from pathlib import Path

import click

from learner.fling_stage import FlingStageConfig
from learner.daemon import STAGE2_TRAIN, LearnerConfig
from learner.pretrain import STAGE1_TRAIN, PretrainConfig
from learner.scorer import ScorerConfig
from learner.sim_eval import SimEvalConfig
from store.enums import GarmentCategory

CATEGORIES = click.Choice([c.value for c in GarmentCategory])


def _term_weights(values: tuple[str, ...], demo: dict[str, float],
                  feedback: dict[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """``--term SOURCE.TERM=WEIGHT`` values on top of a config's own per-source overrides."""
    from learner.hybrid import check_terms

    merged = {"demo": dict(demo), "feedback": dict(feedback)}
    for value in values:
        name, _, weight = value.partition("=")
        source, _, term = name.partition(".")
        if source not in merged or not term or not weight:
            raise click.BadParameter(f"{value!r} is not SOURCE.TERM=WEIGHT with SOURCE demo or feedback "
                                     f"(e.g. demo.reward_c=0)", param_hint="--term")
        try:
            merged[source][term] = float(weight)
            check_terms(merged[source])
        except ValueError as error:
            raise click.BadParameter(f"{value!r}: {error}", param_hint="--term") from None
    return merged["demo"], merged["feedback"]


TERM_HELP = ("Override one loss term's weight for one source, as SOURCE.TERM=WEIGHT (demo or feedback; "
             "e.g. demo.reward_c=0). Repeat for several.")


def _devices(value: str) -> int | str:
    if value == "auto":
        return value
    try:
        count = int(value)
    except ValueError:
        raise click.BadParameter(f"{value!r} is not 'auto' or a number of devices") from None
    if count < 1:
        raise click.BadParameter(f"need at least one device, got {count}")
    return count


@click.command()
@click.option("--category", type=CATEGORIES, required=True, help="The garment category to pretrain.")
@click.option("--config", "config_name", type=click.Choice(["tiny", "paper"]), default="tiny", show_default=True,
              help="The UFONet preset.")
@click.option("--episodes", type=click.IntRange(1, 10_000), default=PretrainConfig.episodes, show_default=True,
              help="Expert episodes on the training garments (in all, over restarts).")
@click.option("--workers", type=click.IntRange(1, 64), default=1, show_default=True,
              help="In-process simulator workers collecting them.")
@click.option("--steps", type=click.IntRange(1), default=STAGE1_TRAIN.max_steps, show_default=True,
              help="Training steps at most; training stops sooner once the held-out demonstration loss has "
                   "stopped falling (checked every 50 steps).")
@click.option("--minutes", type=click.FloatRange(min=0.1), default=STAGE1_TRAIN.max_seconds / 60, show_default=True,
              help="Training minutes at most.")
@click.option("--batch-size", type=click.IntRange(1, 1024), default=STAGE1_TRAIN.batch_size, show_default=True)
@click.option("--lr", type=click.FloatRange(min=0.0, min_open=True), default=STAGE1_TRAIN.lr, show_default=True)
@click.option("--eval-episodes", type=click.IntRange(0, 1000), default=SimEvalConfig.episodes, show_default=True,
              help="Episodes on the held-out garments after training (0: skip).")
@click.option("--baselines", is_flag=True, help="Also evaluate the scripted expert and the untrained network.")
@click.option("--sim-spacing", type=click.FloatRange(0.01, 0.1), default=0.04, show_default=True,
              help="Simulated cloth grid step in metres for collection and evaluation.")
@click.option("--devices", default="1", show_default=True, help="'auto' or how many devices to train on.")
@click.option("--term", "terms", multiple=True, metavar="SOURCE.TERM=WEIGHT", help=TERM_HELP)
@click.option("--fling-states", type=click.IntRange(0), default=FlingStageConfig.states, show_default=True,
              help="Stage 1b: logged states flung from several pairs each in the simulator, to teach the pair "
                   "scorer a ranking (0: skip).")
@click.option("--fling-pairs", type=click.IntRange(2, 28), default=FlingStageConfig.pairs, show_default=True,
              help="Pairs flung from each of those states.")
@click.option("--fling-oracle", type=click.Choice(["quick", "rollout"]), default=FlingStageConfig.oracle,
              show_default=True, help="quick: the solver at half its substeps (72 % of the cost); rollout: the "
                                      "worker's own.")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("var/learner"),
              show_default=True, help="Where the resumable training state lives.")
def pretrain(category: str, config_name: str, episodes: int, workers: int, steps: int, minutes: float,
             batch_size: int, lr: float, eval_episodes: int, baselines: bool, sim_spacing: float, devices: str,
             terms: tuple[str, ...], fling_states: int, fling_pairs: int, fling_oracle: str, state_dir: Path) -> None:
    """Stage 1: collect expert episodes, train on them, evaluate on the test garments and
    publish version 1. Run it again after an interruption: it goes on where it stopped."""
    from learner.pretrain import expert_baseline
    from learner.pretrain import pretrain as run_pretrain
    from learner.sim_eval import evaluate, held_out_garments, model_decider
    from policy.config import get_config
    from policy.ufonet import UFONet
    from store.blobs import open_blob_store
    from store.db import open_database

    sim = SimEvalConfig(episodes=eval_episodes, sim_spacing=sim_spacing) if eval_episodes else None
    demo_terms, feedback_terms = _term_weights(terms, STAGE1_TRAIN.demo_terms, STAGE1_TRAIN.feedback_terms)
    config = PretrainConfig(
        GarmentCategory(category), config_name=config_name, episodes=episodes, workers=workers,
        train=dataclasses.replace(STAGE1_TRAIN, max_steps=steps, max_seconds=minutes * 60, batch_size=batch_size,
                                  lr=lr, devices=_devices(devices), demo_terms=demo_terms,
                                  feedback_terms=feedback_terms),
        fling=FlingStageConfig(states=fling_states, pairs=fling_pairs, oracle=fling_oracle, workers=workers),  # type: ignore[arg-type]
        sim_eval=sim, sim_spacing=sim_spacing, state_dir=state_dir.resolve())
    db, blobs = open_database(), open_blob_store()
    signal.signal(signal.SIGTERM, _interrupt)  # as Ctrl-C: the episode in flight is given back
    result = run_pretrain(db, blobs, config)
    if result is None:
        click.echo("a stopped pretrain had stored version 1; it is published now")
        return
    kept = "" if result.train.best_step is None else f" (kept step {result.train.best_step}'s weights)"
    click.echo(f"published v{result.version}: {result.train.steps} steps in {result.train.seconds:.0f} s{kept}; "
               f"held-out demonstration loss {result.scores['demo_loss']:.4g} "
               f"(untrained {result.untrained_scores['demo_loss']:.4g})")
    if result.fling is not None:
        fling = result.fling
        ranking = (f"held-out pair ranking accuracy {fling['ranking_accuracy_before']:.3f} -> "
                   f"{fling['ranking_accuracy_after']:.3f} ({fling['held_out_comparisons']} comparisons of "
                   f"{fling['held_out_states']} states)" if fling["held_out_comparisons"] else
                   "no held-out state to measure the ranking on (collect more episodes)")
        click.echo(f"fling stage: {fling['flings']} flings from {fling['states']} states; {ranking}")
    if result.sim is not None:
        click.echo("held-out garments: " + _sim_line(result.sim))
        if baselines:
            garments = held_out_garments(db, config.category)
            untrained = evaluate(model_decider(UFONet(get_config(config_name)), None), garments, sim)
            click.echo("untrained network: " + _sim_line(untrained))
            click.echo("scripted expert:   " + _sim_line(expert_baseline(db, config.category, sim)))


def _interrupt(signum: int, _frame: object) -> None:
    """SIGTERM (``foldloop up``, a service manager, a background job's only stop) stops a pretrain
    the way Ctrl-C does, so the workers give their episodes back and a rerun goes on from there."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


def _sim_line(scores: dict) -> str:
    return (f"coverage after unfolding {scores['coverage_after_unfolding']:.3f}, IoU {scores['iou_after_unfolding']:.3f}, "
            f"success {scores['success_rate']:.2f} over {scores['episodes']} episodes")


@click.command()
@click.option("--category", type=CATEGORIES, required=True, help="The garment category to fine-tune.")
@click.option("--min-new", type=click.IntRange(1), default=LearnerConfig.min_new, show_default=True,
              help="New annotations since the data of the newest training that start a training.")
@click.option("--steps", type=click.IntRange(1), default=STAGE2_TRAIN.max_steps, show_default=True,
              help="Hybrid steps per training at most.")
@click.option("--max-seconds", type=click.FloatRange(min=1.0), default=STAGE2_TRAIN.max_seconds, show_default=True,
              help="Seconds of hybrid steps per training at most (the scorer pass comes after them).")
@click.option("--batch-size", type=click.IntRange(1, 1024), default=STAGE2_TRAIN.batch_size, show_default=True)
@click.option("--demo-weight", type=click.FloatRange(min=0.0), default=STAGE2_TRAIN.demo_weight, show_default=True,
              help="Weight of the demonstration loss beside the feedback loss (1).")
@click.option("--eval-episodes", type=click.IntRange(0, 1000), default=SimEvalConfig.episodes, show_default=True,
              help="Simulation episodes per checkpoint evaluation between trainings, the same for a checkpoint "
                   "and its parent; it is rolled back when worse beyond their paired difference's noise (0: none).")
@click.option("--poll", "poll_seconds", type=click.FloatRange(min=0.1), default=10.0, show_default=True)
@click.option("--devices", default="1", show_default=True, help="'auto' or how many devices to train on.")
@click.option("--loader-workers", type=click.IntRange(0, 64), default=0, show_default=True,
              help="Processes reading blobs for each data loader.")
@click.option("--state-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("var/learner"),
              show_default=True, help="Where the resumable training state lives.")
@click.option("--term", "terms", multiple=True, metavar="SOURCE.TERM=WEIGHT", help=TERM_HELP)
@click.option("--scorer-steps", type=click.IntRange(0), default=ScorerConfig.steps, show_default=True,
              help="Steps of the pair scorer alone on the comparisons after the hybrid steps (0: none).")
@click.option("--once", is_flag=True, help="Look once (train if due, else evaluate), then exit.")
def learner(category: str, min_new: int, steps: int, max_seconds: float, batch_size: int, demo_weight: float,
            eval_episodes: int, poll_seconds: float, devices: str, loader_workers: int, state_dir: Path,
            terms: tuple[str, ...], scorer_steps: int, once: bool) -> None:
    """Stage 2: fine-tune the current checkpoint on the hybrid loss whenever enough new
    annotations arrived (or "train now" was pressed), publish or reject it by the validation
    gate, and between trainings evaluate it in simulation and roll back a worse one."""
    from learner.daemon import run
    from learner.sim_eval import check_current
    from store.blobs import open_blob_store
    from store.db import open_database

    demo_terms, feedback_terms = _term_weights(terms, STAGE2_TRAIN.demo_terms, STAGE2_TRAIN.feedback_terms)
    config = LearnerConfig(
        GarmentCategory(category), min_new=min_new, poll_seconds=poll_seconds, state_dir=state_dir.resolve(),
        train=dataclasses.replace(STAGE2_TRAIN, max_steps=steps, max_seconds=max_seconds, batch_size=batch_size,
                                  demo_weight=demo_weight, devices=_devices(devices), num_workers=loader_workers,
                                  demo_terms=demo_terms, feedback_terms=feedback_terms),
        scorer=ScorerConfig(steps=scorer_steps))
    db, blobs = open_database(), open_blob_store()
    sim = SimEvalConfig(episodes=eval_episodes) if eval_episodes else None
    evaluate = None if sim is None else (lambda: check_current(db, blobs, config.category, sim))
    run(db, blobs, config, once=once, evaluate=evaluate)
