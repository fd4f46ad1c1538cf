"""episodes.sim_spacing: the cloth grid step (m) a simulator worker ran the episode with
(``--sim-spacing``), so the simulated annotator rebuilds the same mesh; NULL: the garment's own

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 13:20:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('episodes') as batch:
        batch.add_column(sa.Column('sim_spacing', sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('episodes') as batch:
        batch.drop_column('sim_spacing')
