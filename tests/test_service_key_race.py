"""Instances starting together with one ``LFD_ADMIN_KEY`` register it once, and none fails:
``service.auth.create_key`` is check-then-insert, so two processes could both miss the key
and both insert it (a fresh-clone CI run saw one of two API instances exit 1 on the unique
key hash). Threads on their own connections race it here on a real SQLite file and on the
real PostgreSQL."""

from __future__ import annotations

import threading

import pytest
from service_support import drop_schema, new_pg_schema, postgres_available
from sqlalchemy import func, select

from service.auth import create_key, hash_key
from service.storage import make_engine, make_sessionmaker, migrate
from service.storage.models import ApiKey

RACERS = 8


def _race(url: str) -> tuple[set[str], int]:
    engine = make_engine(url)
    migrate(engine)
    factory = make_sessionmaker(engine)
    key = "lfd_race_" + "k" * 24
    barrier = threading.Barrier(RACERS)
    ids: list[str] = []
    errors: list[BaseException] = []

    def racer() -> None:
        try:
            with factory() as db:
                barrier.wait(timeout=60)
                ids.append(create_key(db, "admin", "LFD_ADMIN_KEY", key=key)[1].id)
        except BaseException as exc:  # noqa: BLE001  (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=racer) for _ in range(RACERS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    with factory() as db:
        stored = db.scalar(
            select(func.count()).select_from(ApiKey).where(ApiKey.key_hash == hash_key(key))
        )
    engine.dispose()
    return set(ids), int(stored or 0)


def test_one_admin_key_given_to_racing_starts_is_stored_once_sqlite(tmp_path):
    ids, stored = _race(f"sqlite:///{tmp_path / 'lfd.sqlite3'}")
    assert stored == 1 and len(ids) == 1


@pytest.mark.skipif(not postgres_available(), reason="no PostgreSQL on 127.0.0.1:5432")
def test_one_admin_key_given_to_racing_starts_is_stored_once_postgresql():
    url, schema = new_pg_schema()
    try:
        ids, stored = _race(url)
    finally:
        drop_schema(schema)
    assert stored == 1 and len(ids) == 1
