"""``lfd-deburr serve`` and ``lfd-deburr keys``: run the service, manage API keys.

Registered on the root command by :mod:`lfd_app.cli` (inside a function: only the app
layer imports the service). Both honour ``LFD_DATABASE_URL`` and ``LFD_ADMIN_KEY``.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from service.boot import Boot

__all__ = ["serve", "keys_app", "worker"]

keys_app = typer.Typer(
    name="keys",
    help="Create, list and revoke API keys (stored hashed).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help printed as written (rich markup eats "[...]")
)

_DATA_DIR = typer.Option(
    Path("./lfd-data"),
    "--data-dir",
    help="data directory (SQLite database unless LFD_DATABASE_URL, blobs)",
)


#: whether this command's own lines are JSON log lines (``--json-logs``/``LFD_JSON_LOGS``),
#: set where the logging is configured; before that, LFD_JSON_LOGS decides
_json_lines: bool | None = None


def _json_wanted() -> bool:
    if _json_lines is not None:
        return _json_lines
    value = os.environ.get("LFD_JSON_LOGS", "")
    return bool(value) and value.strip().lower() not in ("0", "false", "no", "off")


def _configure_logging(json_logs: bool, level: str) -> None:
    """The process's logging (:func:`service.logs.configure_logging`), and this module's
    own lines the same way."""
    global _json_lines
    from service.logs import configure_logging

    configure_logging(json_logs, level)
    _json_lines = bool(json_logs)


def _say(text: str) -> None:
    """A start-up line: on stdout, or a JSON log line (logger ``lfd.serve``) when the logs
    are JSON, so that every line of such a process parses."""
    if _json_wanted():
        import logging

        logging.getLogger("lfd.serve").info(text)
    else:
        typer.echo(text)


def _fail(message: str) -> None:
    """A start-up error: one line on stderr (a JSON log line when the logs are JSON), exit
    status 2."""
    if _json_wanted():
        import logging

        if _json_lines is None:  # not configured yet: an error in the settings themselves
            from service.logs import configure_logging

            configure_logging(True)
        logging.getLogger("lfd.serve").error(f"error: {message}")
    else:
        typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def _shown_url(url: str) -> str:
    """Database URL ``url`` without its password."""
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:
        return url.split("@")[-1]


@contextlib.contextmanager
def _startup(url: str | None = None):
    """Start-up mistakes (settings, the database, the data directory) as one line (exit 2)
    instead of a traceback. (Nothing imported until there is an error: ``serve`` listens
    as early as it can.)"""
    try:
        yield
    except (typer.Exit, typer.BadParameter, KeyboardInterrupt):
        raise
    except Exception as exc:
        _startup_error(exc, url)
        raise


def _startup_error(exc: Exception, url: str | None) -> None:
    """:func:`_fail` with the one line that says what is wrong, when ``exc`` is a
    configuration mistake; returns otherwise (the caller re-raises)."""
    from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError

    from service.problems import _dbapi_errors, database_unavailable

    where = f" at {_shown_url(url)}" if url else ""
    if isinstance(exc, (DBAPIError, ArgumentError, NoSuchModuleError, *_dbapi_errors())):
        first = (str(getattr(exc, "orig", None) or exc).strip().splitlines() or [""])[0]
        if database_unavailable(exc) is not None:
            _fail(f"the database{where} does not answer: {first}")
        _fail(f"the database{where} cannot be used: {type(exc).__name__}: {first}")
    if isinstance(exc, PermissionError):
        _fail(f"{exc.filename or 'the data directory'}: permission denied")
    if isinstance(exc, (ValueError, OSError)):
        first = (str(exc).strip().splitlines() or [""])[0]
        _fail(first or type(exc).__name__)


def _reachable(url: str) -> None:
    """Connect once to the PostgreSQL database at SQLAlchemy URL ``url`` (psycopg: no
    SQLAlchemy import before the server listens); raises what the driver raises."""
    import psycopg

    scheme, sep, rest = url.partition("://")  # postgresql+psycopg:// → postgresql://
    psycopg.connect(f"{scheme.split('+')[0]}{sep}{rest}", connect_timeout=10).close()


def _prepare(settings):
    from service.auth import bootstrap_admin
    from service.storage import make_engine, make_sessionmaker, migrate

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.url)
    with engine.connect():  # an absent database is told before the migration's first words
        pass
    migrate(engine)
    return engine, make_sessionmaker(engine), bootstrap_admin


# serve's options, named here so that its signature reads as one list
_HOST = typer.Option("127.0.0.1", help="address to listen on")
_PORT = typer.Option(8000, min=0, max=65535, help="TCP port (0: any free port)")
_SESSION_IDLE = typer.Option(
    300.0, "--session-idle", min=0.01, help="close sessions idle this long (s)"
)
_MAX_UPLOAD_MB = typer.Option(256.0, "--max-upload-mb", min=0.001, help="largest upload (MiB)")
_JOB_WORKERS = typer.Option(1, "--job-workers", min=1, max=8, help="training worker processes")
_REPORT_WORKERS = typer.Option(
    None,
    "--report-workers",
    min=0,
    max=8,
    help="report worker processes, a queue of their "
    "own (default 1; 0: reports share the "
    "training workers)",
)
_MAX_BODY_KIB = typer.Option(
    64.0, "--max-body-kib", min=1.0, help="largest request body but uploads (KiB)"
)
_BODY_TIMEOUT = typer.Option(
    10.0,
    "--body-timeout",
    min=0.1,
    help="a request body must arrive within this (s, plus 1 s per 64 KiB)",
)
_HEADER_TIMEOUT = typer.Option(
    10.0,
    "--header-timeout",
    min=0.1,
    help="request line and headers must arrive within this (s)",
)
_JOB_BLAS_THREADS = typer.Option(
    None,
    "--job-blas-threads",
    min=1,
    max=64,
    help="BLAS/OpenMP threads per job worker (default 1)",
)
_EVENT_LOOP_CPUS = typer.Option(
    None, "--event-loop-cpus", help="pin the server to these CPUs, e.g. '1' or '0,1'"
)
_WORKER_CPUS = typer.Option(
    None,
    "--worker-cpus",
    help="pin the job workers to these CPUs (default: all but --event-loop-cpus)",
)
_JOB_LEASE = typer.Option(
    None,
    "--job-lease",
    min=1.0,
    help="fail a running job whose worker sent no heartbeat for this long (s; default 60)",
)
_JOB_MAX_ATTEMPTS = typer.Option(
    None,
    "--job-max-attempts",
    min=1,
    help="runs of a job whose worker was lost before it fails (default 3)",
)
_ADVERTISED_URL = typer.Option(
    None,
    "--advertised-url",
    help="the URL clients reach this instance at (default http://HOST:PORT; LFD_ADVERTISED_URL)",
)
_JSON_LOGS = typer.Option(
    None, "--json-logs/--text-logs", help="one JSON object per log line (LFD_JSON_LOGS)"
)
_MQTT = typer.Option(
    None,
    "--mqtt",
    help="publish the cells' state and events to this MQTT broker, mqtt://HOST:PORT or "
    "mqtts://HOST:PORT (LFD_MQTT_URL; credentials and TLS files: LFD_MQTT_* variables, "
    "docs/deploy.md)",
)
_MQTT_SITE = typer.Option(
    None, "--mqtt-site", help="the site's topic level, lfd/<site>/<cell>/... (LFD_MQTT_SITE)"
)
_OPCUA = typer.Option(
    None,
    "--opcua",
    help="serve each cell's state and last pass on OPC UA at opc.tcp://HOST:PORT "
    "(Basic256Sha256 SignAndEncrypt, user = any name, password = an API key; "
    "LFD_OPCUA_URL; docs/deploy.md)",
)
_SERVE_LOG_LEVEL = typer.Option("info", help="uvicorn log level")


def serve(
    host: str = _HOST,
    port: int = _PORT,
    data_dir: Path = _DATA_DIR,
    session_idle: float = _SESSION_IDLE,
    max_upload_mb: float = _MAX_UPLOAD_MB,
    job_workers: int = _JOB_WORKERS,
    report_workers: int = _REPORT_WORKERS,
    max_body_kib: float = _MAX_BODY_KIB,
    body_timeout: float = _BODY_TIMEOUT,
    header_timeout: float = _HEADER_TIMEOUT,
    job_blas_threads: int = _JOB_BLAS_THREADS,
    event_loop_cpus: str = _EVENT_LOOP_CPUS,
    worker_cpus: str = _WORKER_CPUS,
    job_lease: float = _JOB_LEASE,
    job_max_attempts: int = _JOB_MAX_ATTEMPTS,
    advertised_url: str = _ADVERTISED_URL,
    json_logs: bool = _JSON_LOGS,
    mqtt: str = _MQTT,
    mqtt_site: str = _MQTT_SITE,
    opcua: str = _OPCUA,
    log_level: str = _SERVE_LOG_LEVEL,
) -> None:
    """Run the HTTP/WebSocket service (uvicorn; uvloop and httptools where available)."""
    settings = _serve_settings(
        host,
        port,
        data_dir,
        (event_loop_cpus, worker_cpus),
        session_idle_s=session_idle,
        max_upload_bytes=int(max_upload_mb * 1024 * 1024),
        job_workers=job_workers,
        report_workers=report_workers,
        max_body_bytes=int(max_body_kib * 1024),
        body_timeout_s=body_timeout,
        header_timeout_s=header_timeout,
        job_blas_threads=job_blas_threads,
        job_lease_s=job_lease,
        job_max_attempts=job_max_attempts,
        advertised_url=advertised_url,
        json_logs=json_logs,
        mqtt_url=mqtt,
        mqtt_site=mqtt_site,
        opcua_url=opcua,
    )
    _configure_logging(settings.json_logs, log_level)
    _check_database(settings)
    _run_boot(_make_boot(settings), settings, host, port, log_level)


def _serve_settings(host: str, port: int, data_dir: Path, cpu_lists, **fields):
    """:class:`service.settings.Settings` from serve's options (``fields``, in the
    settings' own names and units) and the environment; ``cpu_lists`` is the text of
    ``--event-loop-cpus`` and ``--worker-cpus`` (None: not given). Without an advertised
    URL, ``http://HOST:PORT`` when the port is fixed."""
    from service.settings import Settings, parse_cpus

    try:
        cpus = {
            name: parse_cpus(text)
            for name, text in zip(("event_loop_cpus", "worker_cpus"), cpu_lists)
            if text
        }
    except ValueError as exc:
        raise typer.BadParameter(f"a CPU list such as '1' or '0,1': {exc}") from None
    with _startup():
        settings = Settings.from_env(data_dir, **fields, **cpus)
        if not settings.advertised_url:
            import dataclasses

            # the port is known once bound when 0; a fixed port is known now
            shown = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
            settings = dataclasses.replace(
                settings,
                advertised_url=f"http://{shown}:{port}" if port else None,
                instance_id=None if settings.instance_id == _host_name() else settings.instance_id,
            )
    return settings


