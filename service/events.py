"""Plant-floor events on MQTT (docs/deploy.md, "Connecting a plant's MES"): each cell's
state and every pass's result, session and model events, alarms.

A cause and its event are one database transaction: the route that opens a session, the
close that stores its summary, the scan that derives a pass's dataset, the job that
makes a model ready and the one that makes a report over a pass's dataset ready each add an :class:`~service.storage.models.OutboxRow` to the
transaction that records the cause (:func:`record`). A :class:`Publisher` thread drains
the outbox in id order, one QoS 1 message at a time, and deletes a row only once the
broker acknowledged it (PUBACK): while the broker is away the rows wait, and they are
delivered in order when it is back (at least once: a message whose PUBACK was lost is
sent again; ``event_id`` tells a consumer it saw it already).

Alarms and the holding/faulted states come from the sessions' flag counts, read by
:func:`watch` on the event loop at :data:`WATCH_HZ` (a few integer compares per session);
its rows are written in a thread. Nothing here runs on, or waits in, the per-cycle path:
a step touches no broker and no database.

Topics: ``lfd/<site>/<cell>/<kind>`` with kind one of :data:`KINDS`; a cell is the
``cell_name`` of the calibration profile a session (or a model's training) used, the
default profile's ``default`` without one (:func:`topic_level` makes it a topic level).
"""

from __future__ import annotations

import asyncio
import datetime as _dt
import json
import logging
import math
import re
import ssl
import threading
import time
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from service.endpoints import parse_endpoint

__all__ = [
    "PASS_FIGURES",
    "KINDS",
    "MqttTarget",
    "parse_mqtt_url",
    "topic_level",
    "record",
    "Publisher",
    "watch",
    "CellStateEvent",
    "SessionOpenedEvent",
    "SessionClosedEvent",
    "PassResultEvent",
    "PassReportEvent",
    "AlarmEvent",
    "ModelReadyEvent",
    "EVENT_MODELS",
    "ALARM_FLAGS",
    "state_of",
    "scan_alarms",
    "cell_states",
]

log = logging.getLogger("service.events")

#: the topic suffixes (``lfd/<site>/<cell>/<kind>``); only ``state`` is retained
KINDS = (
    "state",
    "session/opened",
    "session/closed",
    "pass/result",
    "pass/report",
    "alarm",
    "model/ready",
)
#: how often :func:`watch` reads the sessions' flags (Hz)
WATCH_HZ = 10.0
#: an alarm whose flag was not seen for this long (s) is cleared
ALARM_CLEAR_S = 1.0
#: flag → (alarm, the cell state it puts a running session in)
ALARM_FLAGS = {
    "force_limit": "holding",  # at or above the cell's force limit: no compensation
    "stale": "holding",  # the measurement's time did not advance
    "invalid_input": "faulted",  # an unusable measurement
    "sensor_error": "faulted",  # the sensor marked its sample unusable
    "model_error": "faulted",  # the model failed to evaluate (refused)
    "extrapolating": None,  # beyond the trained force range: an alarm, state stays
}
#: longest broker wait for one PUBACK before the connection is dropped and made anew (s)
ACK_TIMEOUT_S = 10.0
#: OpenSSL's verify codes of a certificate that names another host or IP address
_NAME_MISMATCH = (62, 64)
#: rows read from the outbox at once
BATCH = 100
_LEVEL = re.compile(r"[^A-Za-z0-9._-]")


# -- payloads (their JSON Schemas are the AsyncAPI document's: service.asyncapi) ----------
class _Event(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False, extra="forbid")

    event_id: int = Field(
        0,
        description="the outbox row's id: increases with every event of this service; a "
        "repeat (a redelivery after a lost PUBACK) has the id seen already",
    )
    site: str = Field("", description="the site name (``--mqtt-site``)")
    cell: str = Field(description="the cell (its calibration profile's cell_name)")
    time: str = Field(description="when the cause was recorded (ISO 8601, UTC)")


