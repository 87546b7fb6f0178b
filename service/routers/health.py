"""``GET /v1/health``: liveness, version and whether the database answers (no auth)."""

from __future__ import annotations

import asyncio
import os
import time

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool

from lfd_deburr import __version__
from service.bodies import BoundedJSONRoute
from service.schemas import Health

router = APIRouter(tags=["health"], route_class=BoundedJSONRoute)

#: longest wait for the database's answer (s); longer is an outage for a 1 kHz service
DB_TIMEOUT_S = 2.0
#: a check's answer is reused this long (s): a tight polling loop costs one query a second
CACHE_S = 1.0


def _check_database(state) -> str | None:
    """None if the database answers ``SELECT 1``, else why not (text for people)."""
    url = state.engine.url
    if url.get_backend_name() == "sqlite" and url.database not in (None, "", ":memory:"):
        # an open SQLite connection keeps answering from a deleted file: what it writes
        # then is lost, so a missing file is an outage too
        if not os.path.isfile(url.database):
            return f"the database file {os.path.basename(url.database)} is missing"
    try:
        with state.engine.connect() as connection:
            connection.execute(text("SELECT 1")).scalar_one()
    except Exception as exc:  # any failure to answer is the reason
        first = (str(exc).strip().splitlines() or [""])[0]
        return f"the database does not answer: {type(exc).__name__}: {first}"[:300]
    return None


class _Probe:
    """One database check at a time, its answer shared for :data:`CACHE_S`."""

    def __init__(self):
        self.lock = asyncio.Lock()
        self.at = -1e9
        self.reason: str | None = None

    async def reason_for(self, state) -> str | None:
        async with self.lock:
            if time.monotonic() - self.at > CACHE_S:
                try:
                    self.reason = await asyncio.wait_for(
                        run_in_threadpool(_check_database, state), DB_TIMEOUT_S
                    )
                except TimeoutError:
                    self.reason = f"the database did not answer within {DB_TIMEOUT_S:g} s"
                self.at = time.monotonic()
            return self.reason


@router.get(
    "/v1/health",
    response_model=Health,
    summary="Service status and version",
    responses={
        503: {"model": Health, "description": "degraded: the database does not answer (see reason)"}
    },
)
async def health(request: Request):
    """``ok`` (200) while the service and its database answer; ``degraded`` (503) with the
    reason when the database does not. No key needed."""
    return await _answer(request, starting=False)


@router.get(
    "/v1/ready",
    response_model=Health,
    summary="Readiness: started and the database answers",
    responses={503: {"model": Health, "description": "not ready yet, or the database is away"}},
)
async def ready(request: Request):
    """``ok`` (200) once start-up is done and the database answers: migrated, the server's
    imports done (a session opens at once), jobs recovered and the job pools accepting
    jobs (``warming`` names what still warms up meanwhile: ``job workers`` while they
    import their libraries, a job submitted then runs as soon as one is up; ``model code``
    while the server imports what a session on a model needs (scikit-learn), such a
    session opens once it is done, about a second on a quiet machine, and a session without
    a model at once). 503 with the
    reason otherwise (``starting: <what it is doing>``). For an orchestrator's readiness
    probe (send traffic only when 200); ``/v1/health`` is the liveness probe. No key."""
    state = request.app.state.lfd
    return await _answer(request, starting=not getattr(state, "ready", True), ready_probe=True)


async def _answer(request: Request, starting: bool, ready_probe: bool = False):
    """The health body: 200 ``ok``, or 503 ``degraded`` with the reason (``starting``, or
    the database probe's)."""
    state = request.app.state.lfd
    reason = f"starting: {getattr(state, 'step', 'starting')}" if starting else None
    if reason is None:
        probe = getattr(request.app.state, "health_probe", None)
        if probe is None:
            probe = request.app.state.health_probe = _Probe()
        reason = await probe.reason_for(state)
    body = Health(
        status="degraded" if reason else "ok",
        version=__version__,
        database=state.engine.dialect.name,
        sessions=len(state.sessions),
        reason=reason,
        mqtt=None if getattr(state, "events", None) is None else state.events.status(),
        warming=list(getattr(state, "warming", ())) if ready_probe else None,
    )
    if reason:
        return JSONResponse(body.model_dump(mode="json"), status_code=503)
    return body


@router.get("/metrics", include_in_schema=False)
async def metrics(request: Request):
    """Prometheus metrics (text exposition format): see :mod:`service.metrics`. No key."""
    from fastapi.responses import Response

    state = request.app.state.lfd
    body = await run_in_threadpool(state.metrics.collect, state)
    return Response(body, media_type="text/plain; version=0.0.4; charset=utf-8")
