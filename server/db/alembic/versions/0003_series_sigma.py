"""series: velocity and acceleration sigmas and the reason an estimate is missing

Revision ID: 0003
Revises: 0001
Create Date: 2026-12-22 08:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table('series') as batch:
        batch.add_column(sa.Column('velocity_sigma_m_per_day', sa.Float(), nullable=True))
        batch.add_column(sa.Column('acceleration_sigma_m_per_day2', sa.Float(), nullable=True))
        batch.add_column(sa.Column('kinematics_note', sa.String(length=200), nullable=True))


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table('series') as batch:
        batch.drop_column('kinematics_note')
        batch.drop_column('acceleration_sigma_m_per_day2')
        batch.drop_column('velocity_sigma_m_per_day')