class CellStateEvent(_Event):
    """A cell's state (retained: a subscriber gets the latest at once)."""

    type: Literal["state"] = "state"
    state: Literal["idle", "running", "holding", "faulted"] = Field(
        description="idle: no open session; running: a session is open; holding: its "
        "answers hold (force limit, stale measurements); faulted: a sensor or the model "
        "fails (invalid input, sensor error, model error)"
    )
    session_id: str | None = Field(None, description="the session running, if any")
    policy: str | None = Field(None, description="its policy")
    model_id: str | None = Field(None, description="its model")
    alarms: list[str] = Field(default_factory=list, description="alarms active now")


class SessionOpenedEvent(_Event):
    """A correction session opened on the cell."""

    type: Literal["session/opened"] = "session/opened"
    session_id: str = Field(description="the session (REST: /v1/sessions/{id})")
    policy: str = Field(description="its policy (dmp-l, dmp-al, skill, a baseline)")
    model_id: str | None = Field(None, description="the model driving it, if any")
    key_id: str = Field(description="the key that opened it")
    dt: float = Field(description="control period (s)")
    learning: str | None = Field(None, description="'iterate' when it learns u(y)")
    feedforward_version: int | None = Field(
        None, description="the model's feedforward version it runs with (iterate)"
    )


class SessionClosedEvent(_Event):
    """A session closed (by its client, idle expiry, a revoked key, shut-down)."""

    type: Literal["session/closed"] = "session/closed"
    session_id: str = Field(description="the session")
    status: str = Field(description="closed, expired or revoked")
    cycles: int = Field(description="integrated control cycles")
    flags: dict[str, int] = Field(description="cycles carrying each flag")
    p99_us: float = Field(description="policy step time p99 (µs)")
    duration_s: float = Field(description="open to close (s)")


#: the figures of a pass's result (a :class:`PassResultEvent`'s) its session's summary keeps
#: (``pass_result``, with ``dataset_id`` and ``time``): what the operator page and every
#: instance's OPC UA read back (mm, deg)
PASS_FIGURES = (
    "points",
    "y_min_mm",
    "y_max_mm",
    "mean_mm",
    "rms_mm",
    "max_abs_mm",
    "angle_mean_deg",
    "angle_max_abs_deg",
    "tolerance_mm",
    "verdict",
)


class PassResultEvent(_Event):
    """A pass's result: its post-pass scan's error profile e(y) (mm)."""

    type: Literal["pass/result"] = "pass/result"
    session_id: str = Field(description="the pass's session")
    dataset_id: str = Field(description="the deflection dataset derived from the pass")
    model_id: str | None = Field(None, description="the session's model")
    policy: str = Field(description="the session's policy")
    points: int = Field(description="samples of e(y) along the path (0.5 mm bins with points)")
    y_min_mm: float | None = Field(None, description="first sample's path coordinate (mm)")
    y_max_mm: float | None = Field(None, description="last sample's path coordinate (mm)")
    mean_mm: float | None = Field(None, description="mean form error (mm)")
    rms_mm: float | None = Field(None, description="RMS form error (mm)")
    max_abs_mm: float | None = Field(None, description="largest |e| (mm)")
    angle_mean_deg: float | None = Field(
        None, description="mean of the scan's line angles θ(y) (deg; bins with an angle)"
    )
    angle_max_abs_deg: float | None = Field(None, description="largest |θ| (deg)")
    tolerance_mm: float | None = Field(
        None, description="the tolerance the result is judged against (mm), if set"
    )
    verdict: Literal["PASS", "FAIL"] | None = Field(
        None, description="PASS when max |e| <= tolerance_mm; null without a tolerance"
    )
    scan_sha256: str = Field(description="sha256 of the scan file posted")


class PassReportEvent(_Event):
    """A form-error report over a pass's dataset is ready (``POST /v1/reports`` named the
    dataset ``pass/result`` gave): the pass's report id."""

    type: Literal["pass/report"] = "pass/report"
    session_id: str = Field(description="the pass's session")
    dataset_id: str = Field(description="the pass's dataset (its pass/result's dataset_id)")
    report_id: str = Field(description="the report (REST: /v1/reports/{id}, .html, .csv, .json)")


