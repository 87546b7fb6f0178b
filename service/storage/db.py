"""Database engine, sessions and migrations (SQLite with WAL by default, or PostgreSQL).

The schema is owned by the Alembic migrations in ``service/migrations``; :func:`migrate`
runs them programmatically against the configured URL at start-up. A fresh SQLite database
skips them: the models (which a test holds to the migrations' schema) create it, stamped at
:data:`HEAD_REVISION`, without importing Alembic.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Column, MetaData, PrimaryKeyConstraint, String, Table, create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

__all__ = [
    "make_engine",
    "make_sessionmaker",
    "migrate",
    "at_head",
    "create_fresh_sqlite",
    "MIGRATIONS_DIR",
    "HEAD_REVISION",
]

MIGRATIONS_DIR = Path(__file__).resolve().parent.parent / "migrations"
#: the newest migration's revision (a test holds it to Alembic's head): a database stamped
#: with it needs no Alembic at all, which a restart then does not import (~0.1 s)
HEAD_REVISION = "0010"


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite connections get WAL, foreign keys and a busy timeout.

    Parameters
    ----------
    url : str
        SQLAlchemy URL (``sqlite:///path`` or ``postgresql+psycopg://...``).
    """
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 10})
        event.listen(engine, "connect", _sqlite_pragmas)
    else:
        engine = create_engine(url, pool_pre_ping=True, pool_size=5, max_overflow=5)
    return engine


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Session factory; objects stay usable after commit (``expire_on_commit=False``)."""
    return sessionmaker(engine, expire_on_commit=False)


def at_head(engine: Engine) -> bool:
    """Whether the database is stamped with :data:`HEAD_REVISION` (False when it has no
    ``alembic_version`` table yet)."""
    from sqlalchemy import text
    from sqlalchemy.exc import DBAPIError

    try:
        with engine.connect() as connection:
            versions = connection.execute(text("SELECT version_num FROM alembic_version")).all()
    except DBAPIError:  # no such table: a fresh database
        return False
    return [v for (v,) in versions] == [HEAD_REVISION]


def _alembic_version_table() -> Table:
    """The ``alembic_version`` table exactly as Alembic makes it (same name, type, key)."""
    return Table(
        "alembic_version",
        MetaData(),
        Column("version_num", String(32), nullable=False),
        PrimaryKeyConstraint("version_num", name="alembic_version_pkc"),
    )


def create_fresh_sqlite(engine: Engine) -> bool:
    """Create the schema of a fresh (table-less) SQLite database from the models and stamp
    it :data:`HEAD_REVISION`, in one transaction, without Alembic.

    Parameters
    ----------
    engine : Engine
        A SQLite engine from :func:`make_engine`.

    Returns
    -------
    bool
        True when the schema was created; False when the database has tables already (it
        is left untouched for the migrations).
    """
    from sqlalchemy import inspect

    from service.storage.models import Base

    with engine.connect() as connection:
        # pysqlite runs DDL outside a transaction unless one is open: BEGIN IMMEDIATE makes
        # the whole schema one commit (a crash leaves a fresh file) and takes the write
        # lock, so a second process starting on the same file waits and then sees tables
        connection.exec_driver_sql("BEGIN IMMEDIATE")
        if inspect(connection).get_table_names():
            connection.rollback()
            return False
        Base.metadata.create_all(connection, checkfirst=False)
        version = _alembic_version_table()
        version.create(connection)
        connection.execute(version.insert().values(version_num=HEAD_REVISION))
        connection.commit()
    return True


def migrate(engine: Engine) -> None:
    """Upgrade the database to the newest migration (idempotent; without importing Alembic
    when it is at :data:`HEAD_REVISION` already, or when it is a fresh SQLite database,
    which :func:`create_fresh_sqlite` makes from the models in ~0.01 s of CPU instead of the
    migrations' ~0.17 s)."""
    if at_head(engine):
        return
    # (at head after all: another process made it while this one waited for the lock)
    if engine.dialect.name == "sqlite" and (create_fresh_sqlite(engine) or at_head(engine)):
        return
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    with engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            # instances and workers starting together: one migrates, the others wait for
            # it and then find nothing to do (the lock ends with the transaction)
            from sqlalchemy import text

            connection.execute(text("SELECT pg_advisory_xact_lock(7260514301)"))
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, "head")
