"""Logging: plain text by default, or one JSON object per line (``json_logs``) with the
request id and session id of the request being served (docs/deploy.md).

The ids travel in context variables: :class:`RequestIds` (an ASGI middleware) sets
``request_id`` from the ``X-Request-ID`` header (or a new one, echoed back) and
``session_id`` from a ``/v1/sessions/{id}/...`` path, so any log line written while serving
the request carries them without being passed along.
"""

from __future__ import annotations

import contextvars
import json
import logging
import secrets
import time

__all__ = ["configure_logging", "JsonFormatter", "RequestIds", "request_id", "session_id"]

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "lfd_request_id", default=None
)
session_id: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "lfd_session_id", default=None
)

#: LogRecord attributes that are not "extra" fields
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per record: ``ts`` (UTC, ISO 8601), ``level``, ``logger``, ``msg``,
    ``request_id`` / ``session_id`` when set, ``exc`` for a traceback, and any ``extra``."""

    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for name, var in (("request_id", request_id), ("session_id", session_id)):
            value = var.get()
            if value:
                doc[name] = value
        for key, value in vars(record).items():
            if key not in _STANDARD and not key.startswith("_"):
                doc[key] = (
                    value if isinstance(value, (str, int, float, bool, type(None))) else str(value)
                )
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, ensure_ascii=False)


def configure_logging(json_logs: bool, level: str = "info") -> None:
    """Set the root handler (and uvicorn's) to JSON lines or text at ``level``."""
    handler = logging.StreamHandler()
    if json_logs:
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    if json_logs:
        for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
            lg = logging.getLogger(name)
            lg.handlers[:] = []
            lg.propagate = True


class RequestIds:
    """ASGI middleware: the request's ids into :data:`request_id` / :data:`session_id`,
    and ``X-Request-ID`` on the response. A few µs per request; a WebSocket stream's id is
    set once for the stream, not per message."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        rid = None
        for name, value in scope.get("headers") or ():
            if name == b"x-request-id":
                rid = value.decode("latin-1")[:64]
                break
        rid = rid or secrets.token_hex(8)
        path = scope.get("path", "")
        sid = None
        if path.startswith("/v1/sessions/"):
            sid = path.split("/")[3] or None
        t1 = request_id.set(rid)
        t2 = session_id.set(sid)

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            request_id.reset(t1)
            session_id.reset(t2)
