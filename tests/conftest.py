"""Fixtures every test area shares: a fresh, migrated database per test (SQLite, and
PostgreSQL for tests that ask for both backends) and a blob store in a temporary folder.

PostgreSQL runs on 127.0.0.1:5432 on every machine of this project; when it is expected and
unreachable the run fails loudly instead of skipping (FOLDLOOP_TEST_POSTGRES_URL overrides
the server)."""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from store.blobs import LocalBlobStore
from store.db import Database
from store.migrate import upgrade
from store.models import Base

# as in foldloop.cli: OpenMP threads must not spin on a shared machine (set before torch loads)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# strong password hashing costs ~0.25 s a call; tests create and log in many accounts
os.environ.setdefault("FOLDLOOP_PASSWORD_HASH_METHOD", "pbkdf2:sha256:1000")

POSTGRES_ADMIN_URL = os.environ.get(
    "FOLDLOOP_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def _postgres_url(database: str) -> str:
    return POSTGRES_ADMIN_URL.rsplit("/", 1)[0] + "/" + database


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[str]:
    """A throwaway PostgreSQL database for this test run, migrated once; its URL."""
    name = f"foldloop_test_{uuid.uuid4().hex[:10]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
    except Exception as error:  # noqa: BLE001 - any failure here means no server
        pytest.fail(f"PostgreSQL is expected at {POSTGRES_ADMIN_URL} and is unreachable: {error}", pytrace=False)
    url = _postgres_url(name)
    upgrade(url)
    yield url
    with admin.connect() as connection:
        connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="session")
def postgres_databases(postgres_server: str) -> Iterator[Callable[[str], str]]:
    """Makes migrated PostgreSQL databases of their own (the URL of each) for session-scoped
    stores that tests only read, which ``any_db``'s emptying of the shared one would wipe;
    all are dropped at the end of the run."""
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    names: list[str] = []

    def make(purpose: str) -> str:
        name = f"foldloop_test_{purpose}_{uuid.uuid4().hex[:8]}"
        with admin.connect() as connection:
            connection.execute(text(f'CREATE DATABASE "{name}"'))
        names.append(name)
        url = _postgres_url(name)
        upgrade(url)
        return url

    yield make
    with admin.connect() as connection:
        for name in names:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A migrated SQLite file that each test copies instead of migrating again."""
    path = tmp_path_factory.mktemp("template") / "foldloop.db"
    upgrade(f"sqlite:///{path}")
    return path


def _empty_postgres(url: str) -> None:
    """Remove every row (the schema stays migrated) so a test starts from an empty store, as a
    migration leaves it (its one seeded row back)."""
    engine = create_engine(url)
    with engine.begin() as connection:
        tables = ", ".join(f'"{table.name}"' for table in Base.metadata.sorted_tables)
        connection.execute(text(f"TRUNCATE {tables} RESTART IDENTITY CASCADE"))
        connection.execute(text("INSERT INTO credential_epoch (id, value) VALUES (1, 0)"))  # as migrated
    engine.dispose()


def make_database(kind: str, tmp_path: Path, request: pytest.FixtureRequest) -> Database:
    """A migrated, empty database of ``kind`` ("sqlite" or "postgresql")."""
    if kind == "sqlite":
        path = tmp_path / "foldloop.db"
        shutil.copyfile(request.getfixturevalue("sqlite_template"), path)
        url = f"sqlite:///{path}"
    else:
        url = request.getfixturevalue("postgres_server")
        _empty_postgres(url)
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
