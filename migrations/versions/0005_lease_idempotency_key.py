"""lease idempotency key: a retried lease request (its reply was lost) gets the lease it was
granted instead of a second one

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 09:58:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('leases', schema=None) as batch_op:
        batch_op.add_column(sa.Column('idempotency_key', sa.String(length=128), nullable=True))
        batch_op.create_index('uq_leases_user_key', ['user_id', 'idempotency_key'], unique=True)


def downgrade() -> None:
    with op.batch_alter_table('leases', schema=None) as batch_op:
        batch_op.drop_index('uq_leases_user_key')
        batch_op.drop_column('idempotency_key')
