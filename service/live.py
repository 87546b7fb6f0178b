"""The operator page's live feed (``GET /v1/live``, docs/api.md): each cell's state, the
running sessions' latest force and correction, and the alarms.

A :class:`LiveHub` task on the event loop looks at the open sessions at :data:`LIVE_HZ`:
the alarms and the cell states are :mod:`service.events`' own (:func:`~service.events.
scan_alarms`, :func:`~service.events.session_state`, :func:`~service.events.idle_state`:
one definition of what *holding* or *faulted* means, with or without ``--mqtt``); the
latest force and correction are read from the newest row of the session's per-cycle log
(or its last answer). The step does no work for the page and never waits for it: the hub
reads what the step left, between cycles, on the same thread.

Each look builds one frame (JSON, shared by every stream) when a stream is open and
something changed; a stream holds only the newest frame, so a client that does not read
costs one frame and the socket's buffer, never a queue that grows.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time

import orjson

from service import events
from service.problems import Problem

__all__ = ["LIVE_HZ", "ALARMS_KEPT", "MAX_CELLS", "LiveHub", "Stream", "known_cells"]

log = logging.getLogger("service.live")

#: how often the hub looks at the sessions and a stream may get a frame (Hz)
LIVE_HZ = 10.0
#: the newest alarm events kept for the page (raised and cleared)
ALARMS_KEPT = 100
#: most cells a frame lists (the cells of open sessions come first)
MAX_CELLS = 200
#: the known cells (calibration profiles' cell names) are read again this often (s)
CELLS_REFRESH_S = 5.0


def _finite(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


class Stream:
    """One open ``/v1/live`` stream: the newest frame for it and a flag that one came."""

    __slots__ = ("key_hash", "frame", "ready")

    def __init__(self, key_hash: str):
        self.key_hash = key_hash
        self.frame: bytes | None = None
        self.ready = asyncio.Event()

    def offer(self, frame: bytes) -> None:
        """Replace the frame not sent yet (if any) by ``frame``: one frame held, at most."""
        self.frame = frame
        self.ready.set()

    def take(self) -> bytes | None:
        """The newest frame (None if none came since the last take)."""
        frame, self.frame = self.frame, None
        self.ready.clear()
        return frame


def known_cells(state) -> list[str]:
    """The cells the database knows (its calibration profiles' cell names), sorted."""
    from sqlalchemy import select

    from service.storage.models import CalibrationRow

    with state.db() as db:
        names = db.scalars(select(CalibrationRow.cell_name).distinct().limit(MAX_CELLS))
        return sorted({n for n in names if n} | {"default"})


class LiveHub:
    """The sessions' live view for the operator page (event-loop thread only).

    Parameters
    ----------
    per_key : int
        Most streams one key may hold open at once (``live_streams_per_key``).
    total : int
        Most streams open at once (``live_streams_max``).
    """

    def __init__(self, per_key: int, total: int):
        self.per_key = per_key
        self.total = total
        self.streams: set[Stream] = set()
        #: :func:`service.events.scan_alarms`' memory (session id → what was seen)
        self.seen: dict = {}
        #: the newest alarm events, each with an ``id`` increasing by one
        self.alarms: collections.deque[dict] = collections.deque(maxlen=ALARMS_KEPT)
        self._alarm_id = 0
        #: cells named by calibration profiles (refreshed while streams are open)
        self.cells: list[str] = ["default"]
        self._last: bytes = b""
        #: frames built since start (a test reads it)
        self.frames = 0
        #: whether the server is stopping (set by whoever runs it: ``serve`` gives uvicorn's
        #: ``should_exit``); the streams then end, so the shut-down need not wait for them
        self.exiting = lambda: False
        #: True once :attr:`exiting` said so: every stream ends
        self.closing = False
        #: scans posted through this server (the page reloads its passes when it moves)
        self.passes = 0

    # -- streams ------------------------------------------------------------------------------
    def open(self, key_hash: str) -> Stream:
        """A new stream for the key ``key_hash``; 429 naming ``Authorization`` when the key
        has :attr:`per_key` open already, 503 when :attr:`total` are open (or the server
        stops)."""
        if self.closing:
            raise Problem(503, "the server is stopping")
        if len(self.streams) >= self.total:
            raise Problem(503, f"{self.total} live streams are open already; try again later")
        mine = sum(1 for s in self.streams if s.key_hash == key_hash)
        if mine >= self.per_key:
            raise Problem(
                429,
                f"this key has {mine} live streams open, its limit is {self.per_key}; "
                "close a page first",
                "Authorization",
            )
        stream = Stream(key_hash)
        self.streams.add(stream)
        return stream

    def close(self, stream: Stream) -> None:
        """Forget ``stream`` (its client left)."""
        self.streams.discard(stream)

    def note_pass(self) -> None:
        """A pass's scan was stored (any thread: one integer written)."""
        self.passes += 1

    # -- the look -----------------------------------------------------------------------------
    def look(self, sessions, now: float) -> None:
        """One look at the open ``sessions``: new alarms kept, and a frame offered to every
        stream when something changed since the last one (O(sessions), no allocation per
        cycle of any session)."""
        for event in events.scan_alarms(self.seen, sessions, now):
            if isinstance(event, events.AlarmEvent):
                self._alarm_id += 1
                self.alarms.append({"id": self._alarm_id, **event.model_dump(exclude={"event_id"})})
        if not self.streams:
            self._last = b""
            return
        frame = self.frame(sessions)
        if frame == self._last:
            return  # nothing moved: the stream's keep-alive says it is still there
        self._last = frame
        for stream in self.streams:
            stream.offer(frame)

    def frame(self, sessions) -> bytes:
        """The page's view now (JSON bytes): ``cells`` (each cell's state as the MQTT
        ``state`` event gives it, plus its open sessions' ids), ``sessions`` (each open
        session's latest sample), ``alarms`` (the newest :data:`ALARMS_KEPT`) and
        ``passes`` (a count of scans posted: the pass list changed when it moves)."""
        self.frames += 1
        cells: dict[str, dict] = {}
        live = []
        for s in sessions:
            if not s.open:
                continue
            entry = self.seen.get(s.id)
            state = events.session_state(s, entry.active if entry is not None else ())
            doc = state.model_dump(exclude={"event_id", "site", "time"})
            cell = cells.get(s.cell)
            # the cell's state: its newest session's (as the retained MQTT state)
            doc["sessions"] = (cell["sessions"] if cell else []) + [s.id]
            cells[s.cell] = doc
            live.append(_sample(s, doc["state"]))
        for name in self.cells:
            if len(cells) >= MAX_CELLS:
                break
            if name not in cells:
                doc = events.idle_state(name).model_dump(exclude={"event_id", "site", "time"})
                doc["sessions"] = []
                cells[name] = doc
        return orjson.dumps(
            {
                "type": "live",
                "hz": LIVE_HZ,
                "passes": self.passes,
                "cells": sorted(cells.values(), key=lambda c: c["cell"]),
                "sessions": live,
                "alarms": list(self.alarms),
            }
        )

    async def run(self, state) -> None:
        """Look at :data:`LIVE_HZ` for the service's life (a task of the event loop); the
        known cells are read in a thread every :data:`CELLS_REFRESH_S` while streams are
        open."""
        from starlette.concurrency import run_in_threadpool

        failing = False
        refreshed = -math.inf
        while True:
            await asyncio.sleep(1.0 / LIVE_HZ)
            try:
                if not self.closing and self.exiting():
                    self.closing = True
                    for stream in self.streams:
                        stream.ready.set()
                revoked = state.keys.revoked
                for stream in self.streams:  # a revoked key's streams end now
                    if stream.key_hash in revoked:
                        stream.ready.set()
                now = time.monotonic()
                if self.streams and now - refreshed >= CELLS_REFRESH_S:
                    refreshed = now
                    self.cells = await run_in_threadpool(known_cells, state)
                self.look(list(state.sessions.sessions.values()), time.monotonic())
                failing = False
            except Exception:  # the database away: the view goes on, said once
                if not failing:
                    log.exception("live view")
                failing = True


def _sample(s, state: str) -> dict:
    """A session's latest values: from the newest row of its per-cycle log (t, y, forces
    and correction of one cycle), else its last answer (a skill session, or a log full)."""
    doc: dict = {
        "id": s.id,
        "cell": s.cell,
        "state": state,
        "policy": s.info.get("policy"),
        "model_id": s.info.get("model_id"),
        "cycles": s.cycles,
        "t": _finite(s.t_last),
    }
    slog = s.log
    if slog is not None and slog.n and not slog.dropped:
        row = slog.rows[slog.n - 1]  # seq, t, y, fn, ft, dz, dv, dx, flags, answer µs
        doc.update(
            t=_finite(row[1]),
            y=_finite(row[2]),
            fn=_finite(row[3]),
            ft=_finite(row[4]),
            dz=_finite(row[5]),
            dv=_finite(row[6]),
            dx=_finite(row[7]),
        )
    elif s.info.get("policy") == "skill":
        p, dc = s.last[0], s.last[1]
        doc.update(p=_finite(p), dc=_finite(dc))
    else:
        doc.update(dz=_finite(s.last[0]), dv=_finite(s.last[1]), dx=_finite(s.last[2]))
    return doc
