"""Fixtures every test area shares: a fresh, migrated database per test (SQLite, and
PostgreSQL for tests that ask for both backends) and a blob store in a temporary folder.

PostgreSQL runs on 127.0.0.1:5432 on every machine of this project; when it is expected and
unreachable the run fails loudly instead of skipping (FOLDLOOP_TEST_POSTGRES_URL overrides
the server)."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from store.blobs import LocalBlobStore
from store.db import Database
from store.migrate import upgrade

POSTGRES_ADMIN_URL = os.environ.get(
    "FOLDLOOP_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def _postgres_url(database: str) -> str:
    return POSTGRES_ADMIN_URL.rsplit("/", 1)[0] + "/" + database


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[str]:
    """A throwaway PostgreSQL database for this test run; its URL."""
    name = f"foldloop_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as error:  # noqa: BLE001 - any failure here means no server
        pytest.fail(f"PostgreSQL is expected at {POSTGRES_ADMIN_URL} and is unreachable: {error}", pytrace=False)
    yield _postgres_url(name)
    with admin.connect() as connection:
        connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


def _reset_postgres(url: str) -> None:
    engine = create_engine(url, isolation_level="AUTOCOMMIT")
    with engine.connect() as connection:
        connection.execute(text("DROP SCHEMA public CASCADE"))
        connection.execute(text("CREATE SCHEMA public"))
    engine.dispose()


def make_database(kind: str, tmp_path: Path, request: pytest.FixtureRequest) -> Database:
    """A migrated, empty database of ``kind`` ("sqlite" or "postgresql")."""
    if kind == "sqlite":
        url = f"sqlite:///{tmp_path / 'foldloop.db'}"
    else:
        url = request.getfixturevalue("postgres_server")
        _reset_postgres(url)
    upgrade(url)
    return Database(url)


@pytest.fixture(params=["sqlite", "postgresql"])
def any_db(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Database]:
    """The same test on both databases the store supports."""
    db = make_database(request.param, tmp_path, request)
    yield db
    db.dispose()


@pytest.fixture
def db(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Database]:
    """A migrated SQLite database in the test's temporary folder."""
    database = make_database("sqlite", tmp_path, request)
    yield database
    database.dispose()


@pytest.fixture
def blobs(tmp_path: Path) -> LocalBlobStore:
    return LocalBlobStore(tmp_path / "blobs")
