"""``Database.scope()``: the sessions of one web request share one pooled connection, and
nothing else about them changes, on SQLite and PostgreSQL."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from factories import make_accounts
from sqlalchemy import event, func, select, update

from store.db import Database
from store.models import User


@contextmanager
def recorded(db: Database) -> Iterator[list[str]]:
    """The pool checkouts ("checkout") and the SQL statements the engine sends, in order."""
    seen: list[str] = []

    def checkout(*_args: Any) -> None:
        seen.append("checkout")

    def statement(_conn: Any, _cursor: Any, sql: str, *_args: Any) -> None:
        seen.append(sql.split()[0].upper())

    event.listen(db.engine, "checkout", checkout)
    event.listen(db.engine, "before_cursor_execute", statement)
    try:
        yield seen
    finally:
        event.remove(db.engine, "checkout", checkout)
        event.remove(db.engine, "before_cursor_execute", statement)


def _users(db: Database) -> int:
    with db.session() as session:
        return session.scalar(select(func.count(User.id)))


def _version(db: Database) -> int:
    with db.session() as session:
        return session.scalar(select(func.max(User.session_version)))


def test_a_scope_checks_out_one_connection_for_all_its_sessions(any_db):
    make_accounts(any_db, annotators=1)
    with recorded(any_db) as seen, any_db.scope():
        for _ in range(3):
            _users(any_db)
        with any_db.transaction() as session:
            session.execute(update(User).values(session_version=User.session_version + 1))
        _users(any_db)
    assert seen.count("checkout") == 1
    with recorded(any_db) as seen:  # outside a scope: one checkout per session, as before
        _users(any_db)
        _users(any_db)
    assert seen.count("checkout") == 2


def test_a_transaction_in_a_scope_commits_at_its_end_and_a_failed_one_leaves_nothing(any_db):
    make_accounts(any_db, annotators=1)
    seen_outside: list[int] = []
    with any_db.scope():
        with any_db.transaction() as session:
            session.execute(update(User).values(session_version=7))
        # another connection (another thread, no scope) sees it before the scope ends
        thread = threading.Thread(target=lambda: seen_outside.append(_version(any_db)))
        thread.start()
        thread.join()
        try:
            with any_db.transaction() as session:
                session.execute(update(User).values(session_version=8))
                raise RuntimeError("the request fails after its write")
        except RuntimeError:
            pass
        in_scope = _version(any_db)
    assert seen_outside == [7]
    assert in_scope == 7


def test_a_session_opened_inside_an_open_one_gets_its_own_connection_and_transaction(any_db):
    make_accounts(any_db, annotators=1)
    with recorded(any_db) as seen, any_db.scope():
        with any_db.session() as outer:
            outer.scalar(select(func.count(User.id)))  # the scope's connection is in this read now
            with any_db.transaction() as inner:
                inner.execute(update(User).values(session_version=5))
            # the inner write committed on its own, whatever the outer read does next
            outer.rollback()
    assert seen.count("checkout") == 2
    assert _version(any_db) == 5


def test_sqlite_reads_after_a_write_in_a_scope_begin_deferred(db):
    make_accounts(db, annotators=1)
    begins: list[str] = []
    event.listen(db.engine, "before_cursor_execute",
                 lambda _c, _cur, sql, *_a: begins.append(sql) if sql.startswith("BEGIN") else None)
    with db.scope():
        with db.transaction() as session:
            session.execute(update(User).values(session_version=2))
        _users(db)
        with db.transaction() as session:
            session.execute(update(User).values(session_version=3))
    assert begins == ["BEGIN IMMEDIATE", "BEGIN DEFERRED", "BEGIN IMMEDIATE"]


def test_postgresql_reads_open_no_transaction_and_writes_do(request, tmp_path):
    """A read-only session on PostgreSQL runs in autocommit (no BEGIN, no ROLLBACK: two round
    trips saved per read), in a scope or not; a transaction is a transaction, at READ COMMITTED.
    (SQLite keeps its one-snapshot read transaction: the test above.)"""
    from conftest import make_database  # tests/conftest.py

    pg = make_database("postgresql", tmp_path, request)
    make_accounts(pg, annotators=1)

    def server_side(session) -> tuple[str, str]:
        session.scalar(select(func.count(User.id)))
        raw = session.connection().connection.dbapi_connection
        return raw.info.transaction_status.name, session.scalar(select(func.current_setting("transaction_isolation")))

    for scoped in (False, True):
        with pg.scope() if scoped else contextlib.nullcontext():
            with pg.session() as session:
                assert server_side(session) == ("IDLE", "read committed")
            with pg.transaction() as session:
                assert server_side(session) == ("INTRANS", "read committed")
            with pg.session() as session:
                assert server_side(session)[0] == "IDLE"
    pg.dispose()
