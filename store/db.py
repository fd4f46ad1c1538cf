"""Engine and sessions. One ``Database`` per process, shared by its threads.

SQLite is configured for several processes at once: WAL journal, foreign keys, a busy timeout,
and ``BEGIN IMMEDIATE`` for ``transaction()`` so a write transaction takes the write lock when
it starts instead of failing halfway when it tries to upgrade a read lock. Plain ``session()``
reads begin deferred and never wait for a writer.

A web request runs inside ``Database.scope()``: its sessions and transactions, each still its
own, share one connection, taken from the pool at the first of them and given back when the
request ends. Every checkout costs a round trip (the pool's pre-ping) and a request used to
check out two or three.

``snapshot()`` is the read that needs one transaction: a consistent view of the store for a
reader that runs many statements or streams rows with a server-side cursor (``yield_per``),
which PostgreSQL allows only inside a transaction block, so never in the autocommit of
``session()``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.exc import DisconnectionError
from sqlalchemy.orm import Session, sessionmaker

SQLITE_BUSY_TIMEOUT_MS = 30_000
PING_VALUE = "foldloop_ping_value"  # where a connection keeps what its checkout's ping read
_SQLITE_BEGIN = "foldloop_sqlite_begin"


def make_engine(url: str, *, ping: str | None = None, **kwargs: Any) -> Engine:
    """Create an engine for ``url``; SQLite gets the pragmas and locking described above.
    ``ping``, a one-value query, replaces the pool's pre-ping (``_ping_on_checkout``)."""
    if url.startswith("sqlite"):
        engine = _sqlite_engine(url, **kwargs)
    else:
        if url.startswith("postgresql://") or url.startswith("postgres://"):
            url = "postgresql+psycopg://" + url.split("://", 1)[1]
        engine = create_engine(url, pool_pre_ping=ping is None, **kwargs)
    if ping is not None:
        _ping_on_checkout(engine, ping)
    return engine


def _ping_on_checkout(engine: Engine, query: str) -> None:
    """Check every connection the pool hands out with ``query`` instead of the pre-ping's
    ``SELECT 1``, and keep its one value in the connection's ``info`` (``PING_VALUE``): the
    round trip a checkout pays anyway then also brings a value each request needs (the web
    app's credential epoch). A dead connection is replaced as the pre-ping replaces it
    (``DisconnectionError``: the pool retries with a fresh one); any other error (a store not
    migrated that far) leaves no value, and the caller reads it itself."""

    @event.listens_for(engine, "checkout")
    def _ping(dbapi_connection: Any, record: Any, _proxy: Any) -> None:
        record.info.pop(PING_VALUE, None)
        autocommit = getattr(dbapi_connection, "autocommit", None)  # psycopg: no transaction for a ping
        try:
            if autocommit is False:
                dbapi_connection.autocommit = True
            cursor = dbapi_connection.cursor()
            try:
                cursor.execute(query)
                row = cursor.fetchone()
            finally:
                cursor.close()
            if autocommit is False:
                dbapi_connection.autocommit = False
        except engine.dialect.loaded_dbapi.Error as error:
            if engine.dialect.is_disconnect(error, dbapi_connection, None):
                raise DisconnectionError(str(error)) from error
            if autocommit is False:
                dbapi_connection.autocommit = False
            return
        record.info[PING_VALUE] = row[0] if row else None