def _check_database(settings) -> None:
    """A database that does not answer, a URL of no database we run on, a data directory
    that cannot be made: start-up mistakes, told at once in one line (PostgreSQL: one
    connection, before listening; SQLite's file is made by the migration)."""
    scheme = settings.url.partition("://")[0].split("+")[0]
    if scheme not in ("sqlite", "postgresql"):
        _fail(
            f"LFD_DATABASE_URL: {_shown_url(settings.url)} is not a sqlite:// or postgresql:// URL"
        )
    with _startup(settings.url):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        if scheme == "postgresql":
            _reachable(settings.url)
    _say(f"database: {settings.url.split('@')[-1] if '@' in settings.url else settings.url}")


def _make_boot(settings) -> Boot:
    """The :class:`service.boot.Boot` that builds the app and prepares the database (the
    migration, the admin key) while the server already listens."""
    from service.boot import Boot

    def build():
        from service.app import create_app

        app = create_app(settings)
        # the operator page's live streams end when the server stops (else they hold its
        # graceful shut-down for its whole timeout): the hub looks at uvicorn's flag
        app.state.lfd.live.exiting = lambda: boot.server is not None and boot.server.should_exit
        return app

    def prepare():
        # beside build()'s imports: a PostgreSQL server's round trips overlap them
        engine, db, bootstrap_admin = _prepare(settings)
        try:
            return bootstrap_admin(db, settings.admin_key, settings.admin_key_file)
        finally:
            engine.dispose()

    def on_ready(key_file):
        if settings.admin_key:
            _say("admin key: from LFD_ADMIN_KEY")
        elif key_file is not None:
            _say(f"admin key file: {key_file}")
        else:
            _say(
                "admin key: already registered (its key file is gone; "
                "use 'lfd-deburr keys create --role admin')"
            )

    # listening at once: /v1/ready says what start-up is doing until it is done
    boot = Boot(
        build,
        prepare,
        database="postgresql" if settings.url.startswith("postgresql") else "sqlite",
        on_ready=on_ready,
    )
    return boot


