"""reprocessing batches; jobs carry a priority (live before archive) and their batch

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-22 10:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0008'
down_revision = '0007'
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Apply this revision."""
    op.create_table(
        'batches',
        sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
        sa.Column('from_utc', sa.DateTime(timezone=True), nullable=False),
        sa.Column('to_utc', sa.DateTime(timezone=True), nullable=False),
        sa.Column('stages', sa.JSON(), nullable=False),
        sa.Column('priority', sa.String(length=16), nullable=False),
        sa.Column('total', sa.Integer(), nullable=False),
        sa.Column('state', sa.String(length=16), nullable=False),
        sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
        sa.Column('summary', sa.Text(), nullable=True),
        sa.PrimaryKeyConstraint('id', name=op.f('pk_batches')),
    )
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('priority', sa.Integer(), nullable=False, server_default='0'))
        batch.add_column(sa.Column('batch_id', sa.Integer(), nullable=True))
        batch.create_foreign_key(op.f('fk_jobs_batch_id_batches'), 'batches', ['batch_id'], ['id'])
        batch.create_index(op.f('ix_jobs_batch_id'), ['batch_id'])


def downgrade() -> None:
    """Revert this revision."""
    with op.batch_alter_table('jobs') as batch:
        batch.drop_index(op.f('ix_jobs_batch_id'))
        batch.drop_constraint(op.f('fk_jobs_batch_id_batches'), type_='foreignkey')
        batch.drop_column('batch_id')
        batch.drop_column('priority')
    op.drop_table('batches')
