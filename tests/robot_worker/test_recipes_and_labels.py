"""One vocabulary from the store to the rig and back out: every initial-state recipe the store
writes resets the simulator, and the expert's action points keep their meaning (left pick,
right pick, left place, right place) from the rig through the store to the MCAP export's labels."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from factories import make_garment
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mocks.mock_rig import sim_garment, start
from sqlalchemy import select

from export.mcap_writer import ExportFilters, write_export
from export.schemas import EXECUTED_TOPIC
from robot_worker.episode import EpisodeConfig
from robot_worker.rig import Rig
from robot_worker.sim.garment import garment_set
from robot_worker.sim.rig import SimRig
from robot_worker.worker import Worker, WorkerConfig
from store.enums import INIT_RECIPE_WEIGHTS, Backend, InitRecipe, RoundPolicy, draw_init_recipe
from store.models import Episode, Sample


def _coarse(category: str = "short_sleeve"):
    return dataclasses.replace(garment_set(category, "train", 1)[0], spacing=0.035)


def test_the_recipe_weights_are_the_papers_and_draws_follow_them():
    assert INIT_RECIPE_WEIGHTS == {InitRecipe.random_lift: 0.7, InitRecipe.corner_pick_and_place: 0.3}
    draws = [draw_init_recipe(u) for u in np.linspace(0, 1, 1000, endpoint=False)]
    assert draws.count(InitRecipe.random_lift) == 700
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        draw_init_recipe(1.0)


def test_the_simulator_refuses_an_unknown_recipe_by_name():
    with pytest.raises(ValueError, match="unknown initial recipe 'corner_pick_place'; choose random_lift"):
        SimRig(_coarse(), seed=0).reset("corner_pick_place")


@pytest.mark.slow
def test_every_recipe_the_store_writes_resets_a_simulated_rig(db):
    collection_round = start(db, make_garment(db), episodes=30, seed=3)
    with db.session() as session:
        kinds = {e.init_recipe["kind"] for e in session.scalars(select(Episode).where(Episode.round_id == collection_round.id))}
    assert kinds == {recipe.value for recipe in InitRecipe}
    for kind in sorted(kinds):
        rig = SimRig(_coarse(), seed=1)
        assert isinstance(rig, Rig)  # the simulator implements the worker's rig protocol
        recipe, outcome = rig.reset(kind)
        assert recipe.value == kind and outcome.ok
        assert np.isfinite(rig.positions).all() and len(rig.observe().points_xyz) > 500


@pytest.mark.slow
def test_the_experts_fold_points_reach_the_export_labelled_left_and_right(db, blobs, tmp_path):
    """A flat shirt, so the expert folds at once: its left pick is the cuff at smaller x (the
    left arm's side), and the export labels that very point "left pick"."""
    garment = sim_garment(db, category="short_sleeve")
    collection_round = start(db, garment, episodes=1, policy=RoundPolicy.expert)

    def flat_rig(claimed):
        rig = SimRig(_coarse(), claimed.seed)
        rig.reset = lambda recipe=None: (InitRecipe(recipe), None)  # keep it lying flat and canonical
        rig.cloth.set_state(rig.mesh.canonical.copy())
        return rig

    config = WorkerConfig(backend=Backend.sim, worker_id="w", once=True, heartbeat_seconds=0.2,
                          episode=EpisodeConfig(max_steps=1))
    Worker(db, blobs, config, make_rig=flat_rig).run()
    with db.session() as session:
        (sample,) = session.scalars(select(Sample).join(Episode).where(Episode.round_id == collection_round.id))
    assert sample.action_type.value == "fold1"
    points = np.array(sample.action_points)
    assert points[0, 0] < points[1, 0]  # left pick at smaller x
    export = tmp_path / "fold.mcap"
    with export.open("wb") as out:
        write_export(db, blobs, out, ExportFilters(round_id=collection_round.id))
    with export.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        (update,) = [message for *_, message in reader.iter_decoded_messages(topics=[EXECUTED_TOPIC])]
    (entity,) = update.entities
    labelled = {text.text: (text.pose.position.x, text.pose.position.y) for text in entity.texts}
    assert set(labelled) == {f"fold1 {name}" for name in ("left pick", "right pick", "left place", "right place")}
    for index, name in enumerate(("left pick", "right pick", "left place", "right place")):
        assert labelled[f"fold1 {name}"] == pytest.approx(tuple(points[index, :2]))