def _sqlite_engine(url: str, **kwargs: Any) -> Engine:
    path = url.split("///", 1)[1] if "///" in url else ""
    if path and path != ":memory:":
        Path(path).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}, **kwargs)

    @event.listens_for(engine, "connect")
    def _configure(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None  # let the "begin" hook below emit BEGIN
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _begin(connection: Any) -> None:
        # writes take the lock up front; reads stay deferred so they never wait for writers
        mode = connection.get_execution_options().get(_SQLITE_BEGIN, "DEFERRED")
        connection.exec_driver_sql(f"BEGIN {mode}")

    return engine


def _repeatable_read_only(_session: Session, _transaction: Any, connection: Connection) -> None:
    """The first statement of a snapshot's transaction on PostgreSQL (psycopg sends its BEGIN
    with it), so it sets the whole transaction."""
    connection.exec_driver_sql("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")


class _Scope:
    """The connection of one ``Database.scope()``, checked out at its first use."""

    connection: Connection | None = None


class Database:
    """An engine plus a session factory. ``transaction()`` is the only way operations write."""

    def __init__(self, url: str, *, ping: str | None = None, **engine_kwargs: Any) -> None:
        """``ping``: a one-value query every connection is checked out with (``make_engine``),
        its value read by ``ping_value``."""
        self.url = url
        self.engine = make_engine(url, ping=ping, **engine_kwargs)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)
        # what a transaction() and a read-only session() set on their connection. PostgreSQL
        # reads run in autocommit: under READ COMMITTED (the store's level, PostgreSQL's
        # default) every statement sees what was committed before it, inside a transaction or
        # not, so a BEGIN and a ROLLBACK around reads cost two round trips and change nothing.
        # SQLite keeps a transaction per read: there it is one snapshot for the whole session.
        if self.dialect == "sqlite":
            self._write_options, self._read_options = {_SQLITE_BEGIN: "IMMEDIATE"}, {_SQLITE_BEGIN: "DEFERRED"}
        elif self.dialect == "postgresql":
            self._write_options, self._read_options = {"isolation_level": "READ COMMITTED"}, {"isolation_level": "AUTOCOMMIT"}
        else:
            self._write_options = self._read_options = {}
        self._writer, self._reader = (self.engine.execution_options(**options)
                                      for options in (self._write_options, self._read_options))
        # a snapshot is a transaction (SQLite: deferred, as reads), on PostgreSQL made repeatable
        # read and read-only as it begins
        self._snapshots = sessionmaker(self.engine.execution_options(
            **(self._read_options if self.dialect == "sqlite" else self._write_options)), expire_on_commit=False)
        if self.dialect == "postgresql":
            event.listen(self._snapshots, "after_begin", _repeatable_read_only)
        # per thread (and per asyncio task): the scope this thread's request runs in, if any
        self._scope: ContextVar[_Scope | None] = ContextVar(f"foldloop_scope_{id(self)}", default=None)

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    @contextmanager
    def transaction(self) -> Iterator[Session]:
        """A session whose work commits on success and rolls back on any exception."""
        with self._session(write=True) as session, session.begin():
            yield session

    def session(self) -> Session:
        """A plain session for read-only use by callers that manage it themselves. On
        PostgreSQL its statements run in autocommit, each seeing what was committed before it:
        a reader that needs one consistent view, or streams rows, takes ``snapshot()``."""
        return self._session(write=False)

    @contextmanager
    def snapshot(self) -> Iterator[Session]:
        """A read-only session in one transaction: every statement in it sees the store as it
        was at its first, and it may stream rows with a server-side cursor (``yield_per``),
        which PostgreSQL refuses outside a transaction block. PostgreSQL runs it REPEATABLE READ,
        READ ONLY (a write in it fails); SQLite in its deferred read transaction, whose snapshot
        is taken at the first read. Rolled back at the end: it has nothing to commit.

        Always on a connection of its own, never a ``scope()``'s: a snapshot that streams a
        response body outlives the request's scope, which closes its connection at the end."""
        with self._snapshots() as session:  # closing it rolls back its one transaction
            yield session

    @contextmanager
    def scope(self) -> Iterator[None]:
        """Run every ``session()`` and ``transaction()`` of this thread inside on one
        connection (one pool checkout), each still in a transaction of its own, so nothing
        changes for the code inside but the round trips. The web app opens one per request."""
        token = self._scope.set(_Scope())
        try:
            yield
        finally:
            scope = self._scope.get()
            self._scope.reset(token)
            if scope is not None and scope.connection is not None:
                scope.connection.close()  # back to the pool, reset; rolls back anything left open

    def ping_value(self) -> Any:
        """What the ping read as this thread's request scope took its connection (taking it
        now if the scope has none yet), so the request pays no round trip for it; None outside
        a scope, without a ping, or when the ping read nothing."""
        scope = self._scope.get()
        if scope is None:
            return None
        if scope.connection is None:
            scope.connection = self.engine.connect()
        return scope.connection.info.get(PING_VALUE)

    def _session(self, *, write: bool) -> Session:
        """A session on the scope's connection, set for writing or reading, when this thread
        is in a scope and that connection is free; else on a connection of its own from the
        pool, as outside a scope. A session opened while another of the scope is still open
        around it gets its own, so their transactions stay apart."""
        scope = self._scope.get()
        if scope is not None and scope.connection is None:
            scope.connection = self.engine.connect()
        if scope is None or scope.connection.in_transaction():
            return self._sessions(bind=self._writer if write else self._reader)
        # a Connection keeps its options until they are set again: set them for every session
        scope.connection.execution_options(**(self._write_options if write else self._read_options))
        return self._sessions(bind=scope.connection)

    def dispose(self) -> None:
        self.engine.dispose()


def open_database(url: str | None = None) -> Database:
    """The process's database, from ``FOLDLOOP_DATABASE_URL`` unless ``url`` is given."""
    from store.config import load_settings

    return Database(url or load_settings().resolved_database_url())
