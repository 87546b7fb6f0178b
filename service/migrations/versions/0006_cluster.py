"""Many instances on one database: job attempts and owners, fanned-out report scans, the
instance registry, each session's owner instance, and (PostgreSQL) the task engine's schema

- ``models`` / ``reports``: ``attempts`` (claims so far), ``owner`` (``<instance>/<run>`` of
  the process running it), ``attempt_log`` (one record per attempt: owner, start, end and
  why it ended); ``reports.scans_total`` / ``scans_done`` for the fan-out.
- ``report_scans``: one row per scan of a fanned-out report (a job of its own).
- ``instances``: every API instance and worker, its advertised URL and heartbeat.
- ``sessions.instance_id``: the instance a session lives on.
- on PostgreSQL, procrastinate's own tables and functions (its ``schema.sql``).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

_TS = sa.DateTime(timezone=True)


def _job_columns() -> list:
    return [
        sa.Column("attempts", sa.Integer, nullable=False, server_default="0"),
        sa.Column("owner", sa.String(200), nullable=True),
        sa.Column("attempt_log", sa.JSON, nullable=True),
    ]


def upgrade() -> None:
    for table in ("models", "reports"):
        with op.batch_alter_table(table) as batch:
            for column in _job_columns():
                batch.add_column(column)
    with op.batch_alter_table("reports") as batch:
        batch.add_column(sa.Column("scans_total", sa.Integer, nullable=False, server_default="0"))
        batch.add_column(sa.Column("scans_done", sa.Integer, nullable=False, server_default="0"))
    op.create_table(
        "report_scans",
        sa.Column("id", sa.String(60), primary_key=True),
        sa.Column("report_id", sa.String(40), nullable=False, index=True),
        sa.Column("idx", sa.Integer, nullable=False),
        sa.Column("status", sa.String(16), nullable=False, index=True),
        sa.Column("stage", sa.String(64), nullable=False, server_default=""),
        sa.Column("progress", sa.Float, nullable=False, server_default="0"),
        sa.Column("error", sa.Text, nullable=True),
        sa.Column("result_sha256", sa.String(64), nullable=True),
        sa.Column("created", _TS, nullable=True),
        sa.Column("started", _TS, nullable=True),
        sa.Column("finished", _TS, nullable=True),
        sa.Column("heartbeat", _TS, nullable=True),
        sa.Column("worker_pid", sa.Integer, nullable=True),
        *_job_columns(),
    )
    op.create_table(
        "instances",
        sa.Column("id", sa.String(200), primary_key=True),
        sa.Column("instance_id", sa.String(120), nullable=False, index=True),
        sa.Column("role", sa.String(16), nullable=False),
        sa.Column("url", sa.String(300), nullable=True),
        sa.Column("started", _TS, nullable=True),
        sa.Column("heartbeat", _TS, nullable=True),
    )
    with op.batch_alter_table("sessions") as batch:
        batch.add_column(sa.Column("instance_id", sa.String(120), nullable=True))
    if op.get_bind().dialect.name == "postgresql":
        from procrastinate.schema import SchemaManager

        # the driver's own execute: the script is plain SQL (casts, quoted %), no binds
        cursor = op.get_bind().connection.dbapi_connection.cursor()
        cursor.execute(SchemaManager.get_schema())
        cursor.close()


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for name in ("procrastinate_events", "procrastinate_periodic_defers", "procrastinate_jobs"):
            op.execute(f"DROP TABLE IF EXISTS {name} CASCADE")
        op.execute("DROP TABLE IF EXISTS procrastinate_workers CASCADE")
    with op.batch_alter_table("sessions") as batch:
        batch.drop_column("instance_id")
    op.drop_table("instances")
    op.drop_table("report_scans")
    with op.batch_alter_table("reports") as batch:
        batch.drop_column("scans_done")
        batch.drop_column("scans_total")
    for table in ("models", "reports"):
        with op.batch_alter_table(table) as batch:
            for column in ("attempt_log", "owner", "attempts"):
                batch.drop_column(column)