class AlarmEvent(_Event):
    """An alarm raised or cleared on the cell's running session."""

    type: Literal["alarm"] = "alarm"
    alarm: str = Field(description="the flag: " + ", ".join(ALARM_FLAGS))
    state: Literal["raised", "cleared"] = Field(description="raised or cleared")
    session_id: str = Field(description="the session whose answers carry the flag")
    count: int = Field(description="cycles that carried the flag so far in the session")


class ModelReadyEvent(_Event):
    """A model finished training (status ready)."""

    type: Literal["model/ready"] = "model/ready"
    model_id: str = Field(description="the model (REST: /v1/models/{id})")
    kind: str = Field(description="compensation or skill")
    name: str = Field(description="its name")


#: kind → payload model
EVENT_MODELS: dict[str, type[_Event]] = {
    "state": CellStateEvent,
    "session/opened": SessionOpenedEvent,
    "session/closed": SessionClosedEvent,
    "pass/result": PassResultEvent,
    "pass/report": PassReportEvent,
    "alarm": AlarmEvent,
    "model/ready": ModelReadyEvent,
}


# -- configuration -------------------------------------------------------------------------
class MqttTarget(BaseModel):
    """Where the broker is (from ``--mqtt`` / ``LFD_MQTT_URL``)."""

    host: str
    port: int
    tls: bool


def parse_mqtt_url(url: str, name: str = "--mqtt") -> MqttTarget:
    """``mqtt://HOST[:PORT]`` (1883) or ``mqtts://HOST[:PORT]`` (TLS, 8883).

    Raises
    ------
    ValueError
        Naming ``name`` and what is wrong (credentials in the URL are refused: they go in
        ``LFD_MQTT_USERNAME`` / ``LFD_MQTT_PASSWORD``, out of process listings).
    """
    scheme, host, port = parse_endpoint(
        url,
        name,
        {"mqtt": 1883, "mqtts": 8883},
        "mqtt://HOST:PORT",
        "give the broker's user and password as LFD_MQTT_USERNAME and LFD_MQTT_PASSWORD, "
        "not in the URL",
    )
    return MqttTarget(host=host, port=port, tls=scheme == "mqtts")


def check_site(site: str) -> str:
    """A site name usable as one topic level (letters, digits, ``.``, ``_``, ``-``)."""
    if not site or len(site) > 64 or _LEVEL.search(site):
        raise ValueError(
            f"LFD_MQTT_SITE (--mqtt-site): {site!r} must be 1-64 letters, digits, '.', '_' "
            "or '-' (one MQTT topic level)"
        )
    return site


def topic_level(cell: str | None) -> str:
    """A cell name as one MQTT topic level: characters other than letters, digits, ``.``,
    ``_``, ``-`` (the wildcards ``+`` ``#``, the separator ``/``) become ``_``."""
    level = _LEVEL.sub("_", cell or "default")[:100]
    return level or "default"


# -- the outbox ----------------------------------------------------------------------------
def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def enabled(settings) -> bool:
    """Whether this service publishes events (``--mqtt`` given): else no outbox rows."""
    return bool(getattr(settings, "mqtt_url", None))


def record(db, settings, event: _Event) -> None:
    """Add ``event`` to the outbox in ``db``'s transaction (the caller commits it with its
    cause); nothing without ``--mqtt``. The publisher thread is woken once it commits."""
    if not enabled(settings):
        return
    from service.storage.models import OutboxRow

    cell = topic_level(event.cell)
    db.add(
        OutboxRow(
            cell=cell,
            kind=event.type,
            retained=event.type == "state",
            payload=event.model_dump_json(exclude={"event_id", "site"}),
        )
    )
    _WAKE.set()  # early is harmless: the publisher reads what is committed


#: set when an event may be waiting (the publisher also looks every second without it)
_WAKE = threading.Event()


