"""jobs carry a lease token checked at commit; a workers table holds each worker's heartbeat

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-22 09:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('lease_token', sa.String(length=32), nullable=True))
    op.create_table(
        'workers',
        sa.Column('name', sa.String(length=64), nullable=False),
        sa.Column('host', sa.String(length=64), nullable=False),
        sa.Column('pid', sa.Integer(), nullable=False),
        sa.Column('executor', sa.String(length=16), nullable=False),
        sa.Column('started_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('seen_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('stopped_at', sa.DateTime(timezone=True), nullable=True),
        sa.PrimaryKeyConstraint('name', name=op.f('pk_workers')),
    )


def downgrade() -> None:
    """Revert this revision."""
    op.drop_table('workers')
    with op.batch_alter_table('jobs') as batch:
        batch.drop_column('lease_token')
