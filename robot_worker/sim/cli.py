"""``foldloop sim ...``: look at what the simulator does."""

from __future__ import annotations

import dataclasses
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
@click.option("--spacing", type=click.FloatRange(0.01, 0.1), default=None,
              help="Cloth grid step (m), as the worker's --sim-spacing; default: the garment's own (~2 cm).")
def preview(category: str, seed: int, out: Path, spacing: float | None) -> None:
    """Run one expert episode and write a PNG strip of RGB/depth/mask before and after each step."""
    from robot_worker.sim.expert import run_expert_episode
    from robot_worker.sim.garment import garment_set
    from robot_worker.sim.preview import strip, write_png
    from robot_worker.sim.rig import SimRig

    template = garment_set(category, Split.train, seed + 1, seed=0)[seed]
    if spacing is not None:
        template = dataclasses.replace(template, spacing=spacing)
    rig = SimRig(template, seed)
    recipe, _ = rig.reset()
    records = run_expert_episode(rig)  # the very episode the bench and the learner see
    # a step's "after" is the next step's observation; the last one is observed once more
    seen = [record.observation for record in records[1:]] + [rig.observe()]
    write_png(strip(records, [(obs.rgb, obs.depth, obs.mask) for obs in seen]), out)
    click.echo(f"wrote {out}: {len(records)} steps from {recipe}, final coverage {records[-1].after.coverage:.2f}")


@sim.command("garments")
@click.option("--per-split", type=click.IntRange(1, 100), default=4, show_default=True,
              help="Garments per category for each of train and test.")
@click.option("--seed", type=int, default=0, show_default=True)
def garments(per_split: int, seed: int) -> None:
    """Register the simulator's seeded train and test garments of both categories in the store,
    with the template parameters that rebuild their meshes. Garments already there are kept."""
    from sqlalchemy import select

    from robot_worker.sim.garment import garment_set
    from store.db import open_database
    from store.models import Garment

    database = open_database()
    with database.transaction() as session:
        existing = set(session.scalars(select(Garment.name)))
        added = 0
        for category in GarmentCategory:
            for split in Split:
                for index, template in enumerate(garment_set(category, split, per_split, seed=seed)):
                    name = f"sim-{category.value}-{split.value}-{index:03d}"
                    if name in existing:
                        continue
                    extent = template.outline.max(axis=0) - template.outline.min(axis=0)
                    session.add(Garment(name=name, category=category, split=split, width_m=float(extent[0]),
                                        length_m=float(extent[1]), material="simulated cloth",
                                        template_params=template.params))
                    added += 1
    click.echo(f"{added} simulator garments added ({len(existing)} garments were already in the store)")
