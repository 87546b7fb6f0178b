"""The cells on OPC UA (docs/deploy.md, "Connecting a plant's MES (OPC UA)"): each cell's
state, running session, last pass, feedforward versions and alarms as variables of one
object per cell, for an MES or SCADA that speaks OPC UA.

The server (asyncua) runs in the service's process, on a thread and an event loop of its
own: the cell state is the service's memory (the open sessions' counters, which no other
process sees), read from that thread at :data:`REFRESH_HZ`; nothing here runs on, or waits
in, the per-cycle path. The alarm and state rules are the MQTT events' own
(:func:`service.events.scan_alarms`, :func:`service.events.cell_states`), applied to a
``seen`` table of this thread's. Facts that live in the database (the cells of the stored
calibrations, feedforward versions, the report of a pass) are read once a second in a
worker thread of this loop.

Security: endpoint ``Basic256Sha256`` Sign&Encrypt only, with a self-signed server
certificate and key made at first start in ``<data dir>/opcua/``; a session's user token
is a user name (anything, e.g. ``key``) and a password that is a service API key, looked up
in the service's :class:`~service.auth.KeyRing` (revoked keys refused at once). Anonymous
sessions are refused unless ``opcua_anonymous``. Every key may read; calling a method
needs a role that may open sessions, and :meth:`CellServer.close_session` admits the key
that opened the session or an admin key, as ``DELETE /v1/sessions/{id}`` does
(:func:`service.sessions.may_close`).
"""

from __future__ import annotations

import asyncio
import contextvars
import datetime as _dt
import ipaddress
import json
import logging
import math
import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel

from service import events
from service.endpoints import parse_endpoint

__all__ = [
    "NAMESPACE",
    "REFRESH_HZ",
    "VARIABLES",
    "ALARMS",
    "OpcUaTarget",
    "parse_opcua_url",
    "node_id",
    "remember_pass",
    "StoredPass",
    "stored_passes",
    "newest_passes",
    "cell_values",
    "ensure_certificate",
    "CellServer",
]

log = logging.getLogger("service.opcua")

#: the namespace of our nodes (its index is the server's NamespaceArray position of it)
NAMESPACE = "urn:lfd-deburr:cells"
#: how often the variables are refreshed from the service's state (Hz)
REFRESH_HZ = 10.0
#: how often the database facts (cells, feedforward versions, reports) are read (s)
FACTS_EVERY_S = 1.0
#: roles whose keys may call methods (the roles that open sessions; admin always)
CALL_ROLES = frozenset(("admin", "engineer", "controller"))
#: how long a new certificate is valid (days): a plant trusts it once, for years
CERT_DAYS = 3650

#: alarm variable → the session flags that raise it (service.events.ALARM_FLAGS)
ALARMS: dict[str, tuple[str, ...]] = {
    "LimitHolding": ("force_limit",),
    "StaleSensor": ("stale",),
    "FaultedSensor": ("invalid_input", "sensor_error"),
    "BeyondForceRange": ("extrapolating",),
    "ModelRefused": ("model_error",),
}

