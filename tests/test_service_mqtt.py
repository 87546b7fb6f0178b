"""The plant-floor events on MQTT (service/events.py, docs/deploy.md) through a real
mosquitto broker started on a free port and a live server: the retained cell state a late
subscriber sees, session opened/closed, a pass's result after its scan, an alarm when the
measurements go stale, and every event delivered in order after the broker was stopped
mid-session and started again."""

from __future__ import annotations

import time

import httpx
import jsonschema
import numpy as np
import pytest
from plant_support import (
    DEADLINE_S,
    MOSQUITTO,
    Broker,
    Subscriber,
    calibration,
    of,
    open_session,
    steps,
)
from plant_support import close_session as close
from service_support import ADMIN_KEY, ThreadServer, register_model

SITE = "plant-1"

pytestmark = pytest.mark.skipif(
    not MOSQUITTO.exists(), reason="mosquitto is installed by scripts/setup.sh --test"
)


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    b = Broker(tmp_path_factory.mktemp("mosquitto")).start()
    yield b
    b.stop()


@pytest.fixture(scope="module")
def server(broker, tmp_path_factory):
    srv = ThreadServer(
        tmp_path_factory.mktemp("mqtt-server"),
        mqtt_url=f"mqtt://127.0.0.1:{broker.port}",
        mqtt_site=SITE,
        pass_tolerance_mm=0.2,
        job_warm_up=False,
    ).start()
    yield srv
    srv.stop()


def _outbox_rows(server) -> int:
    from sqlalchemy import func, select

    from service.storage.models import OutboxRow

    with server.app.state.lfd.db() as db:
        return db.scalar(select(func.count()).select_from(OutboxRow))


def _drained(server) -> None:
    """Wait until the broker acknowledged every event recorded so far."""
    deadline = time.monotonic() + DEADLINE_S
    while _outbox_rows(server):
        assert time.monotonic() < deadline, "the outbox was not drained"
        time.sleep(0.02)


def test_a_late_subscriber_sees_the_cells_retained_state(server, broker):
    cell = "cell-retained"
    session = open_session(server.base, cell)
    assert session["cell"] == cell
    state_topic = f"lfd/{SITE}/{cell}/state"
    _drained(server)
    late = Subscriber(broker.port, state_topic)  # subscribes after the state was sent
    try:
        got = late.wait(
            lambda ms: any(m.get("session_id") == session["id"] for _, m, _ in ms),
            "retained running state",
        )
        topic, state, retained = next(x for x in got if x[1].get("session_id") == session["id"])
        assert topic == state_topic and retained
        assert state["state"] == "running" and state["site"] == SITE and state["cell"] == cell
        assert state["policy"] == "pid"
    finally:
        late.close()
    close(server.base, session["id"])
    _drained(server)
    later = Subscriber(broker.port, state_topic)
    try:
        got = later.wait(
            lambda ms: any(m["state"] == "idle" for _, m, _ in ms), "retained idle state"
        )
        # a retained message is the newest state only: idle, not the running one before it
        assert [(m["state"], r) for _, m, r in got] == [("idle", True)]
    finally:
        later.close()


