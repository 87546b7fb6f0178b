"""The FastAPI application factory (DESIGN §7).

    from service.app import create_app
    from service.settings import Settings
    app = create_app(Settings(data_dir="lfd-data"))

Start-up (the lifespan): migrate the database, register the bootstrap admin key, clean the
blob store's temporary files, fail jobs a dead server left running, pin the server to
``event_loop_cpus`` if set, start the job pool's workers (their heavy imports done before the
first session), and start the idle-session and stale-job sweepers. Shut-down stops them.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from lfd_deburr import __version__
from service.auth import KeyRing, bootstrap_admin
from service.problems import install as install_problems
from service.settings import Settings
from service.storage import BlobStore, make_engine, make_sessionmaker, migrate

__all__ = ["create_app", "AppState"]

log = logging.getLogger("service")


@dataclass
class AppState:
    """Everything the routers share (``app.state.lfd``)."""

    settings: Settings
    engine: object
    db: object
    blobs: BlobStore
    keys: KeyRing
    sessions: object
    jobs: object
    models: dict = field(default_factory=dict)
    admin_key_file: Path | None = None


def create_app(settings: Settings) -> FastAPI:
    """Build the app for ``settings`` (nothing starts until the lifespan runs).

    Parameters
    ----------
    settings : Settings
        Data directory, database URL, limits.

    Returns
    -------
    FastAPI
    """
    from service.jobs import JobPool
    from service.sessions import SessionRegistry

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.url)
    db = make_sessionmaker(engine)
    state = AppState(settings=settings, engine=engine, db=db, blobs=BlobStore(settings.blob_dir),
                     keys=KeyRing(db), sessions=SessionRegistry(settings.session_idle_s,
                                                               settings.max_sessions,
                                                               settings.max_sessions_per_key),
                     jobs=JobPool(settings))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        await run_in_threadpool(_start, state)
        # Everything loaded so far (NumPy, scikit-learn, SQLAlchemy, ...) lives for the
        # server's life: move it out of the collector's reach so a full collection during
        # a 1 kHz session scans only what the requests allocate (shorter p99 pauses).
        gc.collect()
        gc.freeze()
        sweepers = [asyncio.create_task(_sweep(state)), asyncio.create_task(_sweep_jobs(state))]
        try:
            yield
        finally:
            for sweeper in sweepers:
                sweeper.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sweeper
            await state.sessions.close_all(state, "server stopped")
            await run_in_threadpool(state.jobs.stop)
            engine.dispose()

    app = FastAPI(
        title="lfd-deburr",
        version=__version__,
        summary="Learning-from-demonstration trajectory compensation for robotic deburring",
        description="Datasets, training, per-cycle correction sessions and form-error reports. "
                    "Units: mm, deg, N, N·m, s. Errors are RFC 9457 problem+json.",
        lifespan=lifespan,
    )
    from service.edge import RequestEdge
    from service.routers.sessions import StepFastLane

    app.add_middleware(StepFastLane)
    # added last, so it runs first: body limits and upload auth before anything reads a body
    app.add_middleware(RequestEdge, settings=settings)
    app.state.lfd = state
    app.state.db = db
    app.state.keys = state.keys
    install_problems(app)

    from service.routers import calibrations, datasets, health, models, reports, sessions

    for module in (health, datasets, models, sessions, reports, calibrations):
        app.include_router(module.router)
    return app


def _start(state: AppState) -> None:
    migrate(state.engine)
    state.admin_key_file = bootstrap_admin(state.db, state.settings.admin_key,
                                           state.settings.admin_key_file)
    n = state.blobs.clean_temp()
    scratch = state.settings.scratch_dir
    if scratch.exists():
        shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True, exist_ok=True)
    if n:
        log.warning("removed %d partial blob(s) left by a crash", n)
    from service.sessions import mark_lost_sessions

    mark_lost_sessions(state)
    if state.settings.event_loop_cpus:
        from service.jobs import pin_threads

        pin_threads(state.settings.event_loop_cpus)
    if state.settings.job_warm_up:
        state.jobs.warm_up()
    state.jobs.start(state)


async def _sweep_jobs(state: AppState) -> None:
    """Fail running jobs whose worker stopped beating (see :meth:`service.jobs.JobPool.sweep`)."""
    period = max(0.2, min(10.0, state.settings.job_lease_s / 4))
    failing = False
    while True:
        await asyncio.sleep(period)
        try:
            await run_in_threadpool(state.jobs.sweep, state)
            failing = False
        except Exception:  # e.g. the database is away: say so once, keep trying
            if not failing:
                log.exception("job sweeper")
            failing = True


async def _sweep(state: AppState) -> None:
    period = max(0.05, min(5.0, state.settings.session_idle_s / 4))
    while True:
        await asyncio.sleep(period)
        try:
            await state.sessions.expire(state)
        except Exception:  # the sweeper must keep running
            log.exception("session sweeper")