#: each cell's variables: path under ``cells/<cell>/`` → (OPC UA type, meaning). An absent
#: value is "" (String), -1 (Int32/Int64) or NaN (Double).
VARIABLES: dict[str, tuple[str, str]] = {
    "Name": ("String", "the cell (its calibration profile's cell_name, as in the MQTT topics)"),
    "State": ("String", "idle, running, holding or faulted (the MQTT state topic's)"),
    "Session/Id": ("String", "the running session (REST /v1/sessions/{id}); '' when idle"),
    "Session/Policy": ("String", "its policy (dmp-l, dmp-al, skill, a baseline)"),
    "Session/ModelId": ("String", "its model"),
    "Session/Cycles": ("Int64", "control cycles integrated so far"),
    "Session/Flags": ("String", "cycles carrying each flag so far (JSON object)"),
    "Session/P99Us": ("Double", "policy step time p99 so far (µs)"),
    "Session/FeedforwardVersion": ("Int32", "the feedforward version it runs with (iterate)"),
    "LastPass/SessionId": ("String", "the session of the cell's last pass with a scan"),
    "LastPass/DatasetId": ("String", "the deflection dataset derived from it"),
    "LastPass/ModelId": ("String", "its model"),
    "LastPass/Time": ("String", "when its scan was posted (ISO 8601, UTC)"),
    "LastPass/Points": ("Int32", "samples of its error profile e(y)"),
    "LastPass/MeanMm": ("Double", "mean form error (mm)"),
    "LastPass/RmsMm": ("Double", "RMS form error (mm)"),
    "LastPass/MaxAbsMm": ("Double", "largest |e| (mm)"),
    "LastPass/AngleMeanDeg": ("Double", "mean line angle of the profile (deg)"),
    "LastPass/AngleMaxAbsDeg": ("Double", "largest |line angle| (deg)"),
    "LastPass/ToleranceMm": ("Double", "the tolerance it is judged against (mm)"),
    "LastPass/Verdict": ("String", "PASS or FAIL (max |e| against the tolerance); '' without"),
    "LastPass/ReportId": ("String", "the newest report over its dataset, if any"),
    "Feedforward/ModelId": ("String", "the model of the cell (its session's, else last pass's)"),
    "Feedforward/ModelVersion": ("Int32", "the model's feedforward version"),
    "Feedforward/CellVersion": ("Int32", "the cell's feedforward version of that model"),
    "Alarms/Active": ("String", "the active alarm flags, comma-separated"),
    **{
        f"Alarms/{name}": ("Boolean", "flags " + ", ".join(flags) + " seen in the last second")
        for name, flags in ALARMS.items()
    },
}
_GROUPS = ("Session", "LastPass", "Feedforward", "Alarms")

#: the caller of the request being processed (set by :class:`_Rules` per request, read by
#: the methods: asyncua processes one connection's requests in order in one task)
_CALLER: contextvars.ContextVar = contextvars.ContextVar("opcua_caller", default=None)


# -- configuration -------------------------------------------------------------------------
class OpcUaTarget(BaseModel):
    """Where the OPC UA server listens (from ``--opcua`` / ``LFD_OPCUA_URL``)."""

    host: str
    port: int

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"opc.tcp://{host}:{self.port}"


def parse_opcua_url(url: str, name: str = "--opcua") -> OpcUaTarget:
    """``opc.tcp://HOST:PORT`` (4840 without a port).

    Raises
    ------
    ValueError
        Naming ``name`` and what is wrong.
    """
    _, host, port = parse_endpoint(
        url,
        name,
        {"opc.tcp": 4840},
        "opc.tcp://HOST:PORT",
        f"{url!r} has credentials; clients log in with API keys",
    )
    return OpcUaTarget(host=host, port=port)


def node_id(cell: str, path: str = "") -> str:
    """The string node id of cell ``cell``'s object (``cells/<cell>``) or of one of its
    variables or methods (``cells/<cell>/<path>``), in namespace :data:`NAMESPACE`."""
    base = f"cells/{events.topic_level(cell)}"
    return f"{base}/{path}" if path else base


# -- what is shown -------------------------------------------------------------------------
def remember_pass(state, cell: str, result) -> None:
    """Keep ``result`` (the :class:`service.events.PassResultEvent` of
    :func:`service.events.pass_result`, the figures MQTT publishes) as cell ``cell``'s last
    pass: shown at once, before the database's copy (:func:`stored_passes`) is read."""
    state.last_passes[events.topic_level(cell)] = {"result": result, "cell": cell}