def test_session_opened_closed_and_a_pass_result_after_its_scan(server, broker, tmp_path):
    from lfd_deburr.learning import error_profile
    from lfd_deburr.metrology import write_scan
    from lfd_deburr.sim import learning_cell, run_pass
    from lfd_deburr.sim.profiles import make_profile
    from service.client import Client, RemotePathPolicy

    cell = "cell-pass"
    sub = Subscriber(broker.port, f"lfd/{SITE}/{cell}/#")
    model_id = register_model(server, "mdl_mqtt_pass")
    calibration_id = calibration(server.base, cell)
    sim_cell = learning_cell(feed=2.0)
    try:
        with Client(server.base, ADMIN_KEY) as client:
            session = client.open_session(
                model_id=model_id, policy="dmp-al", dt=sim_cell.dt, calibration_id=calibration_id
            )
            policy = RemotePathPolicy(client, session)
            try:
                result = run_pass(
                    make_profile("straight", depth=0.45, length=6.0), policy, sim_cell, seed=3
                )
            finally:
                policy.close()
                summary = client.close_session(session["id"])
            scan = write_scan(tmp_path / "scan.csv", result.scan.points)
            out = client.attach_scan(session["id"], scan)
        got = sub.wait(lambda ms: of(ms, "pass/result", session["id"]), "pass result")
        opened = of(got, "session/opened", session["id"])
        closed = of(got, "session/closed", session["id"])
        assert len(opened) == 1 and len(closed) == 1
        assert opened[0]["model_id"] == model_id and opened[0]["policy"] == "dmp-al"
        assert closed[0]["cycles"] == summary["cycles"] == len(result.log.t)
        assert closed[0]["flags"] == summary["flags"]
        assert closed[0]["p99_us"] == summary["latency_us"]["p99"]
        (res,) = of(got, "pass/result", session["id"])
        assert res["dataset_id"] == out["dataset"]["id"] and res["model_id"] == model_id
        # the figures are the scan's own error profile e(y) (the metrology pipeline's)
        y, e, theta = error_profile(result.scan.points)
        e = e[np.isfinite(e)]
        theta = theta[np.isfinite(theta)]
        assert theta.size  # the scan's line angles: their figures too
        assert res["angle_mean_deg"] == pytest.approx(float(theta.mean()), abs=1e-9)
        assert res["angle_max_abs_deg"] == pytest.approx(float(np.abs(theta).max()), abs=1e-9)
        assert res["points"] == e.size
        assert res["mean_mm"] == pytest.approx(float(e.mean()), abs=1e-9)
        assert res["rms_mm"] == pytest.approx(float(np.sqrt(np.mean(e**2))), abs=1e-9)
        assert res["max_abs_mm"] == pytest.approx(float(np.abs(e).max()), abs=1e-9)
        assert res["tolerance_mm"] == 0.2
        assert res["verdict"] == ("PASS" if res["max_abs_mm"] <= 0.2 else "FAIL")
        # in the order of their causes: opened, running, closed, idle, the result
        ours = [m for _, m, _ in got if m.get("session_id") in (session["id"], None)]
        order = [m["type"] for m in ours]
        assert (
            order.index("session/opened")
            < order.index("state")
            < order.index("session/closed")
            < order.index("pass/result")
        )
        states = [m["state"] for m in ours if m["type"] == "state"]
        assert states[0] == "running" and states[-1] == "idle"
        ids = [m["event_id"] for m in ours]
        assert ids == sorted(ids)
        # every payload is what the AsyncAPI document says of its topic
        doc = httpx.get(f"{server.base}/v1/asyncapi.json", timeout=30).json()
        for topic, message, _ in got:
            kind = topic.split("/", 3)[3]
            (name,) = doc["channels"][kind.replace("/", "_")]["messages"]
            payload = doc["components"]["messages"][name]["payload"]
            jsonschema.Draft202012Validator({**payload, "components": doc["components"]}).validate(
                message
            )
    finally:
        sub.close()


def test_an_alarm_when_the_measurements_go_stale(server, broker):
    cell = "cell-stale"
    sub = Subscriber(broker.port, f"lfd/{SITE}/{cell}/#")
    try:
        session = open_session(server.base, cell)
        steps(server.base, session["id"], range(1, 11))
        # the sensor's samples stop advancing: older seqs, answered flagged stale
        answers = steps(server.base, session["id"], [5, 6, 7])
        assert all("stale" in a["flags"] for a in answers)
        got = sub.wait(
            lambda ms: (
                any(m["state"] == "raised" for m in of(ms, "alarm", session["id"]))
                and any(m["state"] == "holding" for m in of(ms, "state"))
            ),
            "stale alarm and holding state",
        )
        (raised,) = [m for m in of(got, "alarm", session["id"]) if m["state"] == "raised"]
        # raised at the watcher's first look after the first stale answer (10 Hz)
        assert raised["alarm"] == "stale" and 1 <= raised["count"] <= 3
        holding = [m for m in of(got, "state") if m["state"] == "holding"]
        assert holding[0]["alarms"] == ["stale"] and holding[0]["session_id"] == session["id"]
        # fresh samples again: the alarm clears (after ALARM_CLEAR_S) and the cell runs
        steps(server.base, session["id"], range(11, 15))
        got = sub.wait(
            lambda ms: (
                any(m["state"] == "cleared" for m in of(ms, "alarm", session["id"]))
                and of(ms, "state")[-1]["state"] == "running"
            ),
            "cleared alarm and running state",
        )
        (cleared,) = [m for m in of(got, "alarm", session["id"]) if m["state"] == "cleared"]
        assert cleared["alarm"] == "stale" and cleared["count"] == 3
        close(server.base, session["id"])
        got = sub.wait(lambda ms: of(ms, "session/closed", session["id"]), "closed")
        assert of(got, "session/closed", session["id"])[0]["flags"]["stale"] == 3
    finally:
        sub.close()


