"""credential_epoch: one number raised by every change that takes an API token or an account
away, so a web process may keep the tokens it checked and look one up again only after such a
change (issue 32: the token look-up was a query on every request)

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-22 04:00:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0011'
down_revision = '0010'
branch_labels = None
depends_on = None


def upgrade() -> None:
    table = op.create_table(
        'credential_epoch',
        sa.Column('id', sa.Integer(), nullable=False),
        sa.Column('value', sa.BigInteger(), nullable=False),
        sa.PrimaryKeyConstraint('id'),
    )
    op.bulk_insert(table, [{'id': 1, 'value': 0}])


def downgrade() -> None:
    op.drop_table('credential_epoch')