@dataclass(frozen=True)
class StoredPass:
    """A pass's result as its session's row keeps it (``summary.pass_result``, written by
    the scan on whichever instance ran the pass): the ids, ``time`` (ISO 8601) and
    :data:`service.events.PASS_FIGURES`, by the names of
    :class:`service.events.PassResultEvent` (mm, deg), which :func:`cell_values` shows."""

    session_id: str
    dataset_id: str
    model_id: str | None
    time: str
    points: int
    y_min_mm: float | None
    y_max_mm: float | None
    mean_mm: float | None
    rms_mm: float | None
    max_abs_mm: float | None
    angle_mean_deg: float | None
    angle_max_abs_deg: float | None
    tolerance_mm: float | None
    verdict: str | None


#: sessions with a pass result read per refresh of the database facts (once a second, in
#: the server's process: kept small, it shares the interpreter with the step path), newest
#: first: each cell's newest is among them unless this many newer passes ran elsewhere since
STORED_PASSES = 200


def stored_passes(db) -> dict[str, dict]:
    """Each cell's newest pass in the database (cell's topic level → ``{"result":
    StoredPass, "cell"}``, as :func:`remember_pass` keeps them): what every instance shows,
    the passes of sessions on other instances and from before a restart included."""
    from sqlalchemy import select

    from service.storage.models import SessionRow

    out: dict[str, dict] = {}
    # the five columns it reads, not whole rows (a session's row holds its settings, its
    # summary and more)
    rows = db.execute(
        select(
            SessionRow.id,
            SessionRow.model_id,
            SessionRow.derived_dataset_id,
            SessionRow.settings,
            SessionRow.summary,
        )
        .where(SessionRow.derived_dataset_id.is_not(None))
        .order_by(SessionRow.closed.desc(), SessionRow.id.desc())
        .limit(STORED_PASSES)
    )
    for row in rows:
        result = (row.summary or {}).get("pass_result")
        if not isinstance(result, dict):
            continue
        cell = events.session_cell(row)
        level = events.topic_level(cell)
        if level in out:
            continue
        try:
            stored = StoredPass(
                session_id=row.id,
                dataset_id=str(result.get("dataset_id") or row.derived_dataset_id),
                model_id=row.model_id,
                time=str(result.get("time") or ""),
                **{k: result.get(k) for k in events.PASS_FIGURES if k != "points"},
                points=int(result.get("points") or 0),
            )
        except (TypeError, ValueError):  # a summary of another version: not shown
            continue
        out[level] = {"result": stored, "cell": cell}
    return out


def newest_passes(stored: dict, remembered: dict) -> dict:
    """Per cell, the newer of the database's pass (:func:`stored_passes`) and the one this
    instance remembered (:func:`remember_pass`), by their ``time``."""
    out = dict(stored)
    for level, kept in remembered.items():
        other = out.get(level)
        if other is None or kept["result"].time >= other["result"].time:
            out[level] = kept
    return out


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _int(v) -> int:
    return -1 if v is None else int(v)