def latency_p99(summary: dict) -> float:
    return float((summary.get("latency_us") or {}).get("p99", 0.0))


def state_of(alarms) -> Literal["running", "holding", "faulted"]:
    """A running session's cell state with ``alarms`` active (:data:`ALARM_FLAGS`):
    faulted over holding over running."""
    states = {ALARM_FLAGS[a] for a in alarms}
    return "faulted" if "faulted" in states else "holding" if "holding" in states else "running"


def _state(cell: str, session_id: str, info: dict, alarms=()) -> CellStateEvent:
    return CellStateEvent(
        cell=cell,
        time=_now(),
        state=state_of(alarms),
        session_id=session_id,
        policy=info.get("policy"),
        model_id=info.get("model_id"),
        alarms=sorted(alarms),
    )


def session_state(session, alarms=()) -> CellStateEvent:
    """The cell state event of a running ``session`` (:class:`service.sessions.LiveSession`)
    with ``alarms`` active: faulted or holding by its alarms (:data:`ALARM_FLAGS`), else
    running."""
    return _state(session.cell, session.id, session.info, alarms)


def idle_state(cell: str) -> CellStateEvent:
    """The state of a cell with no open session."""
    return CellStateEvent(cell=cell, time=_now(), state="idle")


def opened_events(session_id: str, info: dict, key_id: str) -> list[_Event]:
    """The events of a session opening (``info``: its set-up facts, ``cell`` included):
    ``session/opened`` and the cell's state."""
    cell = info.get("cell") or "default"
    return [
        SessionOpenedEvent(
            cell=cell,
            time=_now(),
            session_id=session_id,
            policy=info["policy"],
            model_id=info.get("model_id"),
            key_id=key_id,
            dt=info["dt"],
            learning=info.get("learning"),
            feedforward_version=info.get("feedforward_version"),
        ),
        _state(cell, session_id, info),
    ]


def closed_events(state, session_id: str, status: str, summary: dict) -> list[_Event]:
    """The events of a session closing: ``session/closed`` and the cell's state (running
    on another open session of the cell, else idle)."""
    cell = summary.get("cell") or "default"
    events: list[_Event] = [
        SessionClosedEvent(
            cell=cell,
            time=_now(),
            session_id=session_id,
            status=status,
            cycles=summary["cycles"],
            flags=summary.get("flags", {}),
            p99_us=latency_p99(summary),
            duration_s=summary.get("duration_s", 0.0),
        )
    ]
    others = [
        s
        for s in list(state.sessions.sessions.values())  # a snapshot (the loop changes it)
        if s.id != session_id and s.open and getattr(s, "cell", None) == cell
    ]
    if others:
        events.append(session_state(others[-1]))
    else:
        events.append(idle_state(cell))
    return events


def pass_result(
    settings, cell, session_id, dataset_id, model_id, policy, y, e, scan_sha256, theta=None
) -> PassResultEvent:
    """The result of a pass (its ``pass/result`` event and the cell's ``LastPass`` on OPC
    UA): figures of its scan's error profile ``e`` (mm) at ``y`` (mm) and of its line angles
    ``theta`` (deg, None: no angles); NaN samples (no scan points there) are left out."""
    import numpy as np

    y = np.asarray(y, dtype=float)
    e = np.asarray(e, dtype=float)
    ok = np.isfinite(y) & np.isfinite(e)
    y, e = y[ok], e[ok]
    tolerance = getattr(settings, "pass_tolerance_mm", None)
    figures: dict = {"points": int(e.size)}
    if theta is not None:
        theta = np.asarray(theta, dtype=float)
        theta = theta[np.isfinite(theta)]
        if theta.size:
            figures["angle_mean_deg"] = float(theta.mean())
            figures["angle_max_abs_deg"] = float(np.abs(theta).max())
    if e.size:
        figures.update(
            y_min_mm=float(y.min()),
            y_max_mm=float(y.max()),
            mean_mm=float(e.mean()),
            rms_mm=float(math.sqrt(float(np.mean(e * e)))),
            max_abs_mm=float(np.abs(e).max()),
        )
        if tolerance is not None:
            figures["verdict"] = "PASS" if figures["max_abs_mm"] <= tolerance else "FAIL"
    return PassResultEvent(
        cell=cell,
        time=_now(),
        session_id=session_id,
        dataset_id=dataset_id,
        model_id=model_id,
        policy=policy,
        tolerance_mm=tolerance,
        scan_sha256=scan_sha256,
        **figures,
    )


