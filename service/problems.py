"""RFC 9457 problem+json answers for every error the service gives.

Raise :class:`Problem` anywhere in a request; :func:`install` registers handlers that turn
it, FastAPI's validation errors, :class:`lfd_deburr.errors.InputError`, Starlette's HTTP
errors and anything unexpected into ``application/problem+json`` bodies (a full disk, from
anywhere, is 507 Insufficient Storage: the server's condition, not the client's)::

    {"type": "about:blank", "title": "Unprocessable Content", "status": 422,
     "detail": "must be finite", "field": "fn", "errors": [...]}
"""

from __future__ import annotations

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


async def _unexpected_handler(request: Request, exc: Exception):
    if disk_full(exc) is not None:
        return _disk_full_response(request, exc)
    log.exception("unexpected error on %s %s", request.method, request.url.path)
    return problem_response(500, "internal error (logged on the server)", None, request.url.path)


def install(app: FastAPI) -> None:
    """Register the problem+json handlers on ``app``."""
    app.add_exception_handler(Problem, _problem_handler)
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(WebSocketRequestValidationError, _validation_handler)
    app.add_exception_handler(InputError, _input_handler)
    app.add_exception_handler(OSError, _os_handler)
    app.add_exception_handler(StarletteHTTPException, _http_handler)
    app.add_exception_handler(Exception, _unexpected_handler)