def cell_values(cell: str, shown, seen: dict, last_pass, facts: dict) -> dict:
    """The variables of cell ``cell`` (path → value, :data:`VARIABLES`).

    Parameters
    ----------
    cell : str
        The cell's topic level.
    shown : tuple or None
        ``(state event, session)`` from :func:`service.events.cell_states`; None: idle.
    seen : dict
        :func:`service.events.scan_alarms`' table (the session's flag counts so far).
    last_pass : dict or None
        What :func:`remember_pass` kept.
    facts : dict
        The database facts of the cell: ``model_version``, ``cell_version``, ``report_id``.
    """
    v: dict = {"Name": cell}
    session = None if shown is None else shown[1]
    if session is None:
        v["State"] = "idle"
        alarms: list[str] = []
        v.update(
            {
                "Session/Id": "",
                "Session/Policy": "",
                "Session/ModelId": "",
                "Session/Cycles": -1,
                "Session/Flags": "{}",
                "Session/P99Us": math.nan,
                "Session/FeedforwardVersion": -1,
            }
        )
    else:
        event = shown[0]
        alarms = list(event.alarms)
        v["State"] = event.state
        summary = session.summary()  # O(1) in the session's size (a histogram)
        v.update(
            {
                "Session/Id": session.id,
                "Session/Policy": event.policy or "",
                "Session/ModelId": event.model_id or "",
                "Session/Cycles": int(summary["cycles"]),
                "Session/Flags": json.dumps(summary["flags"], sort_keys=True),
                "Session/P99Us": events.latency_p99(summary),
                "Session/FeedforwardVersion": _int(session.info.get("feedforward_version")),
            }
        )
    result = None if last_pass is None else last_pass["result"]
    v.update(
        {
            "LastPass/SessionId": "" if result is None else result.session_id,
            "LastPass/DatasetId": "" if result is None else result.dataset_id,
            "LastPass/ModelId": "" if result is None else result.model_id or "",
            "LastPass/Time": "" if result is None else result.time,
            "LastPass/Points": -1 if result is None else result.points,
            "LastPass/MeanMm": math.nan if result is None else _num(result.mean_mm),
            "LastPass/RmsMm": math.nan if result is None else _num(result.rms_mm),
            "LastPass/MaxAbsMm": math.nan if result is None else _num(result.max_abs_mm),
            "LastPass/AngleMeanDeg": math.nan if result is None else _num(result.angle_mean_deg),
            "LastPass/AngleMaxAbsDeg": (
                math.nan if result is None else _num(result.angle_max_abs_deg)
            ),
            "LastPass/ToleranceMm": math.nan if result is None else _num(result.tolerance_mm),
            "LastPass/Verdict": "" if result is None else result.verdict or "",
            "LastPass/ReportId": facts.get("report_id") or "",
            "Feedforward/ModelId": facts.get("model_id") or "",
            "Feedforward/ModelVersion": _int(facts.get("model_version")),
            "Feedforward/CellVersion": _int(facts.get("cell_version")),
            "Alarms/Active": ",".join(alarms),
        }
    )
    for name, flags in ALARMS.items():
        v[f"Alarms/{name}"] = any(f in alarms for f in flags)
    return v


def _model_of(shown, last_pass) -> tuple[str | None, str | None]:
    """(model id, its feedforward's cell key) of a cell: its session's, else its last
    pass's."""
    if shown is not None and shown[1].info.get("model_id"):
        return shown[1].info["model_id"], shown[1].cell
    if last_pass is not None and last_pass["result"].model_id:
        return last_pass["result"].model_id, last_pass["cell"]
    return None, None


def read_facts(state, wanted: dict) -> tuple[set[str], dict, dict]:
    """The database's part (a worker thread): the cells of the stored calibrations, for
    ``wanted`` (cell → (model id, feedforward cell key, last pass dataset id)) the model's
    and the cell's feedforward versions and the newest report over the pass's dataset, and
    each cell's newest stored pass (:func:`stored_passes`)."""
    from sqlalchemy import select

    from service.routers.sessions import feedforward_id
    from service.storage.models import CalibrationRow, FeedforwardRow, ModelRow, ReportRow

    facts: dict = {}
    with state.db() as db:
        cells = {events.topic_level(c) for c in db.scalars(select(CalibrationRow.cell_name))}
        datasets = {w[2] for w in wanted.values() if w[2]}
        reports: dict[str, str] = {}
        if datasets:
            # the newest reports first: a pass's report is written after its scan
            for rid, request in db.execute(
                select(ReportRow.id, ReportRow.request)
                .order_by(ReportRow.created.desc())
                .limit(200)
            ):
                for scan in (request or {}).get("scans") or []:
                    ds = scan.get("dataset_id") if isinstance(scan, dict) else None
                    if ds in datasets and ds not in reports:
                        reports[ds] = rid
        for cell, (model_id, ff_cell, dataset_id) in wanted.items():
            f: dict = {"model_id": model_id, "report_id": reports.get(dataset_id or "")}
            if model_id:
                row = db.get(ModelRow, model_id)
                f["model_version"] = None if row is None else row.feedforward_version
                ff = db.get(FeedforwardRow, feedforward_id(model_id, ff_cell or "default"))
                f["cell_version"] = None if ff is None else ff.version
            facts[cell] = f
        passes = stored_passes(db)
    return cells, facts, passes


