"""A fanned-out report renders its scans' plots in tasks of their own: the common colour
scales of its maps (``reports.plot_plan``) and which phase a ``report_scans`` row is of
(``analyse``: one scan's analysis; ``plot``: one chunk of scans' maps).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("reports") as batch:
        batch.add_column(sa.Column("plot_plan", sa.JSON(), nullable=True))
    with op.batch_alter_table("report_scans") as batch:
        batch.add_column(
            sa.Column("phase", sa.String(16), nullable=False, server_default="analyse")
        )


def downgrade() -> None:
    with op.batch_alter_table("report_scans") as batch:
        batch.drop_column("phase")
    with op.batch_alter_table("reports") as batch:
        batch.drop_column("plot_plan")
