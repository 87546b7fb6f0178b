"""The app ``lfd-deburr serve`` listens with from its first moment (docs/deploy.md).

The service's imports (FastAPI, SQLAlchemy, Pydantic's schemas), its
migrations and its job recovery take seconds; a server that listens only once they are done
cannot say what it is doing, and does them one after another. :class:`Boot` is the ASGI app
uvicorn starts with: it completes uvicorn's start-up at once (the port is bound), builds the
real app in a thread — the migrations in a second thread meanwhile (a PostgreSQL server's
round trips overlap the imports) — then runs the real app's lifespan (``service.app``:
recovery, the job pools, the sweepers). Until that is done every request is answered by
Boot itself: ``/v1/health`` and ``/v1/ready`` 503 ``degraded`` with ``reason: "starting:
<what is still being done>"``, any other request 503 problem+json (``Retry-After: 1``), a
WebSocket closed with 1013 (try again later). Once the real app has started, Boot hands the
server's new connections to it directly (no extra call per request) and the requests of
the connections it already had through itself.

``/v1/ready`` is 200 from then on: the database is migrated, the server's own imports are
done (a session opens without loading a library), and the job pools accept jobs; their
workers may still be importing their libraries at the lowest CPU priority, and the server
the model code a session on a model needs (scikit-learn; ``warming`` in the ready body
while they do, see :mod:`service.routers.health`): a job submitted meanwhile runs as soon
as a worker is up, a session on a model opens once the model code is in.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # uvicorn is imported by the command that runs the server, not here
    import uvicorn

__all__ = ["Boot"]

log = logging.getLogger("service")


class Boot:
    """An ASGI app that builds ``build()`` (the real app) after the server listens.

    Parameters
    ----------
    build : callable
        Returns the real ASGI app (FastAPI, with its lifespan); run in a thread.
    prepare : callable, optional
        Run in a thread of its own beside ``build`` (the migrations); ``build``'s app starts
        only once it is done; what it returns is given to ``on_ready``.
    database : str
        The dialect named in the health body while starting (``sqlite``, ``postgresql``).
    on_ready : callable, optional
        Called with ``prepare``'s result once the real app has started (e.g. print the admin
        key file).
    """

    def __init__(self, build, prepare=None, database: str = "", on_ready=None):
        self.build, self.prepare, self.on_ready = build, prepare, on_ready
        self.database = database
        self.app = None  # the real app, once started
        self.step = "importing the service"
        self.failed: str | None = None
        self.t0 = time.monotonic()
        #: its config's app is swapped once started
        self.server: uvicorn.Server | None = None
        self._inner: tuple | None = None  # (task, to_app queue, from_app queue)

    # -- the ASGI entry ----------------------------------------------------------------------
    async def __call__(self, scope, receive, send):
        app = self.app
        if app is not None:
            return await app(scope, receive, send)
        kind = scope["type"]
        if kind == "lifespan":
            return await self._lifespan(receive, send)
        if kind == "websocket":
            await receive()  # websocket.connect (a close before the accept would be a 403)
            await send({"type": "websocket.accept"})
            await send({"type": "websocket.close", "code": 1013, "reason": "starting"})
            return
        if kind == "http":
            while (await receive()).get("more_body"):
                pass
            await self._starting(scope, send)

    def reason(self) -> str:
        if self.failed:
            return f"start-up failed: {self.failed}"[:300]
        return f"starting: {self.step} ({time.monotonic() - self.t0:.1f} s)"

    async def _starting(self, scope, send):
        from lfd_deburr import __version__

        path = scope.get("path", "")
        if path in ("/v1/health", "/v1/ready"):
            body = {
                "status": "degraded",
                "version": __version__,
                "database": self.database,
                "sessions": 0,
                "reason": self.reason(),
            }
            ctype = b"application/json"
        else:
            body = {
                "type": "about:blank",
                "title": "Service Unavailable",
                "status": 503,
                "detail": f"the service is {self.reason()}; retry shortly (GET /v1/ready)",
            }
            ctype = b"application/problem+json"
        await send(
            {
                "type": "http.response.start",
                "status": 503,
                "headers": [
                    (b"content-type", ctype),
                    (b"retry-after", b"1"),
                    (b"cache-control", b"no-store"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": json.dumps(body).encode()})

    # -- start-up and shut-down --------------------------------------------------------------
    async def _lifespan(self, receive, send):
        message = await receive()
        assert message["type"] == "lifespan.startup"
        await send({"type": "lifespan.startup.complete"})  # uvicorn binds the port now
        boot = asyncio.create_task(self._boot())
        message = await receive()  # lifespan.shutdown
        if not boot.done():
            boot.cancel()
        try:
            await boot
        except BaseException:  # noqa: BLE001  (cancelled, or failed: reported already)
            pass
        if self._inner is not None:
            task, to_app, from_app = self._inner
            await to_app.put({"type": "lifespan.shutdown"})
            await from_app.get()
            await task
        await send({"type": "lifespan.shutdown.complete"})

    async def _boot(self):
        loop = asyncio.get_running_loop()
        prepared = None
        try:
            prepare = (
                loop.run_in_executor(None, _named(self.prepare, "lfd-prepare"))
                if self.prepare
                else None
            )
            app = await loop.run_in_executor(None, _named(self.build, "lfd-build"))
            if prepare is not None:
                self.step = "migrating the database"
                prepared = await prepare
            self.step = "recovering jobs, starting the job pools"
            to_app, from_app = asyncio.Queue(), asyncio.Queue()
            scope = {"type": "lifespan", "asgi": {"version": "3.0", "spec_version": "2.0"}}
            scope["state"] = {}
            task = asyncio.create_task(app(scope, to_app.get, from_app.put))
            self._inner = (task, to_app, from_app)
            await to_app.put({"type": "lifespan.startup"})
            answer = await from_app.get()
            if answer["type"] != "lifespan.startup.complete":
                self._inner = None
                raise RuntimeError(answer.get("message") or "the app's start-up failed")
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.failed = f"{type(exc).__name__}: {exc}"
            log.exception("start-up failed")
            if self.server is not None:
                self.server.should_exit = True
            raise
        self.app = app
        self._hand_over(app)
        log.info("ready in %.2f s", time.monotonic() - self.t0)
        if self.on_ready is not None:
            self.on_ready(prepared)

    def _hand_over(self, app) -> None:
        """New connections straight to ``app``: uvicorn's connections call the app its
        config loaded (``config.loaded_app``, maybe wrapped in uvicorn's own middleware)."""
        config = getattr(self.server, "config", None)
        holder, attr = config, "loaded_app"
        for _ in range(8):  # uvicorn's wrappers keep the app they wrap in ``.app``
            inner = getattr(holder, attr, None)
            if inner is None:
                return
            if inner is self:
                setattr(holder, attr, app)
                return
            holder, attr = inner, "app"


def _named(fn, name: str):
    def run():
        threading.current_thread().name = name
        return fn()

    return run
