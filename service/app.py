"""The FastAPI application factory (docs/design.md §7).

    from service.app import create_app
    from service.settings import Settings
    app = create_app(Settings(data_dir="lfd-data"))

Start-up (the lifespan): start the job pools' workers warming (in the background: they
import their libraries at the lowest CPU priority while the rest goes on, and ``/v1/ready``
does not wait for them), migrate the database, register the bootstrap admin key, clean the
blob store's temporary files, fail jobs a dead server left running, pin the server to
``event_loop_cpus`` if set, recover the jobs, and start the idle-session and stale-job
sweepers; once ready, import the model code (scikit-learn, SciPy) in a thread, named in
``/v1/ready``'s ``warming`` until done. Shut-down stops them. ``lfd-deburr serve`` listens before all this
(:mod:`service.boot`).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import shutil
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from lfd_deburr import __version__
from service.auth import KeyRing, bootstrap_admin
from service.problems import install as install_problems
from service.settings import Settings
from service.share import raise_loop_priority
from service.storage import BlobStore, make_engine, make_sessionmaker, migrate
from service.storage.blobs import open_blob_store

if TYPE_CHECKING:  # the types only: these modules load when the app is built
    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session, sessionmaker

    from service.events import Publisher
    from service.jobs import JobPool
    from service.live import LiveHub
    from service.metrics import Metrics
    from service.opcua import CellServer
    from service.sessions import SessionRegistry
    from service.share import KeyShare

__all__ = ["create_app", "AppState"]

log = logging.getLogger("service")


@dataclass
class AppState:
    """Everything the routers share (``app.state.lfd``)."""

    settings: Settings
    engine: Engine
    db: sessionmaker[Session]
    blobs: BlobStore
    keys: KeyRing
    sessions: SessionRegistry
    jobs: JobPool
    models: dict = field(default_factory=dict)
    #: each key's share of the API (:class:`service.share.KeyShare`, set when it is built)
    share: KeyShare | None = None
    admin_key_file: Path | None = None
    #: Prometheus metrics (``GET /metrics``)
    metrics: Metrics | None = None
    #: True once start-up is done (``GET /v1/ready``)
    ready: bool = False
    #: what start-up is doing now (the 503 reason of ``GET /v1/ready`` meanwhile)
    step: str = "starting"
    #: what still warms once ready (``GET /v1/ready``'s ``warming``): the job workers
    #: (``job workers``) and the model code (``model code``)
    warming: list = field(default_factory=list)
    #: the MQTT publisher (:class:`service.events.Publisher`) when ``--mqtt`` is given
    events: Publisher | None = None
    #: each cell's last pass (cell's topic level → :func:`service.opcua.remember_pass`'s)
    last_passes: dict = field(default_factory=dict)
    #: the OPC UA server (:class:`service.opcua.CellServer`) when ``--opcua`` is given
    opcua: CellServer | None = None
    #: the operator page's live view (:class:`service.live.LiveHub`)
    live: LiveHub | None = None


def _app_state(settings: Settings) -> AppState:
    """The app's state for ``settings``: database, blobs, keys, sessions, jobs, metrics and
    the operator page's hub (the data directory made if missing)."""
    from service.live import LiveHub
    from service.metrics import Metrics
    from service.sessions import SessionRegistry

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.url)
    db = make_sessionmaker(engine)
    return AppState(
        settings=settings,
        engine=engine,
        db=db,
        blobs=open_blob_store(settings),
        keys=KeyRing(db),
        sessions=SessionRegistry(
            settings.session_idle_s, settings.max_sessions, settings.max_sessions_per_key
        ),
        jobs=make_jobs(settings),
        metrics=Metrics(),
        live=LiveHub(settings.live_streams_per_key, settings.live_streams_max),
    )