def session_cell(row) -> str:
    """The cell of a stored session (a ``sessions`` row): the one it ran on."""
    return (row.settings or {}).get("cell") or (row.summary or {}).get("cell") or "default"


def pass_reports(db, row) -> list[PassReportEvent]:
    """The ``pass/report`` events of a ready report (a ``reports`` row): one per scan of
    the report that is a pass's dataset (a session's ``derived_dataset_id``)."""
    from sqlalchemy import select

    from service.storage.models import SessionRow

    datasets = [
        scan.get("dataset_id")
        for scan in (row.request or {}).get("scans") or []
        if isinstance(scan, dict) and scan.get("dataset_id")
    ]
    if not datasets:
        return []
    sessions = db.scalars(
        select(SessionRow)
        .where(SessionRow.derived_dataset_id.in_(datasets))
        .order_by(SessionRow.created)
    )
    return [
        PassReportEvent(
            cell=session_cell(s),
            time=_now(),
            session_id=s.id,
            dataset_id=s.derived_dataset_id,
            report_id=row.id,
        )
        for s in sessions
    ]


def model_ready(row) -> ModelReadyEvent:
    """The ``model/ready`` event of a model row (its calibration's cell)."""
    cell = (row.calibration or {}).get("cell_name") or "default"
    return ModelReadyEvent(
        cell=cell,
        time=_now(),
        model_id=row.id,
        kind=row.kind or "compensation",
        name=row.name,
    )


#: held while a session's close or the alarm watcher records a cell state: a watcher's
#: state of a session that closed meanwhile is dropped, never recorded after its idle
_ORDER = threading.Lock()


def ordered():
    """The lock that orders a cell's state events (see :data:`_ORDER`)."""
    return _ORDER


def write_events(state, events: list[_Event]) -> None:
    """Events whose cause is not a row of ours (alarms): a transaction of their own. A
    running/holding/faulted state of a session closed since it was seen is left out."""
    if not events:
        return
    with _ORDER, state.db() as db:
        live = state.sessions.sessions
        for event in events:
            if isinstance(event, CellStateEvent) and event.session_id is not None:
                session = live.get(event.session_id)
                if session is None or not session.open:
                    continue
            record(db, state.settings, event)
        db.commit()


# -- the alarm watcher (event loop, WATCH_HZ) ----------------------------------------------
class _Seen:
    __slots__ = ("session", "mark", "counts", "last_rise", "active")

    def __init__(self, session):
        self.session = session
        self.mark = (-1, -1)
        self.counts: dict[str, int] = {}
        self.last_rise: dict[str, float] = {}
        self.active: set[str] = set()


def _flag_counts(session) -> dict[str, int]:
    from service.sessions import flag_totals

    return flag_totals(session)


