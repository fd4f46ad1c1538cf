"""round policy: a round is run by UFONet from a checkpoint or by the simulator's scripted expert

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16 09:45:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None

POLICY = sa.Enum('checkpoint', 'expert', name='roundpolicy', native_enum=False, create_constraint=True, length=32)


def upgrade() -> None:
    # rounds started before this revision were all run from checkpoints
    with op.batch_alter_table('collection_rounds', schema=None) as batch_op:
        batch_op.add_column(sa.Column('policy', POLICY, nullable=False, server_default='checkpoint'))
    with op.batch_alter_table('collection_rounds', schema=None) as batch_op:
        batch_op.alter_column('policy', server_default=None)


def downgrade() -> None:
    with op.batch_alter_table('collection_rounds', schema=None) as batch_op:
        batch_op.drop_column('policy')