def test_broker_stopped_mid_session_every_event_arrives_in_order(server, broker):
    cell = "cell-outage"
    # a persistent subscriber: the broker keeps its queue across the restart
    sub = Subscriber(broker.port, f"lfd/{SITE}/{cell}/#", client_id="mes-outage", persistent=True)
    first = open_session(server.base, cell)
    steps(server.base, first["id"], range(1, 6))
    sub.wait(lambda ms: of(ms, "session/opened", first["id"]), "first opened")
    broker.stop()
    try:
        # the cell goes on while the broker is away: its steps answer, its events wait
        answers = steps(server.base, first["id"], range(6, 50))
        assert [a["seq"] for a in answers] == list(range(6, 50))
        steps(server.base, first["id"], [10])  # one stale answer: an alarm while away
        close(server.base, first["id"])
        second = open_session(server.base, cell)
        steps(server.base, second["id"], range(1, 20))
        close(server.base, second["id"])
        assert _outbox_rows(server) >= 6  # closed, idle, opened, running, closed, idle
    finally:
        broker.start()
    try:
        got = sub.wait(
            lambda ms: (
                of(ms, "session/closed", second["id"]) and of(ms, "state")[-1]["state"] == "idle"
            ),
            "every event after the outage",
        )
        # each event once in the order of its event_id (a redelivery repeats an id seen)
        firsts: dict[int, tuple] = {}
        for message in got:
            firsts.setdefault(message[1]["event_id"], message)
        ids = [m["event_id"] for _, m, _ in got]
        assert ids == sorted(ids), ids
        once = list(firsts.values())
        ours = [m for _, m, _ in once]
        # none lost: the ids of this cell's events are consecutive from the first opened
        # (every event of the server after it is this cell's: the tests run in turn)
        start = of(once, "session/opened", first["id"])[0]["event_id"]
        assert [m["event_id"] for m in ours if m["event_id"] >= start] == list(
            range(start, start + len([m for m in ours if m["event_id"] >= start]))
        )
        kinds = [
            (m["type"], m.get("session_id"), m.get("state"))
            for m in ours
            if m["type"] in ("session/opened", "session/closed", "state")
        ]
        assert [k for k in kinds if k[0] != "state"] == [
            ("session/opened", first["id"], None),
            ("session/closed", first["id"], None),
            ("session/opened", second["id"], None),
            ("session/closed", second["id"], None),
        ]
        assert kinds[-1] == ("state", None, "idle")
        alarms = of(once, "alarm", first["id"])
        assert [(a["alarm"], a["state"]) for a in alarms][:1] == [("stale", "raised")]
        _drained(server)  # and the outbox empties once the broker acknowledged them
    finally:
        sub.close()


# -- without a broker: the settings, the figures, the watcher ------------------------------
@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"mqtt_url": "http://broker:1883"}, "LFD_MQTT_URL"),
        ({"mqtt_url": "mqtt://user:pw@broker:1883"}, "LFD_MQTT_PASSWORD"),
        ({"mqtt_url": "mqtt://broker:70000"}, "LFD_MQTT_URL"),
        ({"mqtt_url": "mqtt://:1883"}, "LFD_MQTT_URL"),
        ({"mqtt_url": "mqtt://broker/topic"}, "LFD_MQTT_URL"),
        ({"mqtt_url": "mqtt://broker", "mqtt_site": "a/b"}, "LFD_MQTT_SITE"),
        ({"mqtt_url": "mqtt://broker", "mqtt_site": "#"}, "LFD_MQTT_SITE"),
        ({"mqtt_url": "mqtt://broker", "mqtt_password": "x"}, "LFD_MQTT_USERNAME"),
        ({"mqtt_url": "mqtt://broker", "mqtt_ca_file": "/etc/hostname"}, "mqtts://"),
        ({"mqtt_url": "mqtts://broker", "mqtt_ca_file": "/no/such/ca.pem"}, "LFD_MQTT_CA_FILE"),
        ({"mqtt_url": "mqtts://broker", "mqtt_cert_file": "/etc/hostname"}, "LFD_MQTT_KEY_FILE"),
        ({"pass_tolerance_mm": -0.1}, "LFD_PASS_TOLERANCE_MM"),
    ],
)
def test_bad_event_settings_are_refused_by_name(tmp_path, changes, named):
    from service.settings import Settings

    with pytest.raises(ValueError, match=named.replace("+", r"\+")):
        Settings(data_dir=tmp_path, **changes)


