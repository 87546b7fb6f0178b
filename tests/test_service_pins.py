"""Pins of the two third-party internals the service reads, each wrapped in one place.

- :func:`service.fastlane.asgi_channel`: Starlette's ``WebSocket`` keeps the ASGI
  ``receive``/``send`` it was built with (``_receive``/``_send``, no public accessor). The
  stream loop uses them per message and the ``WebSocket`` methods around them.
- :func:`service.jobs.pool_workers`: CPython's ``ProcessPoolExecutor`` keeps its worker
  processes in ``_processes`` (pid → ``multiprocessing.Process``, None once shut down);
  the job pool lists, kills and joins its workers through it.

If a new Starlette or Python changes either, these fail before the service misbehaves.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

from starlette.websockets import WebSocket, WebSocketState

from service.fastlane import asgi_channel
from service.jobs import pool_workers


def test_asgi_channel_is_the_servers_own_and_the_websocket_stays_usable():
    inbox: asyncio.Queue = asyncio.Queue()
    sent: list[dict] = []

    async def receive():
        return await inbox.get()

    async def send(message):
        sent.append(message)

    async def session():
        ws = WebSocket({"type": "websocket", "path": "/", "headers": []}, receive, send)
        raw_receive, raw_send = asgi_channel(ws)
        assert raw_receive is receive and raw_send is send
        await inbox.put({"type": "websocket.connect"})
        await ws.accept()
        # the per-cycle loop: raw messages both ways
        await inbox.put({"type": "websocket.receive", "text": "step"})
        assert (await raw_receive())["text"] == "step"
        await raw_send({"type": "websocket.send", "text": "answer"})
        # ... and Starlette's own methods still work after it (errors, close)
        assert ws.application_state is WebSocketState.CONNECTED
        await inbox.put({"type": "websocket.receive", "text": "next"})
        assert await ws.receive_text() == "next"
        await ws.send_text("error")
        await ws.close(code=4404)
        assert ws.application_state is WebSocketState.DISCONNECTED

    asyncio.run(session())
    assert [m["type"] for m in sent] == [
        "websocket.accept",
        "websocket.send",
        "websocket.send",
        "websocket.close",
    ]
    assert sent[1]["text"] == "answer" and sent[3]["code"] == 4404


def test_pool_workers_are_the_executors_live_processes():
    assert pool_workers(None) == []
    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    try:
        pid = pool.submit(os.getpid).result(timeout=60)
        workers = pool_workers(pool)
        assert [p.pid for p in workers] == [pid]
        assert all(isinstance(p, multiprocessing.process.BaseProcess) for p in workers)
        assert workers[0].is_alive()
    finally:
        pool.shutdown(wait=True)
    assert pool_workers(pool) == []  # shut down: no workers listed
    assert not workers[0].is_alive()