def scan_alarms(seen: dict, sessions, now: float) -> list[_Event]:
    """One look at the open sessions: the alarm and state events since the last look.

    ``seen`` (session id → what was seen) is kept by the caller between looks. A flag
    whose count rose raises its alarm; one that has not risen for :data:`ALARM_CLEAR_S`
    clears it; a session gone (closed) clears its alarms. Cheap when nothing happened: a
    session whose cycle and stale counters did not move is not read further.
    """
    events: list[_Event] = []
    live = {s.id: s for s in sessions if s.open}
    for sid in [sid for sid in seen if sid not in live]:
        entry = seen.pop(sid)
        counts = _flag_counts(entry.session)  # a last look: what came since
        for flag in ALARM_FLAGS:
            if counts.get(flag, 0) > entry.counts.get(flag, 0) and flag not in entry.active:
                events.append(_alarm(entry.session, flag, "raised", counts[flag]))
                entry.active.add(flag)
        for flag in sorted(entry.active):
            events.append(_alarm(entry.session, flag, "cleared", counts.get(flag, 0)))
    for sid, session in live.items():
        entry = seen.get(sid)
        if entry is None:
            entry = seen[sid] = _Seen(session)
        mark = (session.cycles, session.stale)
        changed = False
        if mark != entry.mark:
            entry.mark = mark
            counts = _flag_counts(session)
            for flag in ALARM_FLAGS:
                n = counts.get(flag, 0)
                if n > entry.counts.get(flag, 0):
                    entry.last_rise[flag] = now
                    if flag not in entry.active:
                        entry.active.add(flag)
                        events.append(_alarm(session, flag, "raised", n))
                        changed = True
            entry.counts = counts
        for flag in sorted(entry.active):
            if now - entry.last_rise.get(flag, now) >= ALARM_CLEAR_S:
                entry.active.discard(flag)
                events.append(_alarm(session, flag, "cleared", entry.counts.get(flag, 0)))
                changed = True
        if changed:
            events.append(session_state(session, entry.active))
    return events


def cell_states(seen: dict, sessions) -> dict[str, tuple[CellStateEvent, object]]:
    """Each cell's state now, as the ``state`` topic says it: cell (its topic level) →
    (its state event, the session shown or None).

    ``seen`` is what :func:`scan_alarms` keeps (its active alarms make a session holding
    or faulted); a cell with several open sessions shows the last opened, as
    :func:`closed_events` does. Cells without an open session are not listed (idle).
    """
    out: dict[str, tuple[CellStateEvent, object]] = {}
    for session in sessions:
        if not session.open:
            continue
        entry = seen.get(session.id)
        alarms = () if entry is None else entry.active
        out[topic_level(session.cell)] = (session_state(session, alarms), session)
    return out


def _alarm(session, flag: str, what: str, count: int) -> AlarmEvent:
    return AlarmEvent(
        cell=session.cell,
        time=_now(),
        alarm=flag,
        state=what,  # type: ignore[arg-type]
        session_id=session.id,
        count=count,
    )


async def watch(state) -> None:
    """Read the sessions' flags at :data:`WATCH_HZ` and record alarms (a task of the event
    loop; the rows are written in a thread). Events the database could not take are kept
    and written with the next ones."""
    from starlette.concurrency import run_in_threadpool

    seen: dict = {}
    pending: list[_Event] = []
    failing = False
    while True:
        await asyncio.sleep(1.0 / WATCH_HZ)
        try:
            pending.extend(
                scan_alarms(seen, list(state.sessions.sessions.values()), time.monotonic())
            )
            if pending:
                await run_in_threadpool(write_events, state, pending)
                pending = []
            failing = False
        except Exception:  # the database away: keep the events, say so once
            if not failing:
                log.exception("alarm watcher")
            failing = True


# -- the publisher thread ------------------------------------------------------------------
#: PostgreSQL advisory lock held by the one instance publishing (others wait for it)
_PUBLISH_LOCK = 7260514302


