"""``foldloop sim ...``: look at what the simulator does."""

from __future__ import annotations

from pathlib import Path

import click

from store.enums import GarmentCategory, Split


@click.group()
def sim() -> None:
    """The garment simulator."""


@sim.command()
@click.option("--category", type=click.Choice([c.value for c in GarmentCategory]), required=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
def preview(category: str, seed: int, out: Path) -> None:
    """Run one expert episode and write a PNG strip of RGB/depth/mask before and after each step."""
    from robot_worker.sim.expert import ActionType, execute, expert_action
    from robot_worker.sim.garment import garment_set
    from robot_worker.sim.preview import strip, write_png
    from robot_worker.sim.rig import SimRig
    from robot_worker.sim.expert import StepRecord

    template = garment_set(category, Split.train, seed + 1, seed=0)[seed]
    rig = SimRig(template, seed)
    recipe, _ = rig.reset()
    records, after, folds = [], [], 0
    for _ in range(10):
        obs, before = rig.observe(), rig.metrics()
        action = expert_action(rig, obs, folds)
        outcome = execute(rig, action)
        now = rig.observe()
        records.append(StepRecord(obs, action, outcome, before, rig.metrics()))
        after.append((now.rgb, now.depth, now.mask))
        if action.action_type is ActionType.done:
            break
        if action.action_type in (ActionType.fold1, ActionType.fold2) and outcome is not None and outcome.ok:
            folds += 1
    write_png(strip(records, after), out)
    click.echo(f"wrote {out}: {len(records)} steps from {recipe}, final coverage {records[-1].after.coverage:.2f}")
