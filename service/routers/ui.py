"""The operator page (``GET /ui``) and its live feed (``GET /v1/live``, server-sent events)
and pass list (``GET /v1/live/passes``); docs/api.md, "The operator page".

The page is static (HTML, JS and CSS shipped in ``service/static/ui``, nothing from a
CDN); the operator types a key, which the page keeps in ``sessionStorage`` and sends as
``Authorization: Bearer`` on every request, the live stream's included (read with
``fetch``: ``EventSource`` cannot send the header).
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, StreamingResponse
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from service.auth import Principal, require
from service.live import known_cells
from service.problems import Problem
from service.routers._common import iso
from service.schemas import PROBLEM_RESPONSES
from service.storage.models import SessionRow

__all__ = ["router", "STATIC", "UI_ASSETS", "KEEPALIVE_S"]

router = APIRouter(responses=PROBLEM_RESPONSES)

#: the page's files (package data)
STATIC = Path(__file__).resolve().parents[1] / "static" / "ui"
#: where the page's script and style are served from
UI_ASSETS = "/ui/assets"
#: a stream with nothing new sends an SSE comment this often (s): proxies keep it open,
#: and a client gone is noticed
KEEPALIVE_S = 15.0
#: the roles that read the live view (every cell's sessions)
LIVE_ROLES = ("engineer",)

_END_REVOKED = b'event: end\ndata: {"reason": "key revoked"}\n\n'
_END_STOPPING = b'event: end\ndata: {"reason": "server stopping"}\n\n'
_SSE_HEADERS = {
    "Cache-Control": "no-store",
    "X-Accel-Buffering": "no",  # a reverse proxy must pass the frames on at once
}


@router.get("/ui", include_in_schema=False)
async def page() -> FileResponse:
    """The operator page (static; the data it shows needs a key)."""
    return FileResponse(STATIC / "index.html", media_type="text/html; charset=utf-8")


#: the page's script and style: name → media type (nothing else is served from there)
ASSETS = {"ui.js": "text/javascript; charset=utf-8", "ui.css": "text/css; charset=utf-8"}


@router.get(UI_ASSETS + "/{name}", include_in_schema=False)
async def asset(name: str) -> FileResponse:
    """The page's script or style; 404 for any other name."""
    media = ASSETS.get(name)
    if media is None:
        raise Problem(404, f"no asset {name!r}", "name")
    return FileResponse(STATIC / name, media_type=media, headers={"Cache-Control": "no-cache"})


@router.get(
    "/v1/live",
    tags=["live"],
    summary="The cells' live state, traces and alarms (server-sent events, ≤ 10 Hz)",
    response_class=StreamingResponse,
    responses={
        200: {
            # one server-sent event (what an SSE client reads): a JSON frame in ``data``
            "content": {
                "text/event-stream": {
                    "schema": {
                        "type": "object",
                        "properties": {
                            "event": {"type": "string", "enum": ["message", "end"]},
                            "data": {"type": "string", "description": "a JSON frame"},
                            "retry": {"type": "integer", "minimum": 0},
                        },
                    }
                }
            },
            "description": "``data:`` lines of JSON frames {type: 'live', cells, sessions, "
            "alarms} at most 10 a second, each sent when something changed; an SSE "
            "comment every 15 s otherwise; a last ``event: end`` frame {reason} when the "
            "key is revoked or the server stops",
        }
    },
)
async def live(request: Request, who: Principal = Depends(require(*LIVE_ROLES))):
    """Each cell's state (idle, running, holding, faulted: the MQTT ``state`` event's),
    every open session's latest force (N) and correction (mm, deg), and the newest
    alarms. 429 when the key has ``live_streams_per_key`` streams open already."""
    state = request.app.state.lfd
    hub = state.live
    stream = hub.open(who.key_hash)
    try:
        hub.cells = await run_in_threadpool(known_cells, state)
    except BaseException:
        hub.close(stream)
        raise
    stream.offer(hub.frame(list(state.sessions.sessions.values())))
    revoked = state.keys.revoked

    async def frames():
        try:
            yield b"retry: 2000\n\n"
            while True:
                if not stream.ready.is_set():
                    try:
                        await asyncio.wait_for(stream.ready.wait(), KEEPALIVE_S)
                    except TimeoutError:
                        pass
                frame = stream.take()
                if who.key_hash in revoked:  # a set lookup: the key's end ends the stream
                    yield _END_REVOKED
                    return
                if hub.closing:
                    yield _END_STOPPING
                    return
                yield b": keep-alive\n\n" if frame is None else b"data: " + frame + b"\n\n"
        finally:
            hub.close(stream)

    return StreamingResponse(frames(), media_type="text/event-stream", headers=_SSE_HEADERS)


@router.get("/v1/live/passes", tags=["live"], summary="Recent passes and their results")
def passes(
    request: Request,
    limit: int = Query(100, ge=1, le=500, description="passes (newest first, count)"),
    who: Principal = Depends(require(*LIVE_ROLES)),
) -> dict:
    """Closed sessions whose post-pass scan was posted, newest first: their cell, policy,
    model, and the scan's error figures (``pass_result``: points, mean_mm, rms_mm,
    max_abs_mm, tolerance_mm, verdict; mm). The page plots rms_mm against the pass."""
    state = request.app.state.lfd
    with state.db() as db:
        rows = list(
            db.scalars(
                select(SessionRow)
                .where(SessionRow.derived_dataset_id.is_not(None))
                .order_by(SessionRow.closed.desc(), SessionRow.id.desc())
                .limit(limit)
            )
        )
    out = []
    for row in rows:
        summary = row.summary or {}
        out.append(
            {
                "session_id": row.id,
                "cell": (row.settings or {}).get("cell") or summary.get("cell") or "default",
                "policy": row.policy,
                "model_id": row.model_id,
                "closed": iso(row.closed) or None,
                "cycles": row.cycles,
                "dataset_id": row.derived_dataset_id,
                "result": summary.get("pass_result"),
            }
        )
    return {"passes": out}


def install(app) -> None:
    """Add the page, its assets (``/ui/assets/…``) and the live routes to ``app``."""
    app.include_router(router)
