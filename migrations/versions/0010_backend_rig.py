"""backend rig: the backend of a lab's own robot is called ``rig`` (``foldloop worker --backend rig
--rig MODULE:FACTORY``), not ``real``; rounds and heartbeats that said ``real`` now say ``rig``

The backend is a string column with a CHECK constraint (``store.models._enum``), so the constraint
is widened to hold both names, the rows are rewritten, and it is narrowed to the new names.
SQLite changes a CHECK constraint only by copying the table (Alembic's batch mode), and dropping the
old ``collection_rounds`` with foreign keys on would cascade to every episode and sample: foreign
keys are off while the tables are copied (a pragma that only holds outside a transaction), and
checked before they are back on.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-22 04:00:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0010'
down_revision = '0009'
branch_labels = None
depends_on = None

_TABLES = ('collection_rounds', 'worker_heartbeats')


def _backend(*values: str) -> sa.Enum:
    return sa.Enum(*values, name='backend', native_enum=False, create_constraint=True, length=32)


def _rename(old: str, new: str) -> None:
    before, both, after = (_backend('sim', 'replay', old), _backend('sim', 'replay', old, new),
                           _backend('sim', 'replay', new))
    for table in _TABLES:
        with op.batch_alter_table(table) as batch:
            batch.alter_column('backend', existing_type=before, type_=both)
        op.execute(sa.text(f"UPDATE {table} SET backend = :new WHERE backend = :old").bindparams(old=old, new=new))
        with op.batch_alter_table(table) as batch:
            batch.alter_column('backend', existing_type=both, type_=after)


def _sqlite_pragma(statement: str) -> None:
    """Run a pragma outside any transaction: ``foreign_keys`` is silently ignored inside one, and
    store.db's SQLite engine sends BEGIN even as Alembic's autocommit block starts, so that empty
    transaction is ended on the driver's connection first."""
    with op.get_context().autocommit_block():
        driver = op.get_bind().connection.driver_connection
        if driver.in_transaction:
            driver.execute('COMMIT')
        driver.execute(statement)


def _without_sqlite_foreign_keys(rename) -> None:
    if op.get_bind().dialect.name != 'sqlite':
        rename()
        return
    _sqlite_pragma('PRAGMA foreign_keys=OFF')
    try:
        rename()
        broken = op.get_bind().exec_driver_sql('PRAGMA foreign_key_check').all()
        if broken:
            raise RuntimeError(f'copying the backend tables broke foreign keys: {broken[:5]}')
    finally:
        _sqlite_pragma('PRAGMA foreign_keys=ON')


def upgrade() -> None:
    _without_sqlite_foreign_keys(lambda: _rename('real', 'rig'))


def downgrade() -> None:
    _without_sqlite_foreign_keys(lambda: _rename('rig', 'real'))
