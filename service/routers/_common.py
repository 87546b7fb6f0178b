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
        value = value.replace(tzinfo=_dt.UTC)
    return value.isoformat()


def get_or_404(db, row_type, value: str, what: str, field: str | None = None):
    """The ``row_type`` row with id ``value``, or 404 naming ``field`` (``<what>_id``)."""
    # No query for anything that cannot be an id.
    row = db.get(row_type, value) if isinstance(value, str) and _ID.match(value) else None
    if row is None:
        raise Problem(404, f"no {what} {value!r}", field or f"{what}_id")
    return row
