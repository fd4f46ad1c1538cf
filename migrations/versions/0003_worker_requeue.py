"""worker requeue: an episode whose worker went silent is 'abandoned' (a fresh copy runs instead);
heartbeats say which step is in flight and carry a message for the operator

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 10:05:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None

_BEFORE = ('pending', 'running', 'succeeded', 'failed', 'aborted')


def _status(*values: str) -> sa.Enum:
    return sa.Enum(*values, name='episodestatus', native_enum=False, create_constraint=True, length=32)


def upgrade() -> None:
    # the CHECK constraint of the status column is replaced by one that allows 'abandoned'
    with op.batch_alter_table('episodes', schema=None) as batch_op:
        batch_op.alter_column('status', existing_type=_status(*_BEFORE), type_=_status(*_BEFORE, 'abandoned'),
                              existing_nullable=False)
    with op.batch_alter_table('worker_heartbeats', schema=None) as batch_op:
        batch_op.add_column(sa.Column('step', sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column('message', sa.String(length=256), nullable=False, server_default=''))
    with op.batch_alter_table('worker_heartbeats', schema=None) as batch_op:
        batch_op.alter_column('message', server_default=None)


def downgrade() -> None:
    with op.batch_alter_table('worker_heartbeats', schema=None) as batch_op:
        batch_op.drop_column('message')
        batch_op.drop_column('step')
    op.execute("UPDATE episodes SET status = 'failed' WHERE status = 'abandoned'")
    with op.batch_alter_table('episodes', schema=None) as batch_op:
        batch_op.alter_column('status', existing_type=_status(*_BEFORE, 'abandoned'), type_=_status(*_BEFORE),
                              existing_nullable=False)
