"""telemetry keeps the station's last spool write failure (disk full on the box)

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-22 09:20:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0006'
down_revision = '0005'
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Apply this revision."""
    with op.batch_alter_table('telemetry') as batch:
        batch.add_column(sa.Column('spool_write_error', sa.Text(), nullable=True))
        batch.add_column(sa.Column('spool_free_bytes', sa.BigInteger(), nullable=True))


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table('telemetry') as batch:
        batch.drop_column('spool_free_bytes')
        batch.drop_column('spool_write_error')
