"""Migrations at start-up: the newest revision is the one the fast path trusts, a database
behind it is still upgraded, and one at it is left alone without importing Alembic; a fresh
SQLite database is made from the models, which give the very schema the migrations make."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap

import pytest
from service_support import drop_schema, new_pg_schema, postgres_available
from sqlalchemy import inspect, text

from service.storage import make_engine
from service.storage.db import (
    HEAD_REVISION,
    MIGRATIONS_DIR,
    at_head,
    create_fresh_sqlite,
    migrate,
)
from service.storage.models import Base


def _alembic_config(connection, script_location=MIGRATIONS_DIR):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(script_location))
    cfg.attributes["connection"] = connection
    return cfg


def test_head_revision_is_alembics_head():
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    assert ScriptDirectory.from_config(cfg).get_heads() == [HEAD_REVISION]


def test_a_database_behind_head_is_upgraded(tmp_path):
    from alembic import command

    engine = make_engine(f"sqlite:///{tmp_path / 'old.sqlite3'}")
    with engine.begin() as c:
        command.upgrade(_alembic_config(c), "0009")
    assert not at_head(engine)
    assert "feedforwards" not in inspect(engine).get_table_names()
    migrate(engine)
    assert at_head(engine)
    assert "feedforwards" in inspect(engine).get_table_names()
    with engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == HEAD_REVISION


def _upgrade_by_migrations(engine, revision="head"):
    from alembic import command

    with engine.begin() as c:
        command.upgrade(_alembic_config(c), revision)


def _models_vs_database(engine) -> list:
    """Alembic's differences between the models and the database (types and server defaults
    compared too); tables the models do not own (procrastinate's on PostgreSQL) left out."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    def ours(name, type_, parent_names):
        return type_ != "table" or name in Base.metadata.tables

    with engine.connect() as c:
        context = MigrationContext.configure(
            c,
            opts={"compare_type": True, "compare_server_default": True, "include_name": ours},
        )
        return compare_metadata(context, Base.metadata)


def _schema(engine) -> dict:
    """What the database itself reports of the models' tables and ``alembic_version``: per
    table its columns (a set: the migrations append added columns at the end, the models
    list them in their own order) with type, nullability, server default and
    autoincrement, its key, foreign keys, indexes, unique and check constraints; on SQLite
    also which tables are AUTOINCREMENT; and the stamped revision."""
    insp = inspect(engine)

    def frozen(entries):
        return sorted(repr(sorted((k, str(v)) for k, v in entry.items())) for entry in entries)

    tables = sorted(set(insp.get_table_names()) & {*Base.metadata.tables, "alembic_version"})
    schema: dict = {
        name: {
            "columns": frozen(insp.get_columns(name)),
            "primary key": frozen([insp.get_pk_constraint(name)]),
            "foreign keys": frozen(insp.get_foreign_keys(name)),
            "indexes": frozen(insp.get_indexes(name)),
            "unique": frozen(insp.get_unique_constraints(name)),
            "checks": frozen(insp.get_check_constraints(name)),
        }
        for name in tables
    }
    with engine.connect() as c:
        if engine.dialect.name == "sqlite":
            schema["autoincrement"] = sorted(
                name
                for name, sql in c.execute(text("SELECT name, sql FROM sqlite_master"))
                if "AUTOINCREMENT" in (sql or "")
            )
        schema["revision"] = c.execute(text("SELECT version_num FROM alembic_version")).all()
    return schema


def test_the_fast_path_leaves_a_database_with_tables_to_the_migrations(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'old.sqlite3'}")
    _upgrade_by_migrations(engine, "0009")
    before = _schema(engine)
    assert not create_fresh_sqlite(engine)
    assert _schema(engine) == before


def test_the_models_schema_on_sqlite_is_the_migrations(tmp_path):
    migrated = make_engine(f"sqlite:///{tmp_path / 'migrated.sqlite3'}")
    _upgrade_by_migrations(migrated)
    fast = make_engine(f"sqlite:///{tmp_path / 'fast.sqlite3'}")
    assert create_fresh_sqlite(fast)
    assert _models_vs_database(migrated) == []
    assert _models_vs_database(fast) == []
    assert _schema(fast) == _schema(migrated)
    assert _schema(fast)["autoincrement"] == ["event_outbox"]
    assert _schema(fast)["revision"] == [(HEAD_REVISION,)]


@pytest.mark.skipif(not postgres_available(), reason="no PostgreSQL on 127.0.0.1:5432")
def test_the_models_schema_on_postgres_is_the_migrations():
    """PostgreSQL keeps the migrations (under their advisory lock; they also make
    procrastinate's schema), but its tables from the models are theirs too."""
    migrated_url, migrated_schema = new_pg_schema()
    models_url, models_schema = new_pg_schema()
    migrated, models = make_engine(migrated_url), make_engine(models_url)
    try:
        migrate(migrated)
        assert _models_vs_database(migrated) == []
        with models.begin() as c:
            Base.metadata.create_all(c)
            c.execute(
                text(
                    "CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL, "
                    "CONSTRAINT alembic_version_pkc PRIMARY KEY (version_num))"
                )
            )
            c.execute(text(f"INSERT INTO alembic_version VALUES ('{HEAD_REVISION}')"))
        assert _models_vs_database(models) == []
        assert _schema(models) == _schema(migrated)
    finally:
        migrated.dispose()
        models.dispose()
        drop_schema(migrated_schema)
        drop_schema(models_schema)


def test_a_database_made_from_the_models_takes_later_migrations(tmp_path):
    """Stamped at head, it is upgraded by a migration written after it, and the migrations
    take it down to nothing and up again as they do a migrated one."""
    from alembic import command

    scripts = tmp_path / "migrations"
    shutil.copytree(MIGRATIONS_DIR, scripts, ignore=shutil.ignore_patterns("__pycache__"))
    (scripts / "versions" / "9999_later.py").write_text(
        textwrap.dedent(
            f"""
            import sqlalchemy as sa
            from alembic import op

            revision = "9999"
            down_revision = "{HEAD_REVISION}"
            branch_labels = None
            depends_on = None


            def upgrade():
                with op.batch_alter_table("sessions") as batch:
                    batch.add_column(sa.Column("later", sa.String(8), nullable=True))


            def downgrade():
                with op.batch_alter_table("sessions") as batch:
                    batch.drop_column("later")
            """
        )
    )
    engine = make_engine(f"sqlite:///{tmp_path / 'fast.sqlite3'}")
    assert create_fresh_sqlite(engine)
    with engine.begin() as c:
        command.upgrade(_alembic_config(c, scripts), "head")
    assert "later" in {col["name"] for col in inspect(engine).get_columns("sessions")}
    with engine.connect() as c:
        assert c.execute(text("SELECT version_num FROM alembic_version")).scalar() == "9999"
    with engine.begin() as c:
        command.downgrade(_alembic_config(c, scripts), "base")
    assert set(inspect(engine).get_table_names()) == {"alembic_version"}
    _upgrade_by_migrations(engine)
    migrated = make_engine(f"sqlite:///{tmp_path / 'migrated.sqlite3'}")
    _upgrade_by_migrations(migrated)
    assert _schema(engine) == _schema(migrated)


@pytest.mark.parametrize("state", ["at head", "fresh", "behind"])
def test_only_a_database_behind_head_imports_alembic(tmp_path, state):
    db = tmp_path / "lfd.sqlite3"
    engine = make_engine(f"sqlite:///{db}")
    if state == "at head":
        migrate(engine)
    elif state == "behind":
        _upgrade_by_migrations(engine, "0009")
    code = textwrap.dedent(
        f"""
        import sys
        from service.storage import make_engine
        from service.storage.db import at_head, migrate
        engine = make_engine("sqlite:///{db}")
        migrate(engine)
        print(at_head(engine), "alembic" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    # at head: nothing to do; fresh: made from the models; behind: Alembic upgrades it
    assert out.stdout.split() == ["True", "True" if state == "behind" else "False"]
