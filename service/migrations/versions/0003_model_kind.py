"""models.kind: 'compensation' (deflection model, DMP-L/AL) or 'skill' (human-skill DMP, docs/design.md §4.6)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("models") as batch:
        batch.add_column(
            sa.Column("kind", sa.String(16), nullable=False, server_default="compensation")
        )


def downgrade() -> None:
    with op.batch_alter_table("models") as batch:
        batch.drop_column("kind")