# -- certificates --------------------------------------------------------------------------
def ensure_certificate(folder: Path, app_uri: str, hosts: list[str]) -> tuple[Path, Path]:
    """The server's certificate (DER) and private key (PEM, mode 0600) in ``folder``, made
    on first start (RSA 2048, self-signed, :data:`CERT_DAYS` days); a certificate that
    expired or names another application URI is made anew with the same key.

    Returns
    -------
    (certificate path, key path)
    """
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    folder.mkdir(parents=True, exist_ok=True)
    cert_path, key_path = folder / "server-cert.der", folder / "server-key.pem"
    if key_path.is_file():
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    else:
        key = cert_gen.generate_private_key()
        fd = os.open(key_path.with_suffix(".tmp"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(cert_gen.dump_private_key_as_pem(key))
        os.replace(key_path.with_suffix(".tmp"), key_path)
        cert_path.unlink(missing_ok=True)  # a new key: its certificate too
    if cert_path.is_file():
        cert = x509.load_der_x509_certificate(cert_path.read_bytes())
        try:
            uris = cert.extensions.get_extension_for_class(
                x509.SubjectAlternativeName
            ).value.get_values_for_type(x509.UniformResourceIdentifier)
        except x509.ExtensionNotFound:
            uris = []
        fresh = cert.not_valid_after_utc > _dt.datetime.now(_dt.UTC) + _dt.timedelta(days=1)
        if fresh and app_uri in uris and cert.public_key() == key.public_key():
            return cert_path, key_path
    names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(app_uri)]
    for host in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    cert = cert_gen.generate_self_signed_app_certificate(
        key,  # type: ignore[arg-type]
        "lfd-deburr",
        {"organizationName": "lfd-deburr"},
        names,
        extended=[ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
        days=CERT_DAYS,
    )
    cert_path.with_suffix(".tmp").write_bytes(cert.public_bytes(Encoding.DER))
    os.replace(cert_path.with_suffix(".tmp"), cert_path)
    log.info("OPC UA server certificate made: %s", cert_path)
    return cert_path, key_path


# -- users and rights ----------------------------------------------------------------------
def _users(keys, anonymous: bool):
    from asyncua.crypto.permission_rules import User, UserRole

    @dataclass
    class KeyUser(User):
        principal: object = None

    class Users:
        """user name: anything; password: an API key (the service's key ring)."""

        def get_user(self, iserver, username=None, password=None, certificate=None):
            if password:
                principal = keys.lookup(password)
                if principal is None:
                    log.warning("OPC UA login refused: unknown or revoked key")
                    return None
                return KeyUser(role=UserRole.User, name=principal.key_id, principal=principal)
            if username is None and certificate is None and anonymous:
                return KeyUser(role=UserRole.User, name="anonymous")
            return None

    return Users()


def _rules(keys):
    """Reads for every user; method calls for keys of :data:`CALL_ROLES`; writes for none
    (no variable is writable); a key revoked since its session began is refused at once."""
    from asyncua import ua
    from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset

    read = {ua.NodeId(t) for t in USER_TYPES} - {
        ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary),
        ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary),
    }
    call = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)

    class Rules(PermissionRuleset):
        def check_validity(self, user, action_type_id, body):
            principal = getattr(user, "principal", None)
            if principal is not None and principal.key_hash in keys.revoked:
                return False
            _CALLER.set(principal)
            if action_type_id in read:
                return True
            return (
                action_type_id == call and principal is not None and (principal.role in CALL_ROLES)
            )

    return Rules()


