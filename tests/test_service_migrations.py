"""Migrations at start-up: the newest revision is the one the fast path trusts, a database
behind it is still upgraded, and one at it is left alone without importing Alembic."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from sqlalchemy import inspect, text

from service.storage import make_engine
from service.storage.db import HEAD_REVISION, MIGRATIONS_DIR, at_head, migrate


def _alembic_config(connection):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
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


def test_a_fresh_database_is_not_at_head_and_is_migrated(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'fresh.sqlite3'}")
    assert not at_head(engine)
    migrate(engine)
    assert at_head(engine)


@pytest.mark.parametrize("stamped", [True, False])
def test_a_restart_at_head_does_not_import_alembic(tmp_path, stamped):
    db = tmp_path / "lfd.sqlite3"
    engine = make_engine(f"sqlite:///{db}")
    if stamped:
        migrate(engine)
    code = textwrap.dedent(
        f"""
        import sys
        from service.storage import make_engine
        from service.storage.db import migrate
        migrate(make_engine("sqlite:///{db}"))
        print("alembic" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    # at head: nothing to do and Alembic never loaded; fresh: Alembic migrates it
    assert out.stdout.strip() == ("False" if stamped else "True")