def _run_boot(boot: Boot, settings, host: str, port: int, log_level: str) -> None:
    """Serve until stopped (uvicorn, graceful shut-down 5 s); exit status 1 when start-up
    failed."""
    from service.edge import make_server, server_config

    config = server_config(
        boot,
        settings,
        host=host,
        port=port,
        log_level=log_level,
        timeout_graceful_shutdown=5,
    )
    boot.server = make_server(config)
    boot.server.run()
    if boot.failed:
        raise typer.Exit(1)


def _host_name() -> str:
    import socket

    return socket.gethostname()


def worker(
    queues: str = typer.Option(
        "train,report", "--queues", help="comma-separated queues to take jobs from"
    ),
    concurrency: int = typer.Option(
        1, "--concurrency", min=1, max=64, help="jobs run at once (one process each)"
    ),
    database_url: str = typer.Option(
        None,
        "--database-url",
        help="PostgreSQL URL (default LFD_DATABASE_URL), e.g. postgresql+psycopg://lfd@db:5432/lfd",
    ),
    data_dir: Path = typer.Option(
        Path("./lfd-data"),
        "--data-dir",
        help="data directory: the blob store every instance and worker shares, scratch space",
    ),
    name: str = typer.Option(
        None, "--name", help="this worker's stable name (default: host name and pid)"
    ),
    job_lease: float = typer.Option(
        None, "--job-lease", min=1.0, help="a job with no heartbeat for this long is retried (s)"
    ),
    json_logs: bool = typer.Option(
        None, "--json-logs/--text-logs", help="one JSON object per log line (LFD_JSON_LOGS)"
    ),
    log_level: str = typer.Option("info", help="log level"),
) -> None:
    """Run training and report jobs from the task engine's queues (PostgreSQL).

    procrastinate on the service's PostgreSQL database, until SIGTERM/SIGINT; each job runs
    in a process of its own. Any number of workers on any machines that reach the database
    and the blob store (docs/deploy.md)."""
    from service.settings import Settings
    from service.taskqueue import run_worker

    with _startup():
        settings = Settings.from_env(
            data_dir,
            database_url=database_url,
            instance_id=name or f"worker-{_host_name()}-{os.getpid()}",
            job_lease_s=job_lease,
            json_logs=json_logs,
            job_backend="procrastinate",
        )
    if not settings.url.startswith("postgresql"):
        _fail("the worker needs a PostgreSQL --database-url (or LFD_DATABASE_URL)")
    wanted = [q.strip() for q in queues.split(",") if q.strip()]
    bad = [q for q in wanted if q not in ("train", "report")]
    if bad or not wanted:
        raise typer.BadParameter(f"queues are train and report, got {queues!r}")
    with _startup(settings.url):  # the database answers and is migrated before anything runs
        engine, _db, _ = _prepare(settings)
        engine.dispose()
    _configure_logging(settings.json_logs, log_level)
    run_worker(settings, wanted, concurrency)


