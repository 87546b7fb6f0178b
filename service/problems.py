"""RFC 9457 problem+json answers for every error the service gives.

Raise :class:`Problem` anywhere in a request; :func:`install` registers handlers that turn
it, FastAPI's validation errors, :class:`lfd_deburr.errors.InputError`, Starlette's HTTP
errors and anything unexpected into ``application/problem+json`` bodies (a full disk, from
anywhere, is 507 Insufficient Storage: the server's condition, not the client's; so is a
database that does not answer, 503 Service Unavailable with ``Retry-After``)::

    {"type": "about:blank", "title": "Unprocessable Content", "status": 422,
     "detail": "must be finite", "field": "fn", "errors": [...]}
"""

from __future__ import annotations

import contextlib
import http
import json
import logging
import math

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError, WebSocketRequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lfd_deburr.errors import InputError
from service.storage.blobs import DISK_FULL_ERRNOS, disk_full

__all__ = [
    "Problem",
    "title",
    "problem_body",
    "problem_response",
    "install",
    "PROBLEM_TYPE",
    "disk_full",
    "DISK_FULL_ERRNOS",
    "storage_full",
    "database_unavailable",
    "DB_RETRY_AFTER_S",
    "ServerConditions",
]

log = logging.getLogger("service")

PROBLEM_TYPE = "application/problem+json"


class Problem(Exception):
    """An error answer: HTTP ``status``, ``detail`` text and optionally the ``field``.

    Parameters
    ----------
    status : int
        HTTP status code.
    detail : str
        What went wrong, for a person.
    field : str, optional
        The offending request field (dotted path), when there is one.
    headers : dict, optional
        Extra response headers (e.g. ``WWW-Authenticate``).
    """

    def __init__(
        self,
        status: int,
        detail: str,
        field: str | None = None,
        headers: dict | None = None,
        **extra,
    ):
        self.status = status
        self.detail = detail
        self.field = field
        self.headers = headers
        self.extra = extra
        super().__init__(detail)


def _disk_full_problem() -> Problem:
    # the writers remove what they half wrote (temp files, scratch folders) on any error
    return Problem(
        507,
        "the server has no room to store this (its disk is full); "
        "nothing was stored, try again later",
    )


#: what a client is told to wait before trying again while the database is away (s)
DB_RETRY_AFTER_S = 5
#: SQLite result codes (the primary code: the low byte) that mean the database could not be
#: used just now (busy, locked, an I/O error, the file could not be opened), not a bad query
_SQLITE_AWAY = frozenset({5, 6, 10, 14, 15})
_SQLITE_FULL = 13
#: PostgreSQL SQLSTATEs of a full disk (disk_full) and of one that cannot grow a file
_PG_FULL = frozenset({"53100"})


def _chain(exc: BaseException | None):
    """``exc`` and its causes/contexts (at most 16)."""
    seen = 0
    while exc is not None and seen < 16:
        yield exc
        exc = exc.__cause__ or exc.__context__
        seen += 1


def _dbapi_errors(postgresql: bool = True) -> tuple:
    """The driver-level error classes of the databases the service runs on (PostgreSQL's
    only when ``postgresql``: on SQLite, importing psycopg would cost start-up time for
    errors that cannot occur)."""
    import sqlite3

    classes: list[type] = [sqlite3.Error]
    if postgresql:
        try:
            import psycopg

            classes.append(psycopg.Error)
        except ImportError:  # pragma: no cover - psycopg comes with the service
            pass
    return tuple(classes)


def storage_full(exc: BaseException | None) -> str | None:
    """Why ``exc`` (or its cause chain) is a full disk, the server's or the database's: the
    reason, or None. (An ``ENOSPC`` :class:`OSError`, SQLite's ``SQLITE_FULL``, PostgreSQL's
    ``disk_full``.)"""
    full = disk_full(exc)
    if full is not None:
        return full.strerror or "No space left on device"
    import sqlite3

    for e in _chain(exc):
        if isinstance(e, sqlite3.Error) and (getattr(e, "sqlite_errorcode", 0) & 0xFF) == (
            _SQLITE_FULL
        ):
            return "the database's disk is full"
        if getattr(e, "sqlstate", None) in _PG_FULL:
            return "the database's disk is full"
    return None


