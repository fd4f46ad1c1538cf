"""login_throttles: the login rate limit counts wrong passwords per (account, address) with a
growing wait, instead of one row per wrong password counted per account and per address (which
let anyone lock an account out from everywhere, and one person's typos lock out a lab's NAT)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-17 09:00:00
"""
from alembic import op
import sqlalchemy as sa

import store.models


revision = '0009'
down_revision = '0008'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'login_throttles',
        sa.Column('username', sa.String(length=64), nullable=False),
        sa.Column('address', sa.String(length=64), nullable=False),
        sa.Column('failures', sa.Integer(), nullable=False),
        sa.Column('last_failure_at', store.models.UTCDateTime(), nullable=False),
        sa.Column('next_try_at', store.models.UTCDateTime(), nullable=False),
        sa.PrimaryKeyConstraint('username', 'address'),
    )
    op.create_index('ix_login_throttles_last_failure_at', 'login_throttles', ['last_failure_at'], unique=False)
    # the old log counted toward limits that no longer exist; its rows mean nothing to the new one
    op.drop_table('login_failures')


def downgrade() -> None:
    op.create_table(
        'login_failures',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('at', store.models.UTCDateTime(), nullable=False),
        sa.Column('username', sa.String(length=64), nullable=False),
        sa.Column('address', sa.String(length=64), nullable=False),
        sa.PrimaryKeyConstraint('id'),
    )
    with op.batch_alter_table('login_failures', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_login_failures_at'), ['at'], unique=False)
        batch_op.create_index(batch_op.f('ix_login_failures_username'), ['username'], unique=False)
        batch_op.create_index(batch_op.f('ix_login_failures_address'), ['address'], unique=False)
    op.drop_index('ix_login_throttles_last_failure_at', table_name='login_throttles')
    op.drop_table('login_throttles')