def _lifespan(state: AppState):
    """The app's lifespan: start-up (the event loop's priority, the jobs, OPC UA, the
    sweepers and MQTT), then on shut-down everything stopped in order."""
    settings, engine = state.settings, state.engine

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        # The sessions' cycles and the REST handlers' threads share one interpreter: a
        # thread holding the GIL keeps the event loop waiting up to the switch interval
        # (5 ms by default, five 1 kHz cycles). A shorter one bounds that wait.
        switch = sys.getswitchinterval()
        sys.setswitchinterval(settings.gil_switch_s)
        # this is the event loop's thread: the sessions' answers before other work
        priority = raise_loop_priority(settings.loop_nice, settings.loop_realtime)
        (log.warning if "needs" in priority else log.info)("event loop thread: %s", priority)
        await run_in_threadpool(_start, state)
        opcua = None
        if settings.opcua_url:  # the cells on OPC UA (service/opcua.py): its own thread
            from service.opcua import CellServer

            state.step = "starting the OPC UA server"
            opcua = CellServer(state, asyncio.get_running_loop())
            # before the freeze below: its address space lives for the server's life too
            await run_in_threadpool(opcua.start)
            state.opcua = opcua
        # Everything loaded so far (NumPy, scikit-learn, SQLAlchemy, ...) lives for the
        # server's life: move it out of the collector's reach so a full collection during
        # a 1 kHz session scans only what the requests allocate (shorter p99 pauses).
        gc.collect()
        gc.freeze()
        _start_model_warm_up(state)  # listed in ``warming`` before ready says 200
        state.ready = True
        state.step = "ready"
        sweepers = [asyncio.create_task(_sweep(state)), asyncio.create_task(_sweep_jobs(state))]
        if state.live is not None:  # the operator page's view (service/live.py): off the
            sweepers.append(asyncio.create_task(state.live.run(state)))  # step path
        publisher = None
        if settings.mqtt_url:  # the plant-floor events (service/events.py): off the step path
            from service import events

            publisher = events.Publisher(settings, engine)
            publisher.start()
            state.events = publisher
            sweepers.append(asyncio.create_task(events.watch(state)))
        try:
            yield
        finally:
            if opcua is not None:
                await run_in_threadpool(opcua.stop)
            for sweeper in sweepers:
                sweeper.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sweeper
            await state.sessions.close_all(state, "server stopped")
            if publisher is not None:  # what the close wrote goes out if the broker is there
                await run_in_threadpool(publisher.stop)
            await run_in_threadpool(state.jobs.stop)
            engine.dispose()
            sys.setswitchinterval(switch)

    return lifespan


def _add_middleware(app: FastAPI, state: AppState) -> None:
    """The app's middleware, innermost first: the step fast lane, request ids (JSON logs),
    each key's share, the edge's limits, the server's conditions as problems."""
    from service.edge import RequestEdge
    from service.fastlane import StepFastLane, route_of
    from service.routers.sessions import router as session_router
    from service.routers.sessions import step

    settings = state.settings
    if settings.step_fast_lane:
        app.add_middleware(StepFastLane, route=route_of(session_router, step))
    if settings.json_logs:  # request/session ids in every log line of a request
        from service.logs import RequestIds

        app.add_middleware(RequestIds)
    from service.share import KeyShare

    # each key's share of the server (per-cycle exempt), inside the edge: a request waiting
    # for its turn is still under the edge's body and header timeouts
    app.add_middleware(KeyShare, settings=settings, state=state)
    # added last, so it runs first: body limits and upload auth before anything reads a body
    app.add_middleware(RequestEdge, settings=settings)
    from service.problems import ServerConditions

    # outermost of ours: a full disk or an absent database is 507/503 from every layer
    app.add_middleware(ServerConditions)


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
    state = _app_state(settings)
    app = FastAPI(
        title="lfd-deburr",
        version=__version__,
        summary="Learning-from-demonstration trajectory compensation for robotic deburring",
        description="Datasets, training, per-cycle correction sessions and form-error reports. "
        "Units: mm, deg, N, N·m, s. Errors are RFC 9457 problem+json.",
        lifespan=_lifespan(state),
        # served below from the service itself: a cell network has no internet
        docs_url=None,
        redoc_url=None,
    )
    _add_middleware(app, state)
    app.state.lfd = state
    app.state.db = state.db
    app.state.keys = state.keys
    install_problems(app, postgresql=state.engine.dialect.name == "postgresql")

    from service.routers import calibrations, datasets, health, models, passes, reports, sessions

    for module in (health, datasets, models, sessions, passes, reports, calibrations):
        app.include_router(module.router)
    from service.routers import ui

    ui.install(app)  # the operator page (/ui) and its live feed (/v1/live)
    install_docs(app)
    return app