def database_unavailable(exc: BaseException | None) -> BaseException | None:
    """The error behind ``exc`` that says the database cannot be reached or used just now
    (refused or lost connection, server shutting down, a pool wait that timed out, SQLite
    busy or its file unreadable), or None: a bad query or a constraint is not that."""
    import sqlite3

    from sqlalchemy import exc as sa_exc

    if storage_full(exc) is not None:
        return None
    try:
        import psycopg
    except ImportError:  # pragma: no cover
        psycopg = None
    for e in _chain(exc):
        if isinstance(e, sa_exc.DBAPIError) and e.connection_invalidated:
            return e
        if isinstance(e, (sa_exc.TimeoutError, sa_exc.DisconnectionError)):
            return e  # the pool: no connection to be had
        if isinstance(e, sqlite3.Error):
            code = getattr(e, "sqlite_errorcode", None)
            if code is not None and (code & 0xFF) in _SQLITE_AWAY:
                return e
            if code is None and isinstance(e, sqlite3.OperationalError):
                text = str(e)
                if "locked" in text or "unable to open" in text or "disk I/O" in text:
                    return e
        if psycopg is not None and isinstance(
            e, (psycopg.OperationalError, psycopg.InterfaceError)
        ):
            return e
    return None


def _unavailable_problem() -> Problem:
    return Problem(
        503,
        "the database is unavailable just now; nothing was changed by this request "
        f"unless its answer said so: try again in {DB_RETRY_AFTER_S} s",
        headers={"Retry-After": str(DB_RETRY_AFTER_S)},
    )


def condition_response(request_path: str, exc: BaseException, method: str = ""):
    """The answer to ``exc`` when it is the server's condition (a full disk: 507; the
    database away: 503 + ``Retry-After``), else None."""
    if storage_full(exc) is not None:
        log.error("disk full on %s %s: %s", method, request_path, storage_full(exc))
        p = _disk_full_problem()
        return problem_response(p.status, p.detail, None, request_path)
    cause = database_unavailable(exc)
    if cause is not None:
        first = (str(cause).strip().splitlines() or [""])[0][:200]
        log.warning(
            "database unavailable on %s %s: %s: %s",
            method,
            request_path,
            type(cause).__name__,
            first,
        )
        p = _unavailable_problem()
        return problem_response(p.status, p.detail, None, request_path, p.headers)
    return None