class Publisher:
    """Drain the outbox to the broker (a thread of its own; never on the event loop).

    Parameters
    ----------
    settings : service.settings.Settings
        ``mqtt_url``, ``mqtt_site`` and the TLS and credential settings.
    engine : sqlalchemy.engine.Engine
        The service's database.
    """

    def __init__(self, settings, engine):
        self.settings = settings
        self.engine = engine
        self.target = parse_mqtt_url(settings.mqtt_url)
        self.site = settings.mqtt_site
        self._stop = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._client = None
        self._connected = threading.Event()
        #: the broker answered a connection (CONNACK accepted or refused)
        self._answered = threading.Event()
        #: why the broker is not reached (None while it is): the log's and health's text
        self.problem: str | None = None
        #: messages acknowledged by the broker (for tests and /metrics)
        self.published = 0
        self._lock_conn = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True, name="lfd-mqtt")
        self._thread.start()

    def stop(self, drain_s: float = 3.0) -> None:
        """Stop after sending what the outbox holds (at most ``drain_s`` s more: what is
        left stays for the next start)."""
        self._closing.set()
        _WAKE.set()
        if self._thread is not None:
            self._thread.join(drain_s)
        self._stop.set()
        _WAKE.set()
        if self._thread is not None:
            self._thread.join(ACK_TIMEOUT_S)
        self._drop()
        if self._lock_conn is not None:
            try:
                self._lock_conn.close()
            except Exception:
                pass
            self._lock_conn = None

    # -- connection
    def _make_client(self):
        import paho.mqtt.client as mqtt

        s = self.settings
        client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=s.mqtt_client_id or f"lfd-deburr-{topic_level(s.instance_id)}",
            clean_session=True,
            protocol=mqtt.MQTTv311,
        )
        if s.mqtt_username:
            client.username_pw_set(s.mqtt_username, s.mqtt_password)
        if self.target.tls:
            client.tls_set(
                ca_certs=s.mqtt_ca_file, certfile=s.mqtt_cert_file, keyfile=s.mqtt_key_file
            )
        # one message in flight: the next is sent once the broker acknowledged this one,
        # so a reconnect can never reorder them
        client.max_inflight_messages_set(1)
        # reconnects are ours (a new client per connection): paho's own wait stays short
        client.reconnect_delay_set(0.1, 1.0)

        def on_connect(_client, _userdata, _flags, reason, _props):
            if not reason.is_failure:
                self._refused = None
                self._connected.set()
            else:
                self._refused = str(reason)
            self._answered.set()

        def on_disconnect(_client, _userdata, _flags, _reason, _props):
            self._connected.clear()
            self._answered.set()  # closed before its CONNACK: no use waiting for one

        client.on_connect = on_connect
        client.on_disconnect = on_disconnect
        return client

    def _connect(self) -> bool:
        self._drop()
        client = self._make_client()
        self._connected.clear()
        self._answered.clear()
        self._refused = None
        where = f"MQTT broker {self.target.host}:{self.target.port}"
        try:
            client.connect(self.target.host, self.target.port, keepalive=30)
        except ssl.SSLCertVerificationError as exc:
            if exc.verify_code in _NAME_MISMATCH:
                self._say(
                    f"{where}: its TLS certificate does not name {self.target.host!r} (its "
                    f"subject alternative names): {exc.verify_message or exc}"
                )
            else:
                ca = self.settings.mqtt_ca_file or "the system's CAs"
                self._say(
                    f"{where}: its TLS certificate is not trusted by LFD_MQTT_CA_FILE ({ca}): "
                    f"{exc.verify_message or exc}"
                )
            return False
        except ssl.SSLError as exc:
            self._say(
                f"{where}: the TLS handshake failed ({exc}): not a TLS listener, or it does "
                "not take this client's certificate (LFD_MQTT_CERT_FILE)"
            )
            return False
        except (OSError, ValueError) as exc:
            self._say(f"{where} unreachable ({exc})")
            return False
        client.loop_start()
        if not self._answered.wait(ACK_TIMEOUT_S) or not self._connected.is_set():
            # paho would retry a refused login on its own: the retries are ours, slower
            client.loop_stop()
            client.disconnect()
            refused = self._refused
            if refused is None:
                hint = "" if self.target.tls else "; a TLS listener? then use mqtts://"
                self._say(f"{where} did not answer the connection (no CONNACK){hint}")
            elif refused in ("Not authorized", "Bad user name or password"):
                user = self.settings.mqtt_username
                self._say(
                    f"{where} refused the login ({refused}) of "
                    + (f"LFD_MQTT_USERNAME={user!r}" if user else "an anonymous client")
                    + ": check LFD_MQTT_USERNAME / LFD_MQTT_PASSWORD and the broker's users"
                )
            else:
                self._say(f"{where} refused the connection ({refused})")
            return False
        self._client = client
        if self._failing:
            log.warning("%s reached again; sending the outbox", where)
        self._failing = False
        self.problem = None
        return True

    _failing = False
    _refused: str | None = None

    def _say(self, message: str) -> None:
        """Log why the broker is not reached (once per reason) and keep it for health."""
        if message != self.problem:
            log.warning("%s; events wait in the outbox", message)
        self.problem = message
        self._failing = True

    def status(self) -> dict:
        """For ``GET /v1/health``: whether the broker is connected, the messages it
        acknowledged and why it is not reached (None while it is)."""
        return {
            "connected": self._client is not None and self._connected.is_set(),
            "published": self.published,
            "reason": self.problem,
        }

    def _drop(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            try:
                client.disconnect()
                client.loop_stop()
            except Exception:
                pass

    def _holds_lock(self) -> bool:
        """On PostgreSQL only one instance publishes (one order): an advisory lock held
        on a connection of the publisher's own for its life."""
        if self.engine.dialect.name != "postgresql":
            return True
        from sqlalchemy import text

        try:
            if self._lock_conn is None:
                self._lock_conn = self.engine.connect()
            got = self._lock_conn.execute(
                text("SELECT pg_try_advisory_lock(:k)"), {"k": _PUBLISH_LOCK}
            ).scalar()
            self._lock_conn.commit()
            if got:
                self._holding = True
            return bool(got) or self._holding
        except Exception:
            self._lock_conn = None
            self._holding = False
            return False

    _holding = False

    # -- the loop
    def _run(self) -> None:
        backoff = 0.2
        while not self._stop.is_set():
            try:
                if not self._holding and not self._holds_lock():
                    self._stop.wait(1.0)
                    continue
                rows = self._next_rows()
                if not rows:
                    if self._closing.is_set():
                        return
                    _WAKE.clear()
                    _WAKE.wait(1.0)
                    continue
                if (self._client is None or not self._connected.is_set()) and not self._connect():
                    self._stop.wait(backoff)
                    backoff = min(5.0, backoff * 2)
                    continue
                backoff = 0.2
                self._send(rows)
            except Exception:
                log.exception("MQTT publisher")
                self._drop()
                self._holding = False
                self._stop.wait(1.0)

    def _next_rows(self) -> list:
        from sqlalchemy import select

        from service.storage.models import OutboxRow

        with self.engine.connect() as c:
            return list(
                c.execute(
                    select(
                        OutboxRow.id,
                        OutboxRow.cell,
                        OutboxRow.kind,
                        OutboxRow.retained,
                        OutboxRow.payload,
                    )
                    .order_by(OutboxRow.id)
                    .limit(BATCH)
                )
            )

    def _send(self, rows) -> None:
        from sqlalchemy import delete

        from service.storage.models import OutboxRow

        done: list[int] = []
        try:
            for row in rows:
                if self._stop.is_set():
                    break
                payload = json.loads(row.payload)
                payload = {"event_id": row.id, "site": self.site, **payload}
                topic = f"lfd/{self.site}/{row.cell}/{row.kind}"
                info = self._client.publish(
                    topic, json.dumps(payload, allow_nan=False), qos=1, retain=bool(row.retained)
                )
                if not self._acked(info):
                    self._say("MQTT broker went away")
                    self._drop()
                    break
                done.append(row.id)
                self.published += 1
        finally:
            if done:
                with self.engine.begin() as c:
                    c.execute(delete(OutboxRow).where(OutboxRow.id.in_(done)))

    def _acked(self, info) -> bool:
        deadline = time.monotonic() + ACK_TIMEOUT_S
        while not info.is_published():
            if self._stop.is_set() or not self._connected.is_set():
                return False
            if time.monotonic() > deadline:
                return False
            time.sleep(0.002)  # paho's network thread sets it; a PUBACK takes ~1 ms here
        return True