@keys_app.command("create")
def create(
    role: str = typer.Option(
        ...,
        help="admin, engineer, controller or cell (a cell bridge's --service key: fetches "
        "models and feedforwards, uploads pass logs, nothing else)",
    ),
    name: str = typer.Option("", help="a label for people"),
    data_dir: Path = _DATA_DIR,
) -> None:
    """Create a key and print it (it is stored hashed and cannot be shown again)."""
    from service.auth import ROLES, create_key
    from service.settings import Settings

    if role not in ROLES:
        typer.echo(f"error: --role must be one of {', '.join(ROLES)}", err=True)
        raise typer.Exit(2)
    engine, db, _ = _prepare(Settings.from_env(data_dir))
    with db() as session:
        key, _row = create_key(session, role, name)
    engine.dispose()
    typer.echo(key)


@keys_app.command("list")
def list_keys(data_dir: Path = _DATA_DIR) -> None:
    """List keys (never the keys): id, role, state, name, created, last used (to the minute;
    '-' if never)."""
    from sqlalchemy import select

    from service.routers._common import iso
    from service.settings import Settings
    from service.storage.models import ApiKey

    engine, db, _ = _prepare(Settings.from_env(data_dir))
    typer.echo("id\trole\tstate\tname\tcreated\tlast_used")
    with db() as session:
        for row in session.scalars(select(ApiKey).order_by(ApiKey.created, ApiKey.id)):
            state = "revoked" if row.revoked else "active"
            typer.echo(
                f"{row.id}\t{row.role}\t{state}\t{row.name}\t{iso(row.created)}\t"
                f"{iso(row.last_used) or '-'}"
            )
    engine.dispose()


@keys_app.command("revoke")
def revoke(
    key_id: str = typer.Argument(..., help="the key's id, as 'keys list' shows it"),
    data_dir: Path = _DATA_DIR,
) -> None:
    """Revoke a key. A running server refuses it (401; its WebSocket streams close with
    1008 at their next message) within its key_refresh_s (1 s by default)."""
    from service.auth import revoke_key
    from service.settings import Settings

    engine, db, _ = _prepare(Settings.from_env(data_dir))
    with db() as session:
        row = revoke_key(session, key_id)
    engine.dispose()
    if row is None:
        typer.echo(f"error: no key {key_id!r} (see 'lfd-deburr keys list')", err=True)
        raise typer.Exit(1)
    typer.echo(f"revoked {row.id} ({row.role}, {row.name or 'no name'})")