class ServerConditions:
    """ASGI middleware, the outermost of the app's own: an error that is the server's
    condition (:func:`condition_response`) raised anywhere below, middleware included (the
    edge's key lookup before an upload, a stream's database read), is answered 503/507 as
    problem+json instead of reaching Starlette's 500 handler, which re-raises it and makes
    the server drop the connection. Once a response has started it can only be ended: the
    error is logged and the connection kept."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def send_tracked(message):
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_tracked)
        except Exception as exc:
            response = condition_response(scope.get("path", ""), exc, scope.get("method", ""))
            if response is None:
                raise
            if started:  # too late for a status: end the body where it is
                with contextlib.suppress(Exception):
                    await send({"type": "http.response.body", "body": b"", "more_body": False})
                return
            await response(scope, receive, send)


#: RFC 9110's phrases where Python's (before 3.13) are the older ones
_RFC9110_TITLES = {413: "Content Too Large", 422: "Unprocessable Content"}


def title(status: int) -> str:
    """The ``title`` of a problem of HTTP ``status`` (its RFC 9110 status phrase), over
    HTTP and in a WebSocket stream's error messages alike."""
    if status in _RFC9110_TITLES:
        return _RFC9110_TITLES[status]
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def _jsonable(value):
    """Make validation-error details JSON-safe (no NaN, no bytes, no exceptions)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    text = (
        repr(value)
        if not isinstance(value, (bytes, bytearray))
        else value[:200].decode("utf-8", "replace")
    )
    return text[:200]


def problem_body(
    status: int, detail: str, field: str | None = None, instance: str | None = None, **extra
) -> dict:
    """The problem+json document (a dict)."""
    body = {"type": "about:blank", "title": title(status), "status": status, "detail": detail}
    if field is not None:
        body["field"] = field
    if instance is not None:
        body["instance"] = instance
    body.update({k: _jsonable(v) for k, v in extra.items()})
    return body


def problem_response(
    status: int,
    detail: str,
    field: str | None = None,
    instance: str | None = None,
    headers: dict | None = None,
    **extra,
) -> JSONResponse:
    """A ``JSONResponse`` with the problem document and ``application/problem+json``."""
    return JSONResponse(
        problem_body(status, detail, field, instance, **extra),
        status_code=status,
        media_type=PROBLEM_TYPE,
        headers=headers,
    )


def _loc_field(loc) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header", "cookie"):
        parts = parts[1:] or parts
    return ".".join(parts) or "body"


async def _problem_handler(request: Request, exc: Problem):
    return problem_response(
        exc.status, exc.detail, exc.field, request.url.path, exc.headers, **exc.extra
    )


async def _validation_handler(request: Request, exc: RequestValidationError):
    errors = [
        {
            "field": _loc_field(e.get("loc", ())),
            "message": e.get("msg", ""),
            "type": e.get("type", ""),
        }
        for e in exc.errors()
    ]
    first = errors[0] if errors else {"field": "body", "message": "invalid request"}
    return problem_response(
        422,
        f"{first['field']}: {first['message']}",
        first["field"],
        request.url.path,
        errors=errors,
    )


async def _input_handler(request: Request, exc: InputError):
    if disk_full(exc) is not None:  # e.g. "cannot extract: [Errno 28] No space left"
        return _disk_full_response(request, exc)
    return problem_response(422, exc.message, exc.field, request.url.path)


def _disk_full_response(request: Request, exc: BaseException):
    log.error("disk full on %s %s: %s", request.method, request.url.path, disk_full(exc))
    p = _disk_full_problem()
    return problem_response(p.status, p.detail, None, request.url.path)


async def _os_handler(request: Request, exc: OSError):
    if disk_full(exc) is not None:
        return _disk_full_response(request, exc)
    return await _unexpected_handler(request, exc)


async def _http_handler(request: Request, exc: StarletteHTTPException):
    detail = exc.detail if isinstance(exc.detail, str) else json.dumps(_jsonable(exc.detail))
    return problem_response(
        exc.status_code, detail, None, request.url.path, getattr(exc, "headers", None)
    )


async def _condition_handler(request: Request, exc: Exception):
    """A database (or driver) error: 503/507 when it is the server's condition, else 500."""
    response = condition_response(request.url.path, exc, request.method)
    if response is not None:
        return response
    return await _unexpected_handler(request, exc)


async def _unexpected_handler(request: Request, exc: Exception):
    response = condition_response(request.url.path, exc, request.method)
    if response is not None:
        return response
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return problem_response(500, "internal error (logged on the server)", None, request.url.path)


def install(app: FastAPI, postgresql: bool = True) -> None:
    """Register the problem+json handlers on ``app``; ``postgresql``: it runs on
    PostgreSQL (its driver's and the task engine's errors are handled too; on SQLite
    neither is imported: ~0.17 s of start-up)."""
    app.add_exception_handler(Problem, _problem_handler)
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(WebSocketRequestValidationError, _validation_handler)
    app.add_exception_handler(InputError, _input_handler)
    app.add_exception_handler(OSError, _os_handler)
    app.add_exception_handler(StarletteHTTPException, _http_handler)
    from sqlalchemy.exc import SQLAlchemyError

    # database errors are answered where they are raised (not by Starlette's last-resort
    # handler, which re-raises): 503 + Retry-After when the database is away, 507 when full
    for cls in (SQLAlchemyError, *_dbapi_errors(postgresql)):
        app.add_exception_handler(cls, _condition_handler)
    if postgresql:  # the task engine (procrastinate) runs on PostgreSQL only
        try:
            from procrastinate.exceptions import ConnectorException

            app.add_exception_handler(ConnectorException, _condition_handler)
        except ImportError:  # pragma: no cover
            pass
    app.add_exception_handler(Exception, _unexpected_handler)
