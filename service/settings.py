"""Service settings: where the data lives, which database, limits and timeouts.

Built once by ``lfd-deburr serve`` (or a test) and handed to :func:`service.app.create_app`.
Environment variables honoured by :meth:`Settings.from_env`: ``LFD_DATABASE_URL`` (default:
SQLite in the data directory) and ``LFD_ADMIN_KEY`` (a bootstrap admin key); limits as
``LFD_<SETTING>`` (e.g. ``LFD_MAX_UNPACKED_BYTES``, ``LFD_VALIDATE_MEMORY_BYTES``,
``LFD_MAX_WS_MESSAGE_BYTES``, ``LFD_GIL_SWITCH_S``, ``LFD_API_SHARE``, ``LFD_API_CONCURRENCY``, ``LFD_API_QUEUE``,
``LFD_API_BURST_S``, ``LFD_API_HOLD_S``, ``LFD_LOOP_NICE``, ``LFD_LOOP_REALTIME``); the
job-worker settings as ``LFD_JOB_BLAS_THREADS``, ``LFD_JOB_NICE``, ``LFD_JOB_SCHED_IDLE``, ``LFD_JOB_WARM_UP``,
``LFD_JOB_HEARTBEAT_S``, ``LFD_JOB_LEASE_S``, ``LFD_REPORT_WORKERS``, ``LFD_JOB_CANCEL_POLL_S``,
``LFD_KEY_REFRESH_S``, ``LFD_EVENT_LOOP_CPUS`` and ``LFD_WORKER_CPUS``
(CPU lists as ``0,1`` or ``0-3``); the cluster settings as ``LFD_JOB_BACKEND``,
``LFD_JOB_MAX_ATTEMPTS``, ``LFD_INSTANCE_ID``, ``LFD_ADVERTISED_URL`` and ``LFD_JSON_LOGS``;
the plant-floor events (service/events.py) as ``LFD_MQTT_URL``, ``LFD_MQTT_SITE``,
``LFD_MQTT_USERNAME``, ``LFD_MQTT_PASSWORD``, ``LFD_MQTT_CA_FILE``, ``LFD_MQTT_CERT_FILE``,
``LFD_MQTT_KEY_FILE``, ``LFD_MQTT_CLIENT_ID`` and ``LFD_PASS_TOLERANCE_MM``; the cells on
OPC UA (service/opcua.py) as ``LFD_OPCUA_URL`` and ``LFD_OPCUA_ANONYMOUS``; the operator
page's live feed as ``LFD_LIVE_STREAMS_PER_KEY`` and ``LFD_LIVE_STREAMS_MAX``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Settings", "parse_cpus"]

MIB = 1024 * 1024


def parse_cpus(text: str) -> list[int]:
    """CPU numbers from ``"0"``, ``"0,1"`` or ``"0-3"`` (as ``taskset -c`` takes them)."""
    cpus: set[int] = set()
    for part in text.replace(" ", "").split(","):
        if not part:
            continue
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    if not cpus:
        raise ValueError(f"no CPU numbers in {text!r}")
    return sorted(cpus)


#: the shortest admin key ``LFD_ADMIN_KEY`` may give (characters): a guessable key is refused
MIN_ADMIN_KEY_CHARS = 16


def _env(name: str, kind):
    """``LFD_<NAME>`` read as ``kind``, or None when unset; a value that does not parse is a
    ``ValueError`` naming the variable."""
    var = f"LFD_{name.upper()}"
    value = os.environ.get(var)
    if not value:
        return None
    try:
        return kind(value)
    except ValueError as exc:
        what = {int: "a whole number", float: "a number"}.get(kind)
        raise ValueError(f"{var}={value!r} is not {what}" if what else f"{var}: {exc}") from None


def _job_env() -> dict:
    """The job-worker settings given as ``LFD_JOB_*`` / ``LFD_*_CPUS`` variables."""
    out: dict = {}
    for name, kind in (
        ("job_blas_threads", int),
        ("job_nice", int),
        ("job_heartbeat_s", float),
        ("report_workers", int),
        ("job_cancel_poll_s", float),
        ("key_refresh_s", float),
        ("job_lease_s", float),
        ("job_max_attempts", int),
        ("report_plot_chunk", int),
        ("job_backend", str),
        ("instance_id", str),
        ("advertised_url", str),
        ("event_loop_cpus", parse_cpus),
        ("worker_cpus", parse_cpus),
    ):
        value = _env(name, kind)
        if value is not None:
            out[name] = value
    for name in ("job_sched_idle", "job_warm_up", "json_logs", "opcua_anonymous"):
        value = os.environ.get(f"LFD_{name.upper()}")
        if value:
            out[name] = value.strip().lower() not in ("0", "false", "no", "off")
    return out


@dataclass
class Settings:
    """Everything :func:`service.app.create_app` needs to know.

    Attributes
    ----------
    data_dir : Path
        Data directory: the SQLite database (unless ``database_url``), the blob store,
        job scratch space and the bootstrap admin key file.
    database_url : str, optional
        SQLAlchemy URL, e.g. ``postgresql+psycopg://postgres@127.0.0.1:5432/test``;
        ``sqlite:///<data_dir>/lfd.sqlite3`` when None.
    admin_key : str, optional
        A bootstrap admin key (from ``LFD_ADMIN_KEY``; at least
        :data:`MIN_ADMIN_KEY_CHARS` characters); stored hashed at start-up.
    max_upload_bytes : int
        Largest accepted upload body (bytes); larger → 413 and nothing stored.
    max_zip_members : int
        Largest number of members in an uploaded zip bundle.
    max_unpacked_bytes : int
        Largest total unpacked size of a zip bundle, and of any member (bytes).
    session_idle_s : float
        A session with no step for this long (s) is closed and its summary stored.
    max_sessions : int
        Largest number of open sessions (over it, ``POST /v1/sessions`` answers 409).
    job_workers : int
        Worker processes for training and report jobs (1–2 on a small machine).
    max_sessions_per_key : int
        Largest number of sessions one key may have open at once (over it, 429), so one
        cell's key cannot lock the others out.
    step_time_window_s : float
        A step whose ``t`` is more than this (s) after the session's last cycle is refused
        (422 naming ``t``); the session is unchanged.
    step_fast_lane : bool
        Answer plain successful HTTP steps before FastAPI's routing
        (:class:`service.fastlane.StepFastLane`, the same answers in a tenth of the time);
        False sends every step through the route.
    max_body_bytes : int
        Largest request body (bytes) of every route but the uploads (which have
        ``max_upload_bytes``); larger → 413 before it is read.
    body_timeout_s : float
        A request body must arrive within this (s) plus its size over ``min_body_rate``;
        later → 408 and the connection closes.
    min_body_rate : float
        Slowest accepted average body rate (bytes/s) after the first ``body_timeout_s``.
    header_timeout_s : float
        A request's line and headers must arrive within this (s) of its first byte;
        later → 408 and close (applied by ``lfd-deburr serve``'s uvicorn protocol).
    max_ws_message_bytes : int
        Largest WebSocket message (bytes), as ``max_body_bytes`` for HTTP: a larger one
        closes the stream with 1009 before it is read further (a step is < 1 KiB).
    api_concurrency : int
        Requests of one key (or, without a key, one client address) in service at once;
        more wait their turn (:class:`service.share.KeyShare`).
    api_queue : int
        Requests of one key that may wait for a slot; one more is answered 429 with
        ``Retry-After`` at once.
    api_share : float
        Fraction of the server's time (0 < share <= 1) one key may use on average: a
        request's wall time is charged to its key and decays at this many seconds a second.
    api_burst_s : float
        Charge (s) a key may run up before its requests wait for its share.
    api_hold_s : float
        Longest a request waits for its key's share of the time (s); it is then served.
    loop_nice : int
        Nice value of the event loop's thread, which answers the sessions (-20 .. 19;
        below 0 needs root or ``CAP_SYS_NICE``, else it stays as it was and the start-up
        log says so); the threads and processes it starts begin at 0.
    loop_realtime : int
        0 (default), or a ``SCHED_FIFO`` priority (1 .. 49) for the event loop's thread
        instead of ``loop_nice``: it then runs before every ordinary task of the machine
        (a cell PC's setting, like the bridge's ``--realtime``; service/README.md).
    gil_switch_s : float
        The interpreter's thread switch interval (s, ``sys.setswitchinterval``) while the
        service runs: how long the event loop serving the sessions can wait for the GIL
        while a REST handler works in a thread (Python's default 5 ms is 5 cycles of a
        1 kHz robot; docs/design.md §7, the per-cycle path).
    max_zip_ratio : float
        Largest compression ratio (unpacked / packed bytes) of a zip member over 1 MiB;
        a zip bomb inflates about 1000:1, numeric data 2–10:1.
    validate_memory_bytes : int
        Address-space limit (bytes) of the subprocess that unpacks and validates an
        upload; over it the upload is refused (422), the server is untouched.
    validate_timeout_s : float
        Wall-time (and CPU-time) limit (s) of that subprocess; over it, it is killed, 422.
    validate_workers : int
        Most uploads validated at once (each in its own subprocess); more wait their turn.
    job_blas_threads : int
        BLAS/OpenMP threads in each job worker (``OMP_NUM_THREADS`` & co. and threadpoolctl);
        1 keeps a fit from spreading over the cores the control loop needs.
    job_nice : int
        Nice value of the job workers (0 .. 19; 19, the lowest, by default).
    job_sched_idle : bool
        Job workers run at ``job_nice``; with this also under ``SCHED_IDLE`` where the
        kernel allows (they get a core only when nothing else wants it).
    event_loop_cpus : list of int, optional
        CPUs the server process (its event loop and threads) is pinned to; None: all.
    worker_cpus : list of int, optional
        CPUs the job workers are pinned to; None: all, less ``event_loop_cpus`` when that
        leaves any.
    job_warm_up : bool
        Start the workers and import their heavy libraries during start-up, so the first job
        after a restart does not compete with live sessions for it.
    job_heartbeat_s : float, optional
        A running job's worker writes its heartbeat this often (s); None: a quarter of
        ``job_lease_s``, at most 5 s.
    job_lease_s : float
        A running job whose heartbeat is older than this (s) is failed: its worker stopped
        answering (killed, frozen, or it lost the database).
    report_workers : int
        Worker processes for report jobs, a pool of their own so a report starts while a
        long training job runs; 0: reports share the ``job_workers`` pool.
    job_cancel_poll_s : float
        A running job's worker reads its status this often (s) and stops once it is
        cancelled (the server kills its own workers at once; this covers a cancel made
        through another server process).
    key_refresh_s : float
        The server reads the keys revoked by another process (``lfd-deburr keys revoke``)
        this often (s): such a key is refused, and its open streams close, within it.
    job_backend : str
        Where jobs run: ``"local"`` (this server's worker pools), ``"procrastinate"`` (the
        task engine's queues in PostgreSQL, run by ``lfd-deburr worker`` processes), or
        ``"auto"``: procrastinate on PostgreSQL, local on SQLite (docs/deploy.md).
    job_max_attempts : int
        A job whose worker was lost (no heartbeat within ``job_lease_s``, or its server
        restarted) runs again until it has been claimed this often; then it fails.
    report_plot_chunk : int
        Scans whose maps one plot task of a fanned-out report draws (task backend): small
        enough to share the plots among the workers, large enough that a task's overhead
        (claim, reads, one blob) stays small against ~0.2 s of drawing per scan.
    instance_id : str, optional
        This instance's stable name (jobs and sessions it owns are recorded under it; a
        restart under the same name takes back what its previous run left); None: the
        advertised URL's host:port, else the host name.
    advertised_url : str, optional
        The URL clients reach this instance at (``stream_url``/``step_url`` of its
        sessions, and the 421 answers of other instances); None: from ``serve``'s host and
        port.
    json_logs : bool
        Log one JSON object per line (with request and session ids) instead of text.
    session_log_rows : int
        Cycles of its per-cycle log a session keeps (docs/design.md §10), in one array
        allocated when it opens (80 B a row, touched as rows are written); later cycles are
        counted, not kept. The default holds a 40 mm pass at 0.5 mm/s stepped at 1 kHz
        (80,000 cycles) with its lead-in.
    ilc_gain : float
        Learning gain L of the feedforward update u ← Q[u − L·e] (0 < L <= 1), when a scan
        request does not give one (docs/design.md §10).
    ilc_smooth_mm : float
        Length (mm) of the moving average Q of that update, when a scan request does not
        give one.
    mqtt_url : str, optional
        The MQTT broker the plant-floor events go to (``mqtt://HOST:PORT``, or
        ``mqtts://`` for TLS; docs/deploy.md); None: no events, no outbox rows.
    mqtt_site : str
        The site's name, the second level of every topic (``lfd/<site>/<cell>/...``).
    mqtt_username, mqtt_password : str, optional
        The broker's credentials (environment only: ``LFD_MQTT_USERNAME``,
        ``LFD_MQTT_PASSWORD``).
    mqtt_ca_file, mqtt_cert_file, mqtt_key_file : str, optional
        TLS (``mqtts://``): the CA bundle that signed the broker's certificate (None: the
        system's), and this client's certificate and key for a broker that asks for one.
    mqtt_client_id : str, optional
        The MQTT client id; None: ``lfd-deburr-<instance id>``.
    pass_tolerance_mm : float, optional
        A pass's result is PASS when its scan's largest form error |e| is at most this
        (mm); None: no verdict.
    opcua_url : str, optional
        Serve the cells on OPC UA at this endpoint (``opc.tcp://HOST:PORT``; service/opcua.py,
        docs/deploy.md); None: no OPC UA server.
    opcua_anonymous : bool
        Admit anonymous OPC UA sessions (read-only); off by default.
    live_streams_per_key : int
        Live streams (``GET /v1/live``, the operator page) one key may hold open at once;
        one more is refused (429).
    live_streams_max : int
        Live streams open at once, all keys (one more: 503).
    """

    data_dir: Path
    database_url: str | None = None
    admin_key: str | None = None
    max_upload_bytes: int = 256 * MIB
    max_zip_members: int = 64
    max_unpacked_bytes: int = 256 * MIB
    session_idle_s: float = 300.0
    max_sessions: int = 256
    job_workers: int = 1
    # -- correction sessions: quotas and clocks
    max_sessions_per_key: int = 8
    step_time_window_s: float = 60.0
    step_fast_lane: bool = True
    # -- the HTTP edge: body caps and slow clients
    max_body_bytes: int = 64 * 1024
    body_timeout_s: float = 10.0
    min_body_rate: float = 64 * 1024
    header_timeout_s: float = 10.0
    max_ws_message_bytes: int = 64 * 1024
    gil_switch_s: float = 0.0001
    # -- each key's share of the API, the event loop's priority (service/share.py)
    api_concurrency: int = 2
    api_queue: int = 32
    api_share: float = 0.5
    api_burst_s: float = 10.0
    api_hold_s: float = 5.0
    loop_nice: int = -10
    loop_realtime: int = 0
    # -- untrusted uploads: zip limits and the validating subprocess
    max_zip_ratio: float = 200.0
    validate_memory_bytes: int = 2048 * MIB
    validate_timeout_s: float = 120.0
    validate_workers: int = 2
    # -- job workers: CPU priority, threads, placement, liveness --------------------------
    job_blas_threads: int = 1
    job_sched_idle: bool = True
    job_nice: int = 19
    event_loop_cpus: list[int] | None = None
    worker_cpus: list[int] | None = None
    job_warm_up: bool = True
    job_heartbeat_s: float | None = None
    job_lease_s: float = 60.0
    # -- job queues and cancelling
    report_workers: int = 1
    job_cancel_poll_s: float = 0.5
    key_refresh_s: float = 1.0
    # -- many instances on one database (docs/deploy.md) ----------------------------------
    job_backend: str = "auto"
    job_max_attempts: int = 3
    report_plot_chunk: int = 10  # scans per plot task of a fanned-out report
    instance_id: str | None = None
    advertised_url: str | None = None
    json_logs: bool = False
    # -- learning across passes: session logs, the feedforward u(y)
    session_log_rows: int = 100_000
    ilc_gain: float = 0.5
    ilc_smooth_mm: float = 2.0
    # -- plant-floor events on MQTT (service/events.py) ------------------------------------
    mqtt_url: str | None = None
    mqtt_site: str = "site"
    mqtt_username: str | None = None
    mqtt_password: str | None = None
    mqtt_ca_file: str | None = None
    mqtt_cert_file: str | None = None
    mqtt_key_file: str | None = None
    mqtt_client_id: str | None = None
    pass_tolerance_mm: float | None = None
    # -- the cells on OPC UA (service/opcua.py) --------------------------------------------
    opcua_url: str | None = None
    opcua_anonymous: bool = False
    # -- the operator page's live feed (service/live.py) -----------------------------------
    live_streams_per_key: int = 4
    live_streams_max: int = 32
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.data_dir = Path(self.data_dir).absolute()
        if self.admin_key is not None and len(self.admin_key) < MIN_ADMIN_KEY_CHARS:
            raise ValueError(
                f"LFD_ADMIN_KEY (admin_key) is {len(self.admin_key)} characters: an admin key "
                f"needs at least {MIN_ADMIN_KEY_CHARS} (e.g. 'lfd-deburr keys create --role admin' "
                "makes one)"
            )
        if self.job_workers < 1:
            raise ValueError("job_workers must be >= 1")
        if self.max_sessions_per_key < 1:
            raise ValueError("max_sessions_per_key must be >= 1")
        if not self.step_time_window_s > 0:
            raise ValueError("step_time_window_s must be > 0")
        if self.report_workers < 0:
            raise ValueError("report_workers must be >= 0")
        if not self.job_cancel_poll_s > 0:
            raise ValueError("job_cancel_poll_s must be > 0")
        if not self.key_refresh_s > 0:
            raise ValueError("key_refresh_s must be > 0")
        if self.job_backend not in ("auto", "local", "procrastinate"):
            raise ValueError("job_backend must be auto, local or procrastinate")
        if self.job_max_attempts < 1:
            raise ValueError("job_max_attempts must be >= 1")
        if self.report_plot_chunk < 1:
            raise ValueError("report_plot_chunk must be >= 1")
        if self.advertised_url:
            self.advertised_url = self.advertised_url.rstrip("/")
        if self.instance_id is None:
            import socket
            from urllib.parse import urlsplit

            netloc = urlsplit(self.advertised_url).netloc if self.advertised_url else ""
            self.instance_id = netloc or socket.gethostname()
        if self.session_log_rows < 1:
            raise ValueError("session_log_rows must be >= 1")
        if not 1024 <= self.max_ws_message_bytes <= 16 * MIB:
            raise ValueError("max_ws_message_bytes must be 1 KiB .. 16 MiB")
        if not 1e-5 <= self.gil_switch_s <= 0.1:
            raise ValueError("gil_switch_s must be 1e-5 .. 0.1 s")
        if self.api_concurrency < 1:
            raise ValueError("api_concurrency must be >= 1")
        if not 0 < self.api_share <= 1:
            raise ValueError("api_share must be in (0, 1]")
        if not self.api_burst_s >= 0:
            raise ValueError("api_burst_s must be >= 0")
        if not self.api_hold_s > 0:
            raise ValueError("api_hold_s must be > 0")
        if self.api_queue < 0:
            raise ValueError("api_queue must be >= 0")
        if not -20 <= self.loop_nice <= 19:
            raise ValueError("loop_nice must be -20 .. 19")
        if not 0 <= self.loop_realtime <= 49:
            raise ValueError("loop_realtime must be 0 (off) or a SCHED_FIFO priority 1 .. 49")
        if not 0 < self.ilc_gain <= 1:
            raise ValueError("ilc_gain must be in (0, 1]")
        if not self.ilc_smooth_mm > 0:
            raise ValueError("ilc_smooth_mm must be > 0")
        if not 0 <= self.job_nice <= 19:
            raise ValueError("job_nice must be 0 .. 19")
        if self.job_blas_threads < 1:
            raise ValueError("job_blas_threads must be >= 1")
        if self.job_heartbeat_s is None:
            self.job_heartbeat_s = min(5.0, self.job_lease_s / 4)
        if not 0 < self.job_heartbeat_s < self.job_lease_s:
            raise ValueError("need 0 < job_heartbeat_s < job_lease_s")
        if self.live_streams_per_key < 1:
            raise ValueError("LFD_LIVE_STREAMS_PER_KEY (live_streams_per_key) must be >= 1")
        if self.live_streams_max < 1:
            raise ValueError("LFD_LIVE_STREAMS_MAX (live_streams_max) must be >= 1")
        self._check_mqtt()
        if not self.opcua_url:
            self.opcua_url = None
        else:
            from service.opcua import parse_opcua_url

            parse_opcua_url(self.opcua_url, "--opcua (LFD_OPCUA_URL)")
        for name in ("event_loop_cpus", "worker_cpus"):
            cpus = getattr(self, name)
            if cpus is not None:
                cpus = sorted({int(c) for c in cpus})
                if not cpus or cpus[0] < 0:
                    raise ValueError(f"{name} must list CPU numbers >= 0")
                setattr(self, name, cpus)

    def _check_mqtt(self) -> None:
        """The event settings: a clear error naming the setting (its variable or option)."""
        if self.pass_tolerance_mm is not None and not (0 < self.pass_tolerance_mm < float("inf")):
            raise ValueError("LFD_PASS_TOLERANCE_MM (pass_tolerance_mm) must be > 0 (mm)")
        if not self.mqtt_url:
            self.mqtt_url = None
            return
        from service.events import check_site, parse_mqtt_url

        target = parse_mqtt_url(self.mqtt_url, "--mqtt (LFD_MQTT_URL)")
        check_site(self.mqtt_site)
        if self.mqtt_password and not self.mqtt_username:
            raise ValueError("LFD_MQTT_PASSWORD is set without LFD_MQTT_USERNAME")
        if (self.mqtt_cert_file is None) != (self.mqtt_key_file is None):
            raise ValueError("LFD_MQTT_CERT_FILE and LFD_MQTT_KEY_FILE go together")
        for name in ("mqtt_ca_file", "mqtt_cert_file", "mqtt_key_file"):
            path = getattr(self, name)
            if path is None:
                continue
            if not target.tls:
                raise ValueError(
                    f"LFD_{name.upper()} is set but {self.mqtt_url!r} is not TLS: use mqtts://"
                )
            if not Path(path).is_file():
                raise ValueError(f"LFD_{name.upper()}: {path} is not a readable file")
        if self.mqtt_client_id is not None and not 1 <= len(self.mqtt_client_id) <= 64:
            raise ValueError("LFD_MQTT_CLIENT_ID must be 1-64 characters")

    @classmethod
    def from_env(cls, data_dir, **overrides) -> Settings:
        """Settings for ``data_dir`` with ``LFD_DATABASE_URL`` / ``LFD_ADMIN_KEY`` applied."""
        env = {
            "database_url": os.environ.get("LFD_DATABASE_URL") or None,
            "admin_key": os.environ.get("LFD_ADMIN_KEY") or None,
        }
        for name in ("max_upload_bytes", "session_idle_s", "job_workers", "max_sessions_per_key"):
            value = _env(name, float if name == "session_idle_s" else int)
            if value is not None:
                env[name] = value
        for name, kind in (
            ("max_unpacked_bytes", int),
            ("max_zip_ratio", float),
            ("validate_memory_bytes", int),
            ("validate_timeout_s", float),
            ("validate_workers", int),
            ("max_ws_message_bytes", int),
            ("gil_switch_s", float),
            ("api_concurrency", int),
            ("api_queue", int),
            ("api_share", float),
            ("api_burst_s", float),
            ("api_hold_s", float),
            ("loop_nice", int),
            ("loop_realtime", int),
            ("live_streams_per_key", int),
            ("live_streams_max", int),
        ):
            value = _env(name, kind)
            if value is not None:
                env[name] = value
        env.update(_job_env())
        for name in (
            "mqtt_url",
            "mqtt_site",
            "mqtt_username",
            "mqtt_password",
            "mqtt_ca_file",
            "mqtt_cert_file",
            "mqtt_key_file",
            "mqtt_client_id",
            "opcua_url",
        ):
            value = os.environ.get(f"LFD_{name.upper()}")
            if value:
                env[name] = value
        value = _env("pass_tolerance_mm", float)
        if value is not None:
            env["pass_tolerance_mm"] = value
        env.update({k: v for k, v in overrides.items() if v is not None})
        return cls(data_dir=data_dir, **env)

    @property
    def url(self) -> str:
        """The effective database URL."""
        return self.database_url or f"sqlite:///{self.data_dir / 'lfd.sqlite3'}"

    @property
    def backend(self) -> str:
        """The job backend in force: ``"local"`` or ``"procrastinate"``."""
        if self.job_backend != "auto":
            return self.job_backend
        return "procrastinate" if self.url.startswith("postgresql") else "local"

    @property
    def blob_dir(self) -> Path:
        """Root of the content-addressed blob store."""
        return self.data_dir / "blobs"

    @property
    def scratch_dir(self) -> Path:
        """Temporary upload and job directories (same filesystem as the blobs). With the
        task engine several instances and workers share the data directory: each gets a
        directory of its own (start-up empties it), ``tmp/<instance id>``."""
        if self.backend == "procrastinate":
            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in self.instance_id)
            return self.data_dir / "tmp" / safe
        return self.data_dir / "tmp"

    @property
    def admin_key_file(self) -> Path:
        """Where ``serve`` writes a generated admin key (mode 0600)."""
        return self.data_dir / "admin.key"
