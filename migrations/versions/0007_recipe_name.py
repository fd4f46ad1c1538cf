"""recipe name: episodes written before the initial-state recipe was renamed say
``corner_pick_place``, which the simulator now refuses; pending ones would fail when claimed

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 12:35:00
"""
from alembic import op
import sqlalchemy as sa


revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None

_episodes = sa.table('episodes', sa.column('id', sa.Integer()), sa.column('init_recipe', sa.JSON()))


def _rename(old: str, new: str) -> None:
    """Rewrite the recipe's kind in Python: JSON operators differ between SQLite and PostgreSQL."""
    connection = op.get_bind()
    for episode_id, recipe in connection.execute(sa.select(_episodes.c.id, _episodes.c.init_recipe)).all():
        if isinstance(recipe, dict) and recipe.get('kind') == old:
            connection.execute(sa.update(_episodes).where(_episodes.c.id == episode_id)
                               .values(init_recipe={**recipe, 'kind': new}))


def upgrade() -> None:
    _rename('corner_pick_place', 'corner_pick_and_place')


def downgrade() -> None:
    _rename('corner_pick_and_place', 'corner_pick_place')