def test_event_settings_from_the_environment(tmp_path, monkeypatch):
    from service.events import parse_mqtt_url
    from service.settings import Settings

    monkeypatch.setenv("LFD_MQTT_URL", "mqtts://broker.plant")
    monkeypatch.setenv("LFD_MQTT_SITE", "hall-3")
    monkeypatch.setenv("LFD_MQTT_USERNAME", "lfd")
    monkeypatch.setenv("LFD_MQTT_PASSWORD", "secret")
    s = Settings.from_env(tmp_path)
    assert (s.mqtt_site, s.mqtt_username, s.mqtt_password) == ("hall-3", "lfd", "secret")
    target = parse_mqtt_url(s.mqtt_url)
    assert (target.host, target.port, target.tls) == ("broker.plant", 8883, True)
    assert parse_mqtt_url("mqtt://10.0.0.5").port == 1883
    monkeypatch.setenv("LFD_PASS_TOLERANCE_MM", "abc")
    with pytest.raises(ValueError, match="LFD_PASS_TOLERANCE_MM"):
        Settings.from_env(tmp_path)


def test_cell_names_become_one_topic_level():
    from service.events import topic_level

    for name in ("cell 7", "a/b", "+", "#", "cell/#/+", "", "ß-zelle"):
        level = topic_level(name)
        assert level and not set(level) & set("/+# ") and len(level) <= 100
    assert topic_level("cell-7.A_b") == "cell-7.A_b"


from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@given(
    st.lists(st.one_of(st.floats(-5.0, 5.0), st.just(float("nan"))), min_size=0, max_size=200),
    st.floats(0.001, 10.0),
)
def test_pass_result_figures_are_bounded_and_agree(errors, tolerance):
    from types import SimpleNamespace

    from service.events import pass_result

    e = np.array(errors, dtype=float)
    y = np.arange(e.size) * 0.5
    theta = 3.0 * e[::-1]  # line angles (deg), NaN where the profile has none
    r = pass_result(
        SimpleNamespace(pass_tolerance_mm=tolerance),
        "c",
        "ss",
        "ds",
        None,
        "pid",
        y,
        e,
        "0" * 64,
        theta,
    )
    finite = e[np.isfinite(e)]
    angles = theta[np.isfinite(theta)]
    if angles.size:
        assert abs(r.angle_mean_deg) <= r.angle_max_abs_deg + 1e-12 <= 15.0 + 1e-12
        assert r.angle_max_abs_deg == float(np.abs(angles).max())
    else:
        assert r.angle_mean_deg is None and r.angle_max_abs_deg is None
    assert r.points == finite.size
    if finite.size == 0:
        assert r.rms_mm is None and r.verdict is None
        return
    # bounded input, bounded figures; |mean| <= rms <= max |e| <= the bound
    assert abs(r.mean_mm) <= r.rms_mm + 1e-12 <= r.max_abs_mm + 2e-12
    assert r.max_abs_mm <= 5.0
    assert r.verdict == ("PASS" if np.abs(finite).max() <= tolerance else "FAIL")
    assert r.model_dump_json()  # finite: a valid JSON payload


class _FakeSession:
    """The counters of a live session the watcher reads (cycles, stale, flag counts)."""

    def __init__(self, sid):
        from array import array

        from lfd_deburr.control.base import FLAG_SETS

        self.id, self.cell, self.open = sid, "c", True
        self.info = {"policy": "pid", "model_id": None}
        self.cycles = self.stale = 0
        self.flag_counts = array("q", bytes(8 * FLAG_SETS))

    def flag(self, bits: int, n: int = 1):
        self.cycles += n
        self.flag_counts[bits] += n


def test_the_watcher_raises_clears_and_states_by_the_flags():
    from lfd_deburr.control import Flag
    from service.events import ALARM_CLEAR_S, scan_alarms

    seen: dict = {}
    s = _FakeSession("ss_1")
    s.flag(0, 10)
    assert scan_alarms(seen, [s], 0.0) == []  # plain cycles: nothing
    s.flag(int(Flag.SENSOR_ERROR | Flag.CLAMPED), 2)
    out = scan_alarms(seen, [s], 0.1)
    assert [(e.type, getattr(e, "alarm", None), e.state) for e in out] == [
        ("alarm", "sensor_error", "raised"),
        ("state", None, "faulted"),
    ]
    assert out[0].count == 2
    assert scan_alarms(seen, [s], 0.2) == []  # no change, no event
    s.flag(int(Flag.SENSOR_ERROR))
    assert scan_alarms(seen, [s], 0.5) == []  # still active: not raised twice
    s.flag(0, 5)
    out = scan_alarms(seen, [s], 0.5 + ALARM_CLEAR_S)
    assert [(e.type, e.state) for e in out] == [("alarm", "cleared"), ("state", "running")]
    assert out[0].count == 3
    # a flag seen only after the last look, and the session closed: raised, then cleared
    s.flag(int(Flag.FORCE_LIMIT))
    s.open = False
    out = scan_alarms(seen, [s], 2.0)
    assert [(e.alarm, e.state) for e in out] == [
        ("force_limit", "raised"),
        ("force_limit", "cleared"),
    ]
    assert seen == {}
