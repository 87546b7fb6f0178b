"""Small helpers shared by the routers."""

from __future__ import annotations

import datetime as _dt
import re

from service.problems import Problem

ID_PATTERN = r"^[A-Za-z0-9_-]{1,40}$"
_ID = re.compile(ID_PATTERN)


def iso(value: _dt.datetime | None) -> str:
    """ISO 8601 text of a stored time (naive times from SQLite are UTC)."""
    if value is None:
        return ""
    if value.tzinfo is None:
        value = value.replace(tzinfo=_dt.timezone.utc)
    return value.isoformat()


def check_id(value: str, what: str) -> str:
    """404 for anything that cannot be an id (no database query for it)."""
    if not _ID.match(value):
        raise Problem(404, f"no {what} {value!r}", f"{what}_id")
    return value
