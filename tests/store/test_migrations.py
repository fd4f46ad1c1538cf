"""Alembic is the only way the schema changes: the migrated schema is exactly the models'."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from store.migrate import current_revision, upgrade
from store.models import Base


def test_migrated_schema_matches_the_models(any_db):
    with any_db.engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []


def test_upgrade_is_idempotent(any_db):
    before = current_revision(any_db.url)
    upgrade(any_db.url)
    assert current_revision(any_db.url) == before is not None
