"""Fixtures of the reliability suites; the pieces they share are in ``reliability.world``."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from reliability.world import World, build_world

from store.db import Database


@pytest.fixture
def world(db: Database, tmp_path: Path) -> Iterator[World]:
    """The served app over a SQLite store with every kind of caller."""
    yield build_world(db, tmp_path)


@pytest.fixture(params=["sqlite", "postgresql"])
def any_world(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[World]:
    """The same, on SQLite and on PostgreSQL."""
    from conftest import make_database  # tests/conftest.py

    db = make_database(request.param, tmp_path, request)
    yield build_world(db, tmp_path, samples=8)
    db.dispose()
