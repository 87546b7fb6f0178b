"""Alembic environment: always run with a connection handed in by :func:`service.storage.db.migrate`.

(``alembic upgrade head`` from a shell works too with ``-x url=...``.)
"""

from alembic import context
from sqlalchemy import create_engine

from service.storage.models import Base

target_metadata = Base.metadata


def run() -> None:
    connection = context.config.attributes.get("connection")
    if connection is None:
        url = context.get_x_argument(as_dictionary=True).get("url")
        if not url:
            raise SystemExit("pass -x url=<database url>")
        with create_engine(url).begin() as conn:
            context.configure(connection=conn, target_metadata=target_metadata)
            with context.begin_transaction():
                context.run_migrations()
        return
    context.configure(connection=connection, target_metadata=target_metadata)
    with context.begin_transaction():
        context.run_migrations()


run()
