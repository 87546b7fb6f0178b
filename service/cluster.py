"""Many instances on one database: the ``instances`` registry and where a session lives.

Each API instance and worker registers one ``instances`` row per run (id ``<instance
id>/<run>``, its role and advertised URL) and beats it with the job sweeper. A correction
session lives in the memory of the instance that created it (``sessions.instance_id``); a
step or stream for it that reaches another instance is answered 421 with the owner's
URL (:func:`session_home`), never with a fresh state (docs/deploy.md).
"""

from __future__ import annotations

import datetime as _dt

from sqlalchemy import select, update

__all__ = ["register", "beat", "session_home", "live_instances"]


def register(state, settings, run_id: str, role: str, url: str | None) -> None:
    """Record this process (``run_id`` = ``<instance id>/<run>``) as live."""
    from service.storage.models import InstanceRow, utcnow

    now = utcnow()
    with state.db() as db:
        db.merge(
            InstanceRow(
                id=run_id,
                instance_id=settings.instance_id,
                role=role,
                url=url,
                started=now,
                heartbeat=now,
            )
        )
        db.commit()


def beat(state, run_id: str) -> None:
    """This process's sign of life (with the job sweeper, every few seconds)."""
    from service.storage.models import InstanceRow, utcnow

    with state.db() as db:
        db.execute(update(InstanceRow).where(InstanceRow.id == run_id).values(heartbeat=utcnow()))
        db.commit()


def live_instances(db, within_s: float, role: str | None = None) -> list:
    """Instance rows that beat within the last ``within_s`` seconds."""
    from service.storage.models import InstanceRow, utcnow

    stmt = select(InstanceRow).where(
        InstanceRow.heartbeat >= utcnow() - _dt.timedelta(seconds=within_s)
    )
    if role:
        stmt = stmt.where(InstanceRow.role == role)
    return list(db.scalars(stmt))


def session_home(state, session_id: str, key_id: str) -> str | None:
    """The base URL of the instance where open session ``session_id`` (of key ``key_id``)
    lives, when that is another instance; None when there is no such open session elsewhere
    (then it is a plain 404)."""
    from service.storage.models import InstanceRow, SessionRow

    me = state.settings.instance_id
    with state.db() as db:
        row = db.execute(
            select(SessionRow.instance_id).where(
                SessionRow.id == session_id,
                SessionRow.key_id == key_id,
                SessionRow.status == "open",
            )
        ).first()
        if row is None or not row[0] or row[0] == me:
            return None
        url = db.scalar(
            select(InstanceRow.url)
            .where(InstanceRow.instance_id == row[0], InstanceRow.role == "api")
            .order_by(InstanceRow.heartbeat.desc())
            .limit(1)
        )
    return url
