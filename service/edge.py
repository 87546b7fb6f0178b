"""The service's edge: request-body limits, upload authentication, slow-client timeouts.

Two layers, both before anything parses a request:

- :class:`RequestEdge`, an ASGI middleware (the outermost of the app's own), decides from
  the request line and headers alone, before the first body byte is read:

  * a body on a ``/v1`` route (not ``/v1/health``) without an ``Authorization`` header →
    401 at once (FastAPI reads and parses a body before it checks the key);
  * an upload route (``POST /v1/datasets``, ``POST /v1/sessions/{id}/scan``) checks the
    key and its role first (the key
    lookup may touch the database: in a worker thread) → 401 / 403 at once;
  * a declared ``Content-Length`` over the route's limit → 413 at once; a chunked body is
    counted as it arrives and cut at the limit with 413. The limit is
    ``Settings.max_body_bytes`` (64 KiB: every JSON body of the API is far smaller), or
    ``Settings.max_upload_bytes`` for an upload route;
  * the body must arrive by ``start + body_timeout_s + received / min_body_rate``: a client
    slower than ``min_body_rate`` on average (or one that stops sending) gets 408;
  * every such answer is RFC 9457 problem+json with ``Connection: close``, so a body that
    was not read is not read afterwards either; an answer given before the body was read
    in full also closes the connection.

- :func:`header_timeout_protocol` wraps uvicorn's HTTP protocol class (``lfd-deburr serve``
  installs it): uvicorn times out an idle kept-alive connection but not a request whose
  request line and headers never complete (a connection trickling one header byte a
  second stays open for ever, and so does one that sends nothing). The wrapper gives the
  request line and headers ``header_timeout_s`` from the first byte of a request (or from
  the connection's opening), then answers 408 and closes; a header block larger than
  ``max_header_bytes`` is refused with 431. A WebSocket upgrade leaves the wrapper at
  once (the WebSocket protocol takes the connection over).
"""

from __future__ import annotations

import asyncio
import json

from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from service.auth import authenticate, require
from service.problems import PROBLEM_TYPE, Problem, problem_body, problem_response

__all__ = ["RequestEdge", "UPLOAD_ROUTES", "header_timeout_protocol", "server_config"]

#: (method, path) of the routes that stream a multipart upload → the roles they admit
#: (admin always); keep in step with the routes' own ``require(...)``.
UPLOAD_ROUTES: dict[tuple[str, str], tuple[str, ...]] = {
    ("POST", "/v1/datasets"): ("engineer", "cell"),
}
#: upload routes with an id in the path: (method, prefix, suffix) → roles
UPLOAD_PATTERNS: dict[tuple[str, str, str], tuple[str, ...]] = {
    ("POST", "/v1/sessions/", "/scan"): ("controller", "engineer"),
}
#: a body here needs no key
_OPEN_PATHS = frozenset({"/v1/health"})
_CLOSE = {"Connection": "close"}


class _Answered(Exception):
    """Raised into the app when the edge answers instead (413, 408): unwinds it; the edge
    sends its answer once the app has returned."""


class RequestEdge:
    """ASGI middleware: body limits, authentication before upload bodies, body timeout.

    Parameters
    ----------
    app : ASGI app
        The next layer (the session step fast lane, then FastAPI).
    settings : Settings
        ``max_body_bytes``, ``max_upload_bytes``, ``body_timeout_s``, ``min_body_rate``.
    """

    def __init__(self, app, settings):
        self.app = app
        self.max_body = settings.max_body_bytes
        self.max_upload = settings.max_upload_bytes
        self.body_timeout = settings.body_timeout_s
        self.min_rate = settings.min_body_rate
        self._uploads = {route: require(*roles) for route, roles in UPLOAD_ROUTES.items()}
        self._upload_patterns = [
            (method, prefix, suffix, require(*roles))
            for (method, prefix, suffix), roles in UPLOAD_PATTERNS.items()
        ]
        self.watch = _Watch(min(0.25, self.body_timeout / 4))

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = None
        chunked = has_auth = False
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    length = None  # the HTTP parser refuses it before we get here
            elif name == b"transfer-encoding":
                chunked = True
            elif name == b"authorization":
                has_auth = True
        has_body = chunked or bool(length)
        path = scope["path"]
        check = self._uploads.get((scope["method"], path))
        if check is None:
            for method, prefix, suffix, pattern_check in self._upload_patterns:
                if (
                    scope["method"] == method
                    and path.startswith(prefix)
                    and path.endswith(suffix)
                    and "/" not in path[len(prefix) : -len(suffix)]
                ):
                    check = pattern_check
        try:
            if check is not None:
                # the key lookup may query the database: not on the event loop
                await run_in_threadpool(check, Request(scope))
                limit = self.max_upload
            else:
                if (
                    has_body
                    and not has_auth
                    and path.startswith("/v1/")
                    and path not in _OPEN_PATHS
                ):
                    authenticate(Request(scope))  # raises the route's own 401
                limit = self.max_body
        except Problem as exc:
            return await self._answer(scope, send, exc.status, exc.detail, exc.field, exc.headers)
        if length is not None and length > limit:
            return await self._answer(
                scope,
                send,
                413,
                f"a body of {length} bytes is over the limit of {limit} bytes for {path}",
                "body",
                limit_bytes=limit,
            )
        if not has_body:
            return await self.app(scope, receive, send)
        self.watch.bind()
        await _Body(self, scope, receive, send, limit).run()

    async def _answer(self, scope, send, status, detail, field, headers=None, **extra) -> None:
        response = problem_response(
            status, detail, field, scope["path"], {**(headers or {}), **_CLOSE}, **extra
        )
        await response(scope, None, send)


