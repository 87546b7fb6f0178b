"""A feedforward u(y) per model and cell (docs/design.md §10, issue 30): two cells on one
model keep two histories. A model's feedforward so far becomes its cell "default"'s.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-22
"""

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "feedforwards",
        sa.Column("id", sa.String(200), primary_key=True),
        sa.Column("model_id", sa.String(40), nullable=False),
        sa.Column("cell", sa.String(120), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("updated", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_feedforwards_model_id", "feedforwards", ["model_id"])
    op.execute(
        "INSERT INTO feedforwards (id, model_id, cell, sha256, version, updated) "
        "SELECT id || '/default', id, 'default', feedforward_sha256, "
        "COALESCE(feedforward_version, 0), CURRENT_TIMESTAMP FROM models "
        "WHERE feedforward_sha256 IS NOT NULL"
    )


def downgrade() -> None:
    op.drop_index("ix_feedforwards_model_id", table_name="feedforwards")
    op.drop_table("feedforwards")
