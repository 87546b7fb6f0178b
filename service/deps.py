"""FastAPI dependencies: the database session and the app's shared state."""

from __future__ import annotations

from collections.abc import Iterator

from fastapi import Request
from sqlalchemy.orm import Session

__all__ = ["get_db", "get_state"]


def get_db(request: Request) -> Iterator[Session]:
    """A database session for one request (closed afterwards)."""
    with request.app.state.db() as db:
        yield db


def get_state(request: Request):
    """The app's :class:`service.app.AppState`."""
    return request.app.state.lfd