class _Body:
    """One request with a body: counts it, times it, answers 413/408 in the app's stead.

    The body timeout costs no timer per request (a step at 1 kHz would pay for one each
    time): a request registers with its :class:`_Watch`, whose coarse periodic check
    cancels a read that is past its deadline.
    """

    __slots__ = (
        "edge",
        "scope",
        "receive",
        "send",
        "limit",
        "size",
        "done",
        "started",
        "answered",
        "start",
        "task",
        "waiting",
        "expired",
        "pending",
    )

    def __init__(self, edge: RequestEdge, scope, receive, send, limit: int):
        self.edge = edge
        self.scope = scope
        self.receive = receive
        self.send = send
        self.limit = limit
        self.size = 0
        self.done = self.started = self.answered = self.waiting = self.expired = False
        self.start = 0.0
        self.task = None
        self.pending = None  # the edge's own answer, sent once the app has let go

    def deadline(self) -> float:
        """Loop time by which the next body bytes must be in."""
        return self.start + self.edge.body_timeout + self.size / self.edge.min_rate

    async def run(self) -> None:
        watch = self.edge.watch
        self.start = watch.loop.time()
        self.task = asyncio.current_task()
        watch.add(self)
        try:
            await self.edge.app(self.scope, self.receive_limited, self.send_checked)
        except _Answered:
            pass
        except Exception:
            if not self.answered:
                raise
            # the app failed on the body the edge cut short; it gets the edge's answer
        finally:
            watch.discard(self)
        if self.pending is not None:
            # only now: the app has cleaned up (e.g. removed an upload's scratch folder),
            # so a client that reads the answer sees the server as it will stay
            status, detail, extra = self.pending
            await self.edge._answer(self.scope, self.send, status, detail, "body", **extra)

    async def receive_limited(self):
        if self.answered:  # cut already: the app gets nothing more
            raise _Answered
        if self.done:  # the body is in: what follows is a wait for the disconnect
            return await self.receive()
        if self.expired or self.edge.watch.loop.time() > self.deadline():
            await self._timed_out()
        self.waiting = True
        try:
            message = await self.receive()
        except asyncio.CancelledError:
            if not self.expired:
                raise
            self.task.uncancel()
            await self._timed_out()
        finally:
            self.waiting = False
        if message["type"] == "http.request":
            self.size += len(message.get("body", b""))
            if self.size > self.limit:
                await self._cut(
                    413,
                    f"the body is over the limit of {self.limit} bytes for {self.scope['path']}",
                    limit_bytes=self.limit,
                )
            if not message.get("more_body", False):
                self.done = True
                self.edge.watch.discard(self)
        else:
            self.done = True
        return message

    async def _timed_out(self):
        await self._cut(
            408,
            f"the request body did not arrive in time ({self.size} bytes "
            f"received; at least {self.edge.min_rate:.0f} bytes/s after the "
            f"first {self.edge.body_timeout:g} s)",
        )

    async def _cut(self, status: int, detail: str, **extra):
        if not self.started:
            self.started = self.answered = True
            self.pending = (status, detail, extra)
        raise _Answered

    async def send_checked(self, message) -> None:
        if self.answered:
            return
        if message["type"] == "http.response.start":
            self.started = True
            if not self.done:
                # answered before the body was read (e.g. 404): close rather than read
                # the rest of a body that may never end
                message = {
                    **message,
                    "headers": [*message.get("headers", []), (b"connection", b"close")],
                }
        await self.send(message)


class _Watch:
    """The requests whose bodies are arriving; a periodic check (only while there are
    any) cancels the read of one past its deadline."""

    def __init__(self, period: float):
        self.period = period
        self.loop = None
        self.bodies: set[_Body] = set()
        self.timer = None

    def bind(self) -> None:
        loop = asyncio.get_running_loop()
        if loop is not self.loop:  # first request, or a new loop (a restarted test server)
            self.loop = loop
            self.bodies = set()
            self.timer = None

    def add(self, body: _Body) -> None:
        self.bodies.add(body)
        if self.timer is None:
            self.timer = self.loop.call_later(self.period, self._check)

    def discard(self, body: _Body) -> None:
        self.bodies.discard(body)

    def _check(self) -> None:
        self.timer = None
        now = self.loop.time()
        for body in list(self.bodies):
            if body.waiting and not body.expired and now > body.deadline():
                body.expired = True
                self.bodies.discard(body)
                body.task.cancel()
        if self.bodies:
            self.timer = self.loop.call_later(self.period, self._check)


