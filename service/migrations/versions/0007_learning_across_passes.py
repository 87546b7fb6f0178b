"""Learning across passes (docs/design.md §10): a session's log and derived dataset, a
model's lineage and feedforward u(y)

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("log_sha256", sa.String(64), nullable=True))
        batch.add_column(sa.Column("derived_dataset_id", sa.String(40), nullable=True))
    with op.batch_alter_table("models") as batch:
        batch.add_column(sa.Column("lineage", sa.JSON(), nullable=True))
        batch.add_column(sa.Column("feedforward_sha256", sa.String(64), nullable=True))
        batch.add_column(sa.Column("feedforward_version", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("models") as batch:
        batch.drop_column("feedforward_version")
        batch.drop_column("feedforward_sha256")
        batch.drop_column("lineage")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("derived_dataset_id")
        batch.drop_column("log_sha256")