#: where the documentation pages' JavaScript and CSS are served from (this service)
DOCS_ASSETS = "/docs-assets"
#: the OpenAPI name of the bearer scheme every route but the health check requires
BEARER_SCHEME = "bearer"
#: routes anyone may call (no key)
_OPEN_PATHS = ("/v1/health", "/v1/ready", "/v1/asyncapi.json")


def docs_assets_dir() -> Path:
    """The folder of Swagger UI's and ReDoc's JavaScript/CSS (shipped by ``fastapi-offline``)."""
    import fastapi_offline

    return Path(fastapi_offline.__file__).parent / "static"


def _type_calibration_body(doc: dict) -> None:
    """Document the JSON body of ``POST /v1/calibrations`` as the profile model the route
    validates it with (:class:`calibration.profile.CalibrationProfile`), field by field."""
    from calibration.profile import CalibrationProfile

    operation = doc["paths"].get("/v1/calibrations", {}).get("post")
    if operation is None:
        return
    content = operation.get("requestBody", {}).get("content", {})
    if "application/json" not in content:
        return
    schema = CalibrationProfile.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas = doc["components"].setdefault("schemas", {})
    schemas.update(schema.pop("$defs", {}))
    schemas["CalibrationProfile"] = schema
    content["application/json"]["schema"] = {"$ref": "#/components/schemas/CalibrationProfile"}