def _raw_problem(status: int, reason: str, detail: str) -> bytes:
    body = json.dumps(problem_body(status, detail)).encode()
    return (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: {PROBLEM_TYPE}\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    ).encode() + body


def header_timeout_protocol(base: type, timeout_s: float, max_header_bytes: int = 64 * 1024):
    """A subclass of uvicorn's HTTP protocol ``base`` that times out slow request headers.

    Parameters
    ----------
    base : type
        ``uvicorn.protocols.http.httptools_impl.HttpToolsProtocol`` or
        ``uvicorn.protocols.http.h11_impl.H11Protocol``.
    timeout_s : float
        Time (s) from a request's first byte (or from the connection's opening, for the
        first request) to the end of its headers; then 408 and the connection closes.
    max_header_bytes : int
        Largest request line + header block (bytes); over it, 431 and close.

    Returns
    -------
    type
        The protocol class, for ``uvicorn.Config(http=...)``.
    """

    class HeaderTimeoutProtocol(base):
        _header_timer = None
        _header_bytes = 0

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            cycle = self.cycle
            idle = cycle is None or cycle.response_complete
            super().data_received(data)
            if self.transport.is_closing():
                return self._cancel_header_timer()
            if self.cycle is not cycle or self.transport.get_protocol() is not self:
                # a request's headers are complete (or the WebSocket protocol took over)
                return self._cancel_header_timer()
            if idle:
                self._header_bytes += len(data)
                if self._header_bytes > max_header_bytes:
                    self._cancel_header_timer()
                    self.transport.write(
                        _raw_problem(
                            431,
                            "Request Header Fields Too Large",
                            f"the request line and headers are over {max_header_bytes} bytes",
                        )
                    )
                    self.transport.close()
                    return None
                if self._header_timer is None:
                    self._arm_header_timer()
            return None

        def connection_lost(self, exc) -> None:
            self._cancel_header_timer()
            super().connection_lost(exc)

        def _arm_header_timer(self) -> None:
            self._header_timer = self.loop.call_later(timeout_s, self._headers_timed_out)

        def _cancel_header_timer(self) -> None:
            self._header_bytes = 0
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_timed_out(self) -> None:
            self._header_timer = None
            cycle = self.cycle
            if self.transport.is_closing() or self.transport.get_protocol() is not self:
                return
            if cycle is not None and not cycle.response_complete:
                return  # a request is being served: the body timeout is the app's
            self.transport.write(
                _raw_problem(
                    408,
                    "Request Timeout",
                    f"the request line and headers did not arrive within {timeout_s:g} s",
                )
            )
            self.transport.close()

    HeaderTimeoutProtocol.__qualname__ = HeaderTimeoutProtocol.__name__ = (
        f"HeaderTimeout{base.__name__}"
    )
    return HeaderTimeoutProtocol


def server_config(app, settings, **options):
    """The ``uvicorn.Config`` of a server of this service (``lfd-deburr serve`` and the
    tests' servers alike): the HTTP protocol with the header timeout, and WebSocket
    messages capped at ``settings.max_ws_message_bytes`` — a larger one is refused by the
    protocol before it is read further (close 1009), as an HTTP body over ``max_body_bytes``
    is (413). ``options`` go to ``uvicorn.Config`` (host, port, log_level, ...)."""
    import uvicorn
    from uvicorn.protocols.http.auto import AutoHTTPProtocol

    if settings.json_logs:
        # uvicorn's own logging config would give its loggers plain-text handlers again;
        # without it their lines go through the root's JSON handler (service.logs)
        options.setdefault("log_config", None)
    return uvicorn.Config(
        app,
        http=header_timeout_protocol(AutoHTTPProtocol, settings.header_timeout_s),
        ws="auto",
        ws_max_size=settings.max_ws_message_bytes,
        loop="auto",
        lifespan="on",
        **options,
    )


def make_server(config):
    """The ``uvicorn.Server`` that runs ``lfd-deburr serve``: uvicorn's, except that a stop
    asked by SIGINT/SIGTERM ends with the process's normal exit once the graceful shut-down
    is done. (uvicorn raises the signal again after it, whose default action ends the
    process before the interpreter's exit handlers run; multiprocessing's among them
    release what the job pools still hold, else its resource tracker warns on stderr.)"""
    import contextlib

    import uvicorn

    class Server(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self):
            with super().capture_signals():
                yield
                self._captured_signals.clear()  # stopped as asked: exit normally

    return Server(config)
