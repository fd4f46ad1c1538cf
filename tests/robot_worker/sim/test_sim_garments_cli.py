"""``foldloop sim garments`` registers rebuildable simulator garments an operator can pick."""

from __future__ import annotations

from click.testing import CliRunner
from sqlalchemy import select

from foldloop.cli import main
from robot_worker.sim.garment import GarmentTemplate
from store.models import Garment


def test_sim_garments_are_registered_once_and_rebuild(db, monkeypatch):
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", db.url)
    runner = CliRunner()
    first = runner.invoke(main, ["sim", "garments", "--per-split", "2"])
    again = runner.invoke(main, ["sim", "garments", "--per-split", "2"])
    assert first.exit_code == 0 and "8 simulator garments added" in first.output
    assert "0 simulator garments added" in again.output
    with db.session() as session:
        garments = list(session.scalars(select(Garment).order_by(Garment.name)))
    assert {(g.category.value, g.split.value) for g in garments} == {
        (c, s) for c in ("long_sleeve", "short_sleeve") for s in ("train", "test")
    }
    shirt = GarmentTemplate.from_params(garments[0].template_params)
    assert abs((shirt.outline[:, 0].max() - shirt.outline[:, 0].min()) - garments[0].width_m) < 1e-6
    assert 0.38 <= garments[0].width_m <= 1.67 and 0.5 <= garments[0].length_m <= 1.0