def install_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI), ``/redoc`` and ``/v1/asyncapi.json``, all without internet.

    The pages load their scripts and styles from :data:`DOCS_ASSETS` on this service (no
    CDN, no web fonts), and the OpenAPI document declares the bearer scheme, so Swagger
    UI's *Authorize* button takes a key and sends it on every request.
    """
    from fastapi.openapi.docs import (
        get_redoc_html,
        get_swagger_ui_html,
        get_swagger_ui_oauth2_redirect_html,
    )
    from fastapi.openapi.utils import get_openapi
    from fastapi.responses import JSONResponse
    from fastapi.staticfiles import StaticFiles

    app.mount(DOCS_ASSETS, StaticFiles(directory=docs_assets_dir()), name="docs-assets")

    def openapi() -> dict:
        if app.openapi_schema is None:
            doc = get_openapi(
                title=app.title,
                version=app.version,
                summary=app.summary,
                description=app.description,
                routes=app.routes,
            )
            doc.setdefault("components", {})["securitySchemes"] = {
                BEARER_SCHEME: {
                    "type": "http",
                    "scheme": "bearer",
                    "bearerFormat": "lfd_<43 characters>",
                    "description": "an API key: `Authorization: Bearer lfd_...` (roles admin, "
                    "engineer, controller, cell; `lfd-deburr keys create`)",
                }
            }
            doc["security"] = [{BEARER_SCHEME: []}]
            for path in _OPEN_PATHS:
                for operation in doc["paths"].get(path, {}).values():
                    operation["security"] = []
            _type_calibration_body(doc)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented override

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui():
        return get_swagger_ui_html(
            openapi_url=app.openapi_url,
            title=f"{app.title} – API",
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png",
            oauth2_redirect_url=app.swagger_ui_oauth2_redirect_url,
            swagger_ui_parameters={"persistAuthorization": True},
        )

    # FastAPI's default; never None here (the app is built with it)
    @app.get(app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect", include_in_schema=False)
    async def swagger_ui_redirect():
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc():
        return get_redoc_html(
            openapi_url=app.openapi_url,
            title=f"{app.title} – API",
            redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )

    @app.get(
        "/v1/asyncapi.json",
        tags=["sessions"],
        response_model=None,
        summary="The WebSocket stream's contract (AsyncAPI 3)",
        responses={
            200: {
                "content": {"application/json": {"schema": {"type": "object"}}},
                "description": "an AsyncAPI 3.0 document",
            }
        },
    )
    async def asyncapi():
        """The ``/v1/sessions/{id}/stream`` protocol as an AsyncAPI 3.0 document: the
        messages sent and received (with their JSON Schemas), the error message and the
        close codes."""
        from service.asyncapi import asyncapi_document

        return JSONResponse(asyncapi_document(app.version))


def make_jobs(settings: Settings):
    """The job backend of ``settings.backend``: this server's worker pools (``local``) or
    the task engine (``procrastinate``, run by ``lfd-deburr worker``); one interface."""
    if settings.backend == "procrastinate":
        from service.taskqueue import QueueJobs

        return QueueJobs(settings)
    from service.jobs import JobPool

    return JobPool(settings)


def _warm_up(state: AppState) -> None:
    """Start the job pools' workers and wait until their heavy imports are done (a thread:
    the workers run at the lowest priority, so they take what the server leaves)."""
    try:
        state.jobs.warm_up()
    except Exception:  # a worker that cannot start fails its first job, where it is seen
        log.exception("job worker warm-up")
    finally:
        with contextlib.suppress(ValueError):
            state.warming.remove("job workers")


#: what the first session on a model needs (scikit-learn and SciPy come with them); not
#: imported by create_app, so that ``/v1/ready`` comes about 1.3 s sooner
MODEL_CODE = (
    "lfd_deburr.force_models.codec",
    "lfd_deburr.skills.skill",
    "lfd_deburr.skills.policy",
    "lfd_deburr.learning",
)


def _warm_models(state: AppState) -> None:
    """Import :data:`MODEL_CODE` (a thread started once ready, at normal priority: it holds
    the GIL while it imports, and a starved holder would stall the event loop). A session
    on a model opened meanwhile waits for the imports in its own thread (Python's import
    lock), never on the event loop."""
    import importlib

    try:
        for name in MODEL_CODE:
            importlib.import_module(name)
        gc.freeze()  # like start-up's: a full collection need not scan the libraries
    except Exception:  # the first session on a model fails where it is seen
        log.exception("model code warm-up")
    finally:
        with contextlib.suppress(ValueError):
            state.warming.remove("model code")


def _start_model_warm_up(state: AppState) -> None:
    if all(name in sys.modules for name in MODEL_CODE):
        return
    state.warming.append("model code")
    threading.Thread(
        target=_warm_models, args=(state,), daemon=True, name="lfd-model-warm-up"
    ).start()


def _start(state: AppState) -> None:
    if state.settings.job_warm_up:
        # first: their interpreters and imports run on the other CPUs meanwhile
        state.warming.append("job workers")
        threading.Thread(target=_warm_up, args=(state,), daemon=True, name="lfd-warm-up").start()
    state.step = "migrating the database"
    migrate(state.engine)
    state.step = "registering the admin key"
    state.admin_key_file = bootstrap_admin(
        state.db, state.settings.admin_key, state.settings.admin_key_file
    )
    state.step = "cleaning temporary files"
    # a store shared with other instances: only what no upload can still be writing
    shared = state.settings.backend == "procrastinate"
    n = state.blobs.clean_temp(older_than_s=3600.0 if shared else 0.0)
    scratch = state.settings.scratch_dir
    if scratch.exists():
        shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True, exist_ok=True)
    if n:
        log.warning("removed %d partial blob(s) left by a crash", n)
    from service.sessions import mark_lost_sessions

    state.step = "marking sessions lost in a restart"
    mark_lost_sessions(state)
    if state.settings.event_loop_cpus:
        from service.jobs import pin_threads

        pin_threads(state.settings.event_loop_cpus)
    from service.cluster import register

    state.step = "recovering jobs"
    register(state, state.settings, state.jobs.owner, "api", state.settings.advertised_url)
    state.jobs.start(state)
    state.step = "collecting garbage"


async def _sweep_jobs(state: AppState) -> None:
    """Fail running jobs whose worker stopped beating (see :meth:`service.jobs.JobPool.sweep`)."""
    period = max(0.2, min(10.0, state.settings.job_lease_s / 4))
    failing = False
    while True:
        await asyncio.sleep(period)
        try:
            from service.cluster import beat

            await run_in_threadpool(beat, state, state.jobs.owner)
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
            if state.metrics is not None:
                state.metrics.fold_steps(state.sessions)
        except Exception:  # the sweeper must keep running
            log.exception("session sweeper")
