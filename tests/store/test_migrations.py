"""Alembic is the only way the schema changes: the migrated schema is exactly the models'."""

from __future__ import annotations

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from factories import make_garment
from sqlalchemy import select, text
from sqlalchemy.exc import IntegrityError

from store.enums import Backend, GarmentCategory, InitRecipe
from store.migrate import alembic_config, current_revision, upgrade
from store.models import Base, CollectionRound, Episode, WorkerHeartbeat
from store.rounds import RoundSpec, start_round


def test_migrated_schema_matches_the_models(any_db):
    with any_db.engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []


def test_upgrade_is_idempotent(any_db):
    before = current_revision(any_db.url)
    upgrade(any_db.url)
    assert current_revision(any_db.url) == before is not None


def test_episodes_written_under_the_old_recipe_name_are_renamed(any_db):
    """A store from before the rename holds ``corner_pick_place``, which the simulator refuses."""
    garment = make_garment(any_db)
    spec = RoundSpec(name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id],
                     target_episodes=40, backend=Backend.sim, seed=1)
    start_round(any_db, spec, actor="test")
    command.downgrade(alembic_config(any_db.url), "0006")
    assert "corner_pick_place" in _recipe_kinds(any_db)
    upgrade(any_db.url)
    assert _recipe_kinds(any_db) == {recipe.value for recipe in InitRecipe}


def _recipe_kinds(db) -> set[str]:
    with db.engine.connect() as connection:
        return {recipe["kind"] for recipe in connection.scalars(select(Episode.init_recipe))}


def test_rounds_and_heartbeats_of_the_real_backend_become_rig(any_db):
    """A store from before 0010 says ``real``; after it, ``rig``, and ``real`` is refused."""
    garment = make_garment(any_db)
    spec = RoundSpec(name="r", category=GarmentCategory.long_sleeve, garment_ids=[garment.id],
                     target_episodes=1, backend=Backend.sim, seed=1)
    round_id = start_round(any_db, spec, actor="test").id
    command.downgrade(alembic_config(any_db.url), "0009")
    with any_db.engine.begin() as connection:
        connection.execute(text("UPDATE collection_rounds SET backend = 'real'"))
        connection.execute(text("INSERT INTO worker_heartbeats (worker_id, hostname, backend, state, message, "
                                "last_seen) VALUES ('w', 'h', 'real', 'idle', '', CURRENT_TIMESTAMP)"))
    upgrade(any_db.url)
    with any_db.session() as session:
        assert session.get(CollectionRound, round_id).backend is Backend.rig
        assert session.get(WorkerHeartbeat, "w").backend is Backend.rig
    with pytest.raises(IntegrityError), any_db.engine.begin() as connection:
        connection.execute(text("UPDATE collection_rounds SET backend = 'real'"))
