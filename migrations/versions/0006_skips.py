"""skips: a sample an annotator gave back unanswered, with the reason, so it goes to the back
of their queue and operators see why samples are skipped

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 10:50:00
"""
from alembic import op
import sqlalchemy as sa

import store.models


revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        'skips',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('sample_id', sa.Integer(), nullable=False),
        sa.Column('user_id', sa.Integer(), nullable=False),
        sa.Column('lease_id', sa.Integer(), nullable=True),
        sa.Column('reason', sa.Enum('cant_judge', 'bad_cloud', 'robot_error', name='skipreason', native_enum=False,
                                    create_constraint=True, length=32), nullable=False),
        sa.Column('created_at', store.models.UTCDateTime(), nullable=False),
        sa.ForeignKeyConstraint(['lease_id'], ['leases.id']),
        sa.ForeignKeyConstraint(['sample_id'], ['samples.id'], ondelete='CASCADE'),
        sa.ForeignKeyConstraint(['user_id'], ['users.id']),
        sa.PrimaryKeyConstraint('id'),
    )
    op.create_index('ix_skips_sample_user', 'skips', ['sample_id', 'user_id', 'created_at'], unique=False)


def downgrade() -> None:
    op.drop_index('ix_skips_sample_user', table_name='skips')
    op.drop_table('skips')
