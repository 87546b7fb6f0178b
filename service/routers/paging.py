"""Paging of the list routes: ``limit`` and an opaque ``cursor``, newest first.

The order is (created, id) descending, a total order (ids are unique), so a page never
repeats or skips a row that existed when the first page was read, however rows with the
same ``created`` fall. The cursor is the URL-safe base64 of the JSON ``[created, id]`` of
the last row of the page; clients pass it back as it is.
"""

from __future__ import annotations

import base64
import datetime as _dt
import json

from fastapi import Query
from sqlalchemy import and_, or_

from service.problems import Problem
from service.routers._common import iso

__all__ = ["LIMIT", "CURSOR", "page", "encode_cursor", "decode_cursor"]

#: default and largest page size (rows)
DEFAULT_LIMIT, MAX_LIMIT = 50, 500

LIMIT = Query(DEFAULT_LIMIT, ge=1, le=MAX_LIMIT, description="rows per page (count)")
CURSOR = Query(
    None,
    max_length=200,
    description="'next_cursor' of the previous page (opaque); omit for the first",
)


def encode_cursor(created: _dt.datetime | None, row_id: str) -> str:
    """The cursor after a row with ``created`` and ``row_id``."""
    text = json.dumps([iso(created), row_id], separators=(",", ":"))
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[_dt.datetime, str]:
    """(created, id) of a cursor; 422 naming ``cursor`` if it is not one of ours."""
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        created, row_id = json.loads(raw)
        if not isinstance(created, str) or not isinstance(row_id, str) or len(row_id) > 40:
            raise ValueError
        when = _dt.datetime.fromisoformat(created)
        if when.tzinfo is None:
            when = when.replace(tzinfo=_dt.UTC)
    except (ValueError, TypeError, UnicodeDecodeError):
        raise Problem(
            422, "not a cursor of this list; pass 'next_cursor' as it was given", "cursor"
        ) from None
    return when.astimezone(_dt.UTC), row_id


def page(db, stmt, table, limit: int, cursor: str | None) -> tuple[list, str | None]:
    """One page of ``stmt`` (a ``select`` of ``table`` rows, filters applied): the rows and
    the cursor of the next page (None on the last page)."""
    if cursor:
        created, row_id = decode_cursor(cursor)
        stmt = stmt.where(
            or_(table.created < created, and_(table.created == created, table.id < row_id))
        )
    rows = list(db.scalars(stmt.order_by(table.created.desc(), table.id.desc()).limit(limit + 1)))
    if len(rows) <= limit:
        return rows, None
    last = rows[limit - 1]
    return rows[:limit], encode_cursor(last.created, last.id)
