"""models/reports.heartbeat and worker_pid: a job's last sign of life and its worker

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    for table in ("models", "reports"):
        with op.batch_alter_table(table) as batch:
            batch.add_column(sa.Column("heartbeat", sa.DateTime(timezone=True), nullable=True))
            batch.add_column(sa.Column("worker_pid", sa.Integer, nullable=True))


def downgrade() -> None:
    for table in ("models", "reports"):
        with op.batch_alter_table(table) as batch:
            batch.drop_column("worker_pid")
            batch.drop_column("heartbeat")
