"""The plant-floor events' outbox (service/events.py, docs/deploy.md): an event is written
in its cause's transaction and deleted once the MQTT broker acknowledged it.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-22
"""

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "event_outbox",
        # SQLite's INTEGER PRIMARY KEY AUTOINCREMENT; a BIGINT identity elsewhere
        sa.Column(
            "id",
            sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
            primary_key=True,
            autoincrement=True,
        ),
        sa.Column("cell", sa.String(100), nullable=False),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("retained", sa.Boolean(), nullable=False),
        sa.Column("payload", sa.Text(), nullable=False),
        sa.Column("created", sa.DateTime(timezone=True), nullable=False),
        # AUTOINCREMENT: ids never reused once the drained rows are deleted (event_id)
        sqlite_autoincrement=True,
    )


def downgrade() -> None:
    op.drop_table("event_outbox")
