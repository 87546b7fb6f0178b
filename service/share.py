"""Each key's share of the API, and the event loop's priority over everything else.

A correction session is answered on the server's event loop; every REST request of every
key runs on the same two cores (issue 28). Two bounds keep any one key from taking the
cycle's time:

- :class:`KeyShare` (ASGI middleware, inside the edge's timeouts) gives each caller — a
  bearer key, or the client's address when it sends none — at most ``api_concurrency``
  requests in service at once (more wait for a slot in arrival order; beyond
  ``api_queue`` waiting, 429 with ``Retry-After`` at once) and, averaged over time, at
  most ``api_share`` of one server's time: the wall time from a request's admission to
  its last byte is charged to its key, and the charge decays at ``api_share`` seconds per
  second. Up to ``api_burst_s`` of charge is free, so an ordinary client never notices;
  and the share counts only while a correction session is open on this instance (with no
  cycle to protect, one key may have the whole server). A request over its key's share
  *waits* (an ``asyncio`` sleep: no CPU) for as long as its share needs, at most
  ``api_hold_s``, and is then served: the share delays, never refuses, because on a slow
  machine every request is long and a key must not be turned away for its last one.
  Waiting rather than refusing is also what slows a client that loops as fast as the
  server answers: its own loop waits, and costs the server nothing meanwhile.

  Exempt are the per-cycle path (``POST /v1/sessions/{id}/step`` and the messages of a
  session's stream; a stream's *opening* is charged up to its accept) and the no-key
  probes ``/v1/health`` and ``/v1/ready``; the operator page's live feed (``/v1/live``,
  server-sent events) is charged, like a stream's opening, up to its response's start.

- :func:`raise_loop_priority`: the event loop's thread runs at ``loop_nice`` (-10 by
  default, where the process may: root or ``CAP_SYS_NICE``), with ``SCHED_RESET_ON_FORK``
  so the threads and processes it starts (the REST thread pool, job workers, the upload
  validators) start at nice 0 as before. A 1 kHz session's answer then does not wait
  for another process's time slice (the clients of other keys included).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import threading
import time

from service.auth import hash_key
from service.problems import PROBLEM_TYPE

__all__ = ["KeyShare", "raise_loop_priority"]

log = logging.getLogger("service")

#: probes any monitor may poll without a key, never held
_EXEMPT_PATHS = frozenset({"/v1/health", "/v1/ready"})
_STEP_PREFIX, _STEP_SUFFIX = "/v1/sessions/", "/step"
#: long-lived HTTP responses (server-sent events): charged, like a WebSocket stream, up to
#: their start only (a page left open must not hold a slot or a share for its life)
STREAM_PATHS = frozenset({"/v1/live"})
#: callers remembered at most (least recently seen forgotten first: a flood of made-up keys
#: cannot grow the table)
MAX_CALLERS = 4096


class _Caller:
    """One key's account: charge (s of service, decaying), requests in service, a FIFO of
    waiters."""

    __slots__ = ("charge", "stamp", "active", "queue")

    def __init__(self, now: float):
        self.charge = 0.0
        self.stamp = now
        self.active = 0
        self.queue: collections.deque[asyncio.Future] = collections.deque()


class KeyShare:
    """ASGI middleware: a per-key bound on concurrent requests and on the share of time.

    Parameters
    ----------
    app : ASGI app
        The next layer.
    settings : Settings
        ``api_concurrency`` (requests of one key in service at once), ``api_queue``
        (requests of one key waiting for a slot; one more is refused, 429), ``api_share``
        (fraction of wall time, 0 < share <= 1), ``api_burst_s`` (s of charge free
        before a key waits), ``api_hold_s`` (longest wait for the share).
    state : AppState, optional
        Gets ``share`` = this middleware, for the counters in ``/metrics``.
    """

    def __init__(self, app, settings, state=None):
        self.app = app
        #: the app's state: its open sessions decide whether the share applies
        self.state = state
        if state is not None:
            state.share = self  # /metrics reads the counters
        self.concurrency = settings.api_concurrency
        self.share = settings.api_share
        self.burst = settings.api_burst_s
        self.hold = settings.api_hold_s
        self.queue_limit = settings.api_queue
        self.callers: collections.OrderedDict[str, _Caller] = collections.OrderedDict()
        #: requests answered 429 since start (``/metrics``)
        self.refused = 0
        #: requests that waited for their key's turn since start
        self.held = 0

    # -- which requests, whose ---------------------------------------------------------------
    @staticmethod
    def exempt(scope) -> bool:
        """True for the no-key probes and the HTTP step (the per-cycle path)."""
        path = scope["path"]
        if path in _EXEMPT_PATHS:
            return True
        return (
            scope["type"] == "http"
            and scope["method"] == "POST"
            and path.startswith(_STEP_PREFIX)
            and path.endswith(_STEP_SUFFIX)
        )

    @staticmethod
    def caller_of(scope) -> str:
        """The account a request is charged to: its bearer key's hash, else its address."""
        for name, value in scope["headers"]:
            if name == b"authorization":
                return "key:" + hash_key(value.decode("latin-1"))
        client = scope.get("client")
        return "addr:" + (client[0] if client else "?")

    def _account(self, who: str, now: float) -> _Caller:
        caller = self.callers.get(who)
        if caller is None:
            caller = self.callers[who] = _Caller(now)
            while len(self.callers) > MAX_CALLERS:
                oldest, idle = next(iter(self.callers.items()))
                if idle.active or idle.queue:
                    break  # never forget a caller with requests in flight
                del self.callers[oldest]
        else:
            self.callers.move_to_end(who)
            self._decay(caller, now)
        return caller

    def _decay(self, caller: _Caller, now: float) -> None:
        """Let ``caller``'s charge decay at ``api_share`` s a second up to ``now``."""
        caller.charge = max(0.0, caller.charge - (now - caller.stamp) * self.share)
        caller.stamp = now

    # -- admission ---------------------------------------------------------------------------
    def _wait_for_share(self, caller: _Caller, now: float) -> float:
        """Seconds until ``caller``'s charge is back within the burst (0: now)."""
        self._decay(caller, now)
        return max(0.0, (caller.charge - self.burst) / self.share)

    async def _admit(self, caller: _Caller) -> float | None:
        """Wait for a slot, then for the share (at most ``api_hold_s``); the time admitted,
        or None when ``api_queue`` requests of the key wait already (refused at once)."""
        waited = False
        if caller.active >= self.concurrency or caller.queue:
            if len(caller.queue) >= self.queue_limit:
                return None
            waited = True
            turn = asyncio.get_running_loop().create_future()
            caller.queue.append(turn)
            try:
                await turn
            except BaseException:  # the client left while it waited
                if turn.done() and not turn.cancelled():
                    self._release_slot(caller)  # the slot came as it left: pass it on
                else:
                    turn.cancel()
                    with contextlib.suppress(ValueError):
                        caller.queue.remove(turn)
                raise
        else:
            caller.active += 1
        # the slot is ours (a releaser handed it over with ``active`` unchanged). The share
        # delays, never refuses: a slow machine makes every request long, and a key whose
        # last request was slow must not be turned away for it
        pause = self._wait_for_share(caller, time.monotonic()) if self._cycles_running() else 0.0
        if pause > 0:
            waited = True
            try:
                await asyncio.sleep(min(pause, self.hold))
            except BaseException:
                self._release_slot(caller)
                raise
        if waited:
            self.held += 1
        return time.monotonic()

    def _cycles_running(self) -> bool:
        """Whether a correction session is open here (without state: always assumed)."""
        return self.state is None or len(self.state.sessions) > 0

    def _release_slot(self, caller: _Caller) -> None:
        """Hand the slot to the first waiter still waiting, else free it."""
        while caller.queue:
            turn = caller.queue.popleft()
            if not turn.done():
                turn.set_result(None)
                return
        caller.active -= 1

    def _finish(self, caller: _Caller, admitted: float) -> None:
        now = time.monotonic()
        self._decay(caller, now)
        if self._cycles_running():  # time used with no cycle to protect is not counted
            caller.charge += now - admitted
        self._release_slot(caller)

    def retry_after(self, caller: _Caller) -> int:
        """Seconds (whole, >= 1) a refused caller should wait before asking again: its
        share's wait, at least a second."""
        pause = min(self._wait_for_share(caller, time.monotonic()), self.hold)
        return max(1, math.ceil(pause))

    # -- ASGI ----------------------------------------------------------------------------------
    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket") or self.exempt(scope):
            return await self.app(scope, receive, send)
        now = time.monotonic()
        caller = self._account(self.caller_of(scope), now)
        admitted = await self._admit(caller)
        if admitted is None:
            self.refused += 1
            return await self._refuse(scope, receive, send, self.retry_after(caller))
        if scope["type"] == "http" and scope["path"] not in STREAM_PATHS:
            try:
                return await self.app(scope, receive, send)
            finally:
                self._finish(caller, admitted)
        # a stream (or a live feed) is charged up to its accept or response start (or its
        # refusal), not for its life
        finished = False

        async def counted_send(message) -> None:
            nonlocal finished
            if not finished and message["type"] in (
                "http.response.start",
                "websocket.accept",
                "websocket.close",
                "websocket.http.response.start",
            ):
                finished = True
                self._finish(caller, admitted)
            await send(message)

        try:
            return await self.app(scope, receive, counted_send)
        finally:
            if not finished:
                self._finish(caller, admitted)

    async def _refuse(self, scope, receive, send, retry_after: int) -> None:
        detail = (
            f"this key has {self.queue_limit} requests waiting for its share of the API (at "
            f"most {self.concurrency} in service at once); retry in {retry_after} s"
        )
        body = json.dumps(
            {
                "type": PROBLEM_TYPE,
                "title": "Too Many Requests",
                "status": 429,
                "detail": detail,
                "field": "Authorization",
                "retry_after_s": retry_after,
            }
        ).encode()
        headers = [
            (b"content-type", b"application/problem+json"),
            (b"content-length", str(len(body)).encode()),
            (b"retry-after", str(retry_after).encode()),
            (b"connection", b"close"),  # its body, if any, is never read
        ]
        if scope["type"] == "websocket":
            # refuse the handshake with the same answer (ASGI WebSocket denial response)
            if "websocket.http.response" in scope.get("extensions", {}):
                await send(
                    {"type": "websocket.http.response.start", "status": 429, "headers": headers}
                )
                await send({"type": "websocket.http.response.body", "body": body})
            else:
                await send({"type": "websocket.close", "code": 1013, "reason": "try again later"})
            return
        await send({"type": "http.response.start", "status": 429, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def raise_loop_priority(nice: int, realtime: int = 0) -> str:
    """Run the calling thread (the event loop's) above the rest, with ``SCHED_RESET_ON_FORK``
    (the threads and processes it starts begin at nice 0, ``SCHED_OTHER``).

    Parameters
    ----------
    nice : int
        The nice value, -20 .. 19 (0: leave it). Under Linux's autogroups it ranks the
        thread among the server's own threads and children only.
    realtime : int
        0, or a ``SCHED_FIFO`` priority 1 .. 49 (below the kernel's interrupt threads):
        the thread then runs before every ordinary task of the machine when it has work
        (the kernel's real-time throttling still leaves the others 5 %).

    Returns
    -------
    str
        What was done, for the start-up log: ``"nice -10"``, ``"SCHED_FIFO 30"``, or why not
        (no permission: the thread keeps its priority, nothing else changes).
    """
    if (nice == 0 and not realtime) or not hasattr(os, "sched_setscheduler"):
        return "unchanged"
    tid = threading.get_native_id()
    reset = getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        if realtime:
            os.sched_setscheduler(tid, os.SCHED_FIFO | reset, os.sched_param(realtime))
            return f"SCHED_FIFO {realtime}"
        os.sched_setscheduler(tid, os.SCHED_OTHER | reset, os.sched_param(0))
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except OSError as exc:
        wanted = f"SCHED_FIFO {realtime}" if realtime else f"nice {nice}"
        return f"unchanged ({exc.strerror}: {wanted} needs root or CAP_SYS_NICE)"
    return f"nice {os.getpriority(os.PRIO_PROCESS, tid)}"
