"""``Database.scope()``: the sessions of one web request share one pooled connection, and
nothing else about them changes, on SQLite and PostgreSQL."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest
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


# --- snapshot(): one transaction for a reader that streams (issue 29) -------------------------


def _add_user(db: Database, name: str) -> None:
    from store.accounts import create_user

    create_user(db, name, "a-password-of-sorts", "annotator")


def test_a_snapshot_streams_with_a_server_side_cursor_and_sees_one_state(any_db):
    """``yield_per`` (a server-side cursor on PostgreSQL, which refused it in the autocommit of
    ``session()``: DECLARE CURSOR can only be used in transaction blocks) works in a snapshot,
    and rows committed while it streams are not in it, streamed or counted."""
    make_accounts(any_db, annotators=3)
    before = _users(any_db)
    streamed: list[str] = []
    with any_db.snapshot() as session:
        rows = session.scalars(select(User.username).order_by(User.id).execution_options(yield_per=1))
        streamed.append(next(rows))
        writer = threading.Thread(target=_add_user, args=(any_db, "late"))  # another connection commits now
        writer.start()
        writer.join()
        streamed.extend(rows)
        counted = session.scalar(select(func.count(User.id)))
    assert len(streamed) == before == counted and "late" not in streamed
    assert _users(any_db) == before + 1  # committed, and seen by the next reader


def test_a_snapshot_outlives_the_scope_it_was_opened_in(any_db):
    """A streamed response body starts its snapshot inside the request's scope and reads on
    after the scope has closed its connection: the snapshot has a connection of its own."""
    make_accounts(any_db, annotators=3)

    def names() -> Iterator[str]:
        with any_db.snapshot() as session:
            yield from session.scalars(select(User.username).order_by(User.id).execution_options(yield_per=1))

    with recorded(any_db) as seen, any_db.scope():
        _users(any_db)
        stream = names()
        first = next(stream)
        with any_db.transaction() as session:  # the scope's connection is still the request's to write on
            session.execute(update(User).values(session_version=3))
    assert seen.count("checkout") == 2
    assert [first, *stream] == ["admin", "operator", "annotator0", "annotator1", "annotator2"]
    assert _version(any_db) == 3


def test_a_postgresql_snapshot_is_repeatable_read_and_read_only_and_leaves_the_pool_as_it_was(request, tmp_path):
    from conftest import make_database  # tests/conftest.py
    from sqlalchemy.exc import InternalError

    pg = make_database("postgresql", tmp_path, request)
    make_accounts(pg, annotators=1)
    settings = (func.current_setting("transaction_isolation"), func.current_setting("transaction_read_only"))
    with pg.snapshot() as session:
        assert tuple(session.execute(select(*settings)).one()) == ("repeatable read", "on")
        with pytest.raises(InternalError, match="read-only transaction"):
            session.execute(update(User).values(session_version=9))
    with pg.transaction() as session:  # the pooled connection the snapshot used writes again
        assert tuple(session.execute(select(*settings)).one()) == ("read committed", "off")
        session.execute(update(User).values(session_version=4))
    assert _version(pg) == 4
    pg.dispose()
