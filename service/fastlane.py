"""The per-cycle path's shortcuts around Starlette: the HTTP step fast lane, the stream's
raw ASGI channel.

Both exist for one reason: a session steps at up to 1 kHz, and FastAPI's routing and
dependency machinery (about 250 µs of server time per HTTP step) or Starlette's per-message
state checks on a WebSocket would be most of the cycle's budget (``service/README.md``,
``benchmarks/README.md``). Neither is a second implementation of a step: both hand the
message to the same :meth:`service.sessions.LiveSession.handle`.

- :class:`StepFastLane` (ASGI middleware) answers a plain successful
  ``POST /v1/sessions/{session_id}/step`` itself; the path and method are the step route's
  own (:func:`route_of`), and ``tests/test_service_fastlane.py`` holds its answers byte for
  byte to the route's.
- :func:`asgi_channel` is the one place that reaches into Starlette's ``WebSocket`` for
  the ASGI ``receive``/``send`` it wraps (no public accessor exists);
  ``tests/test_service_pins.py`` pins what the stream relies on.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from starlette.routing import Route
from starlette.websockets import WebSocket

from service.auth import bearer_key, hash_key
from service.sessions import StepError

__all__ = ["StepFastLane", "route_of", "asgi_channel"]

Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]


def route_of(router, endpoint: Callable) -> Route:
    """The route of ``router`` that ``endpoint`` serves (``LookupError`` when none does)."""
    for route in router.routes:
        if isinstance(route, Route) and route.endpoint is endpoint:
            return route
    raise LookupError(f"no route of this router serves {endpoint.__qualname__}")


def asgi_channel(websocket: WebSocket) -> tuple[Receive, Send]:
    """The raw ASGI ``(receive, send)`` under ``websocket``.

    Starlette's :meth:`WebSocket.receive`/:meth:`~WebSocket.send` re-check the connection
    state on every message; a stream loop that keeps that state itself (it returns on
    ``websocket.disconnect`` and after any close it makes) may use the raw callables per
    message and the ``WebSocket`` methods for everything else (accept, errors, close).
    Starlette keeps them as the private ``_receive``/``_send``: this function is the only
    reader, and ``tests/test_service_pins.py`` pins that they are the callables the server
    passed and that the ``WebSocket`` stays usable after raw traffic.
    """
    return websocket._receive, websocket._send


class StepFastLane:
    """ASGI middleware: answers a well-formed step of an open session's own key itself, in
    a few tens of µs instead of FastAPI's few hundred.

    It is the per-cycle path's shortcut, not a second implementation: the answer is the
    same :meth:`~service.sessions.LiveSession.handle`, sent with the same status, headers
    and bytes as the route's, and everything that is not a plain success — no or a wrong
    key, an unknown session, a session its stream drives, a body that
    :meth:`~service.sessions.LiveSession.handle` refuses, a body over :attr:`MAX_BODY`
    bytes — goes on, body and all, to the route, which answers it as documented. (A
    refused message changes no session state, so the route reading it again gives the same
    422.)

    Parameters
    ----------
    app : ASGI app
        The next layer.
    route : starlette.routing.Route
        The step route (:func:`route_of`); its path pattern (with a ``session_id``
        parameter) and methods say which requests the lane may answer. The router that
        holds it is included without a prefix.
    """

    #: larger step bodies (never a real one) are left to the route
    MAX_BODY = 64 * 1024
    # the order Starlette's Response writes them in, so the raw answers are identical
    _CONTENT_TYPE = (b"content-type", b"application/json")

    def __init__(self, app, route: Route):
        self.app = app
        self.route = route
        self._path = route.path_regex  # compiled by Starlette from the route's path
        self._methods = frozenset(route.methods or ())
        #: steps answered here rather than by the route (tests read it)
        self.answered = 0

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] not in self._methods:
            return await self.app(scope, receive, send)
        match = self._path.match(scope["path"])
        if match is None:
            return await self.app(scope, receive, send)
        session_id = match["session_id"]
        session = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                key = bearer_key(value.decode("latin-1"))
                if key is not None:
                    session = scope["app"].state.lfd.sessions.owned(session_id, hash_key(key))
                break
        if (
            session is None
            or session.streaming
            or session.key_hash in scope["app"].state.keys.revoked
        ):  # the route: 401, 404 or 409
            return await self.app(scope, receive, send)
        chunks = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            chunks.append(chunk)
            size += len(chunk)
            more = message.get("more_body", False)
            if size > self.MAX_BODY:
                break
        body = b"".join(chunks)
        if not more:
            try:
                answer = session.handle(body).encode()
            except StepError:
                answer = None
            if answer is not None:
                self.answered += 1
                await send(
                    {
                        "type": "http.response.start",
                        "status": 200,
                        "headers": [
                            (b"content-length", str(len(answer)).encode()),
                            self._CONTENT_TYPE,
                        ],
                    }
                )
                await send({"type": "http.response.body", "body": answer})
                return
        await self.app(scope, _replay(body, more, receive), send)


def _replay(body: bytes, more: bool, receive: Receive) -> Receive:
    """An ASGI ``receive`` that gives ``body`` (already read) first, then the rest."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": more}
        return await receive()

    return replay