# -- the server ----------------------------------------------------------------------------
class CellServer:
    """The OPC UA server of the cells (a thread and an event loop of its own).

    Parameters
    ----------
    state : service.app.AppState
        The service's state (sessions, keys, database, settings).
    service_loop : asyncio.AbstractEventLoop
        The service's event loop: a session is closed there (the registry is its).
    """

    def __init__(self, state, service_loop):
        self.state = state
        self.service_loop = service_loop
        self.target = parse_opcua_url(state.settings.opcua_url)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.idx = 0
        self._cells: dict[str, dict] = {}  # cell → {"values": last written, "nodes": ...}
        self._shown: dict = {}
        #: refreshes done (for tests and logs)
        self.refreshes = 0

    def start(self, timeout: float = 120.0) -> None:
        """Start listening; raises what stopped it (e.g. the port is taken)."""
        self._thread = threading.Thread(target=self._run, daemon=True, name="lfd-opcua")
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"OPC UA server did not start within {timeout:g} s")
        if self._error is not None:
            raise RuntimeError(
                f"--opcua {self.target.url}: cannot serve ({type(self._error).__name__}: "
                f"{self._error})"
            ) from self._error

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(30)

    def _run(self) -> None:
        # below the event loop thread: the sessions' answers first
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except OSError:
            pass
        logging.getLogger("asyncua").setLevel(logging.WARNING)
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._main())
        except BaseException as exc:
            if not self._ready.is_set():
                self._error = exc
            else:
                log.exception("OPC UA server")
        finally:
            self._ready.set()
            loop.close()

    async def _main(self) -> None:
        from asyncua import Server, ua

        settings = self.state.settings
        self._stop = asyncio.Event()
        server = Server(user_manager=_users(self.state.keys, settings.opcua_anonymous))
        await server.init()
        server.set_endpoint(self.target.url)
        server.set_server_name("lfd-deburr")
        app_uri = f"urn:lfd-deburr:{events.topic_level(settings.instance_id)}"
        await server.set_application_uri(app_uri)
        server.set_security_policy(
            [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt],
            permission_ruleset=_rules(self.state.keys),
        )
        tokens: list = [ua.UserNameIdentityToken]
        if settings.opcua_anonymous:
            tokens.append(ua.AnonymousIdentityToken)
        server.set_identity_tokens(tokens)
        hosts = [self.target.host, "localhost", socket.gethostname()]
        cert, key = await asyncio.to_thread(
            ensure_certificate, settings.data_dir / "opcua", app_uri, hosts
        )
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        self.idx = await server.register_namespace(NAMESPACE)
        self.server = server
        self.folder = await server.nodes.objects.add_folder(
            ua.NodeId("cells", self.idx), ua.QualifiedName("Cells", self.idx)
        )
        async with server:
            log.info("OPC UA server on %s (Basic256Sha256 SignAndEncrypt)", self.target.url)
            self._ready.set()
            await self._refresh_loop()

    async def _refresh_loop(self) -> None:
        assert self._stop is not None
        seen: dict = {}
        facts: dict = {}
        stored: set[str] = {"default"}
        stored_pass: dict = {}
        next_facts = 0.0
        facts_task: asyncio.Future | None = None
        failing = False
        while not self._stop.is_set():
            try:
                sessions = list(self.state.sessions.sessions.values())  # a snapshot
                events.scan_alarms(seen, sessions, time.monotonic())
                shown = events.cell_states(seen, sessions)
                self._shown = shown
                if facts_task is not None and facts_task.done():
                    stored_now, facts, stored_pass = facts_task.result()
                    stored = stored_now | {"default"}
                    facts_task = None
                passes = newest_passes(stored_pass, dict(self.state.last_passes))
                cells = stored | set(shown) | set(passes)
                if facts_task is None and time.monotonic() >= next_facts:
                    wanted = {}
                    for cell in cells:
                        model_id, ff_cell = _model_of(shown.get(cell), passes.get(cell))
                        last = passes.get(cell)
                        wanted[cell] = (
                            model_id,
                            ff_cell,
                            None if last is None else last["result"].dataset_id,
                        )
                    facts_task = asyncio.ensure_future(
                        asyncio.to_thread(read_facts, self.state, wanted)
                    )
                    next_facts = time.monotonic() + FACTS_EVERY_S
                for cell in sorted(cells):
                    values = cell_values(
                        cell, shown.get(cell), seen, passes.get(cell), facts.get(cell, {})
                    )
                    await self._write(cell, values)
                self.refreshes += 1
                failing = False
            except Exception:
                if facts_task is not None and facts_task.done():
                    facts_task = None  # the database away: asked again next time
                if not failing:
                    log.exception("OPC UA refresh")
                failing = True
            try:
                await asyncio.wait_for(self._stop.wait(), 1.0 / REFRESH_HZ)
            except TimeoutError:
                pass

    async def _write(self, cell: str, values: dict) -> None:
        from asyncua import ua

        entry = self._cells.get(cell)
        if entry is None:
            entry = self._cells[cell] = await self._add_cell(cell)
        last = entry["values"]
        for path, value in values.items():
            old = last.get(path)
            same = old == value or (
                isinstance(value, float)
                and isinstance(old, float)
                and math.isnan(value)
                and math.isnan(old)
            )
            if same:
                continue
            kind = getattr(ua.VariantType, VARIABLES[path][0])
            await self.server.write_attribute_value(
                entry["nodes"][path], ua.DataValue(ua.Variant(value, kind))
            )
            last[path] = value

    async def _add_cell(self, cell: str) -> dict:
        from asyncua import ua

        idx = self.idx
        obj = await self.folder.add_object(
            ua.NodeId(node_id(cell), idx), ua.QualifiedName(cell, idx)
        )
        parents = {"": obj}
        for group in _GROUPS:
            parents[group] = await obj.add_object(
                ua.NodeId(node_id(cell, group), idx), ua.QualifiedName(group, idx)
            )
        nodes = {}
        for path, (kind, meaning) in VARIABLES.items():
            group, _, name = path.rpartition("/")
            vt = getattr(ua.VariantType, kind)
            initial = {"String": "", "Int32": -1, "Int64": -1, "Double": math.nan}.get(kind, False)
            var = await parents[group].add_variable(
                ua.NodeId(node_id(cell, path), idx),
                ua.QualifiedName(name, idx),
                ua.Variant(initial, vt),
                varianttype=vt,
            )
            await var.write_attribute(
                ua.AttributeIds.Description,
                ua.DataValue(ua.Variant(ua.LocalizedText(meaning), ua.VariantType.LocalizedText)),
            )
            nodes[path] = var.nodeid

        async def close(parent):
            return await self.close_session(cell)

        await obj.add_method(
            ua.NodeId(node_id(cell, "CloseSession"), idx),
            ua.QualifiedName("CloseSession", idx),
            close,
            [],
            [ua.VariantType.String],
        )
        return {"values": {}, "nodes": nodes}

    async def close_session(self, cell: str):
        """``CloseSession()`` on cell ``cell``'s object: close its running session as
        ``DELETE /v1/sessions/{id}`` would (the key that opened it, or an admin key); its id.
        """
        from asyncua import ua

        from service.sessions import may_close

        who = _CALLER.get()
        shown = self._shown.get(cell)
        session = None if shown is None else shown[1]
        if who is None or self.state.keys.lookup_hash(who.key_hash) is None:
            return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)
        if session is None or not session.open:
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)
        if not may_close(who, session):
            return ua.StatusCode(ua.StatusCodes.BadUserAccessDenied)

        async def close_there():  # on the service's loop, as the REST route's close
            if not session.open:
                return False
            await self.state.sessions.close(self.state, session, "closed")
            return True

        done = asyncio.run_coroutine_threadsafe(close_there(), self.service_loop)
        if not await asyncio.wrap_future(done):
            return ua.StatusCode(ua.StatusCodes.BadInvalidState)
        log.info("OPC UA: session %s closed by key %s", session.id, who.key_id)
        return [ua.Variant(session.id, ua.VariantType.String)]
