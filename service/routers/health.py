"""``GET /v1/health``: liveness and version (no auth)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from lfd_deburr import __version__
from service.schemas import Health

router = APIRouter(tags=["health"])


@router.get("/v1/health", response_model=Health, summary="Service status and version")
async def health(request: Request) -> Health:
    """Always answers while the service runs; no key needed."""
    state = request.app.state.lfd
    return Health(status="ok", version=__version__, database=state.engine.dialect.name,
                  sessions=len(state.sessions))
