"""Issue 34's "done when", end to end: ``lfd-deburr serve --mqtt ... --opcua ...`` as a
process of its own, a mosquitto of the test's own, asyncua's client over Basic256Sha256.

One session runs a simulated pass on a model and gets its scan; a second one's sensor goes
stale. The plant sees on MQTT the retained state change, session opened/closed, the pass's
result with the scan's figures and its report, the stale alarm; it reads the same state
and last pass over OPC UA with a key as username/password, and is refused anonymously.
The broker is stopped in the middle of the pass: every event after it is delivered, in
order, none lost, once it is back."""

from __future__ import annotations

import asyncio
import math

import httpx
import numpy as np
import pytest
from plant_support import (
    MOSQUITTO,
    Broker,
    Cell,
    Subscriber,
    calibration,
    make_client_cert,
    of,
    once,
    opc_client,
    open_session,
    outbox_rows,
    secure,
    steps,
    wait_until,
)
from service_support import ProcessServer, auth, free_port, make_key, register_model

asyncua = pytest.importorskip("asyncua")
from asyncua import ua  # noqa: E402

from service.client import RemotePathPolicy  # noqa: E402
from service.opcua import NAMESPACE  # noqa: E402

SITE = "plant-e2e"
CELL = "cell-e2e"
TOLERANCE_MM = 0.2

pytestmark = pytest.mark.skipif(
    not MOSQUITTO.exists(), reason="mosquitto is installed by scripts/setup.sh --test"
)


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plant")
    (folder / "broker").mkdir()
    broker = Broker(folder / "broker").start()
    opcua = f"opc.tcp://127.0.0.1:{free_port()}"
    (folder / "server").mkdir()
    srv = ProcessServer(
        folder / "server" / "data",
        extra_args=[
            "--mqtt",
            f"mqtt://127.0.0.1:{broker.port}",
            "--mqtt-site",
            SITE,
            "--opcua",
            opcua,
        ],
        env={"LFD_PASS_TOLERANCE_MM": str(TOLERANCE_MM), "LFD_JOB_WARM_UP": "0"},
    )
    try:
        srv.start()
        # ready: the OPC UA server is up once start-up is done
        wait_until(
            lambda: httpx.get(f"{srv.base}/v1/ready", timeout=30).status_code == 200, "ready"
        )
        srv.opcua = opcua
        srv.operator = make_key(srv.base, "controller", srv.data_dir, None)
        srv.client_cert = make_client_cert(folder)
        yield broker, srv
    finally:
        srv.stop()
        broker.stop()


class _StopsTheBrokerMidPass(RemotePathPolicy):
    """The pass's policy; at cycle ``at`` it stops the broker (the pass goes on)."""

    def __init__(self, client, session, broker: Broker, at: int):
        super().__init__(client, session)
        self.broker, self.at, self.cycles = broker, at, 0

    def step_at(self, m, y: float):
        self.cycles += 1
        if self.cycles == self.at:
            self.broker.stop()
        return super().step_at(m, y)


def _health_mqtt(srv) -> dict:
    r = httpx.get(f"{srv.base}/v1/health", timeout=30)
    assert r.status_code == 200, r.text
    return r.json()["mqtt"]


def test_the_plant_sees_a_session_a_pass_and_an_alarm_on_mqtt_and_opcua(plant, tmp_path):
    from lfd_deburr.learning import error_profile
    from lfd_deburr.metrology import write_scan
    from lfd_deburr.sim import learning_cell, run_pass
    from lfd_deburr.sim.profiles import make_profile
    from service.client import Client as Rest
    from service.settings import Settings

    broker, srv = plant
    cert = srv.client_cert
    database = Settings(data_dir=srv.data_dir).url
    # the MES: a persistent session, so the broker keeps its queue across the restart
    mes = Subscriber(broker.port, f"lfd/{SITE}/{CELL}/#", client_id="mes-e2e", persistent=True)
    model_id = register_model(srv, "mdl_plant_e2e")
    calibration_id = calibration(srv.base, CELL)
    sim_cell = learning_cell(feed=2.0)

    async def scenario():
        anonymous = opc_client(srv.opcua, cert, None)
        await secure(anonymous, cert)
        with pytest.raises(ua.UaStatusCodeError) as refused:
            await anonymous.connect()
        await anonymous.disconnect()
        assert isinstance(
            refused.value, ua.uaerrors.BadIdentityTokenRejected | ua.uaerrors.BadUserAccessDenied
        ), refused.value
        opc = opc_client(srv.opcua, cert, srv.operator)
        await secure(opc, cert)
        async with opc:
            c = Cell(opc, await opc.get_namespace_index(NAMESPACE), CELL)
            await c.wait("State", lambda v: v == "idle", "the idle cell (its calibration)")
            with Rest(srv.base, srv.operator) as rest:
                session = await asyncio.to_thread(
                    rest.open_session,
                    model_id=model_id,
                    policy="dmp-al",
                    dt=sim_cell.dt,
                    calibration_id=calibration_id,
                )
                sid = session["id"]
                # MQTT: opened, and the retained running state a late subscriber gets too
                await asyncio.to_thread(mes.wait, lambda ms: of(ms, "state", sid), "running")
                late = Subscriber(broker.port, f"lfd/{SITE}/{CELL}/state")
                try:
                    (retained,) = await asyncio.to_thread(late.wait, bool, "retained state")
                finally:
                    late.close()
                assert retained[2] is True
                assert (retained[1]["state"], retained[1]["session_id"]) == ("running", sid)
                # OPC UA: the same state
                await c.wait("Session/Id", lambda v: v == sid, "the running session")
                assert await c.read("State") == "running"
                assert await c.read("Session/ModelId") == model_id
                # the pass; the broker goes away a third of the way in
                policy = _StopsTheBrokerMidPass(rest, session, broker, at=150)
                try:
                    result = await asyncio.to_thread(
                        run_pass,
                        make_profile("straight", depth=0.45, length=6.0),
                        policy,
                        sim_cell,
                        seed=3,
                    )
                finally:
                    policy.close()
                assert policy.cycles > policy.at and broker.proc is None  # stopped mid-pass
                summary = await asyncio.to_thread(rest.close_session, sid)
                scan = write_scan(tmp_path / "scan.csv", result.scan.points)
                out = await asyncio.to_thread(rest.attach_scan, sid, scan)
            dataset_id = out["dataset"]["id"]
            # OPC UA does not need the broker: the last pass is there
            await c.wait("LastPass/DatasetId", lambda v: v == dataset_id, "the last pass")
            last = {
                name: await c.read(f"LastPass/{name}")
                for name in ("SessionId", "Points", "MeanMm", "RmsMm", "MaxAbsMm", "Verdict")
                + ("AngleMeanDeg", "AngleMaxAbsDeg", "ToleranceMm")
            }
            # the second session's sensor goes stale (older samples again): holding
            stale = await asyncio.to_thread(open_session, srv.base, CELL, srv.operator)
            await asyncio.to_thread(steps, srv.base, stale["id"], range(1, 11), srv.operator)
            answers = await asyncio.to_thread(steps, srv.base, stale["id"], [5, 6], srv.operator)
            assert all("stale" in a["flags"] for a in answers)
            await c.wait("State", lambda v: v == "holding", "holding on stale measurements")
            assert await c.read("Alarms/StaleSensor") is True
            with httpx.Client(base_url=srv.base, headers=auth(srv.operator), timeout=30) as h:
                assert h.delete(f"/v1/sessions/{stale['id']}").status_code == 200
            await c.wait("State", lambda v: v == "idle", "idle again")
            # every event waits in the outbox meanwhile, and health says why
            # ("went away" first if it was sending the pass's alarms when it stopped)
            reason = wait_until(
                lambda: "unreachable" in (r := _health_mqtt(srv)["reason"] or "") and r,
                "the broker's absence",
            )
            assert str(broker.port) in reason
            waiting = outbox_rows(database)
            assert waiting >= 9  # S1 closed, idle, result; S2 opened, running, alarm, ...
            broker.start()
            got = await asyncio.to_thread(
                mes.wait,
                lambda ms: (
                    of(ms, "session/closed", stale["id"])
                    and of([m for m in ms if not m[2]], "state")[-1]["state"] == "idle"
                ),
                "every event after the broker came back",
            )
            # a report over the pass's dataset: named on OPC UA and on MQTT once ready
            with httpx.Client(base_url=srv.base, headers=auth(), timeout=30) as h:
                r = h.post(
                    "/v1/reports", json={"scans": [{"dataset_id": dataset_id, "label": "pass 1"}]}
                )
                assert r.status_code == 202, r.text
                report_id = r.json()["id"]
            await c.wait("LastPass/ReportId", lambda v: v == report_id, "the pass's report")
            return session, summary, result, dataset_id, last, stale, got, report_id

    session, summary, result, dataset_id, last, stale, got, report_id = asyncio.run(scenario())
    try:
        reported = mes.wait(lambda ms: of(ms, "pass/report", session["id"]), "pass/report")
        (report,) = of(once(reported), "pass/report")
        assert (report["report_id"], report["dataset_id"]) == (report_id, dataset_id)
    finally:
        mes.close()

    # delivered: each event once at least, in the order of the outbox, none missing
    live = [m for m in got if not m[2]]  # a retained copy comes again at each subscribe
    ids = [m["event_id"] for _, m, _ in live]
    assert ids == sorted(ids), ids
    assert sorted(set(ids)) == list(range(1, max(ids) + 1))  # every event of the server
    events = [m for _, m, _ in once(live)]
    sid = session["id"]
    assert [(m["type"], m["session_id"]) for m in events if m["type"].startswith("session/")] == [
        ("session/opened", sid),
        ("session/closed", sid),
        ("session/opened", stale["id"]),
        ("session/closed", stale["id"]),
    ]
    kinds = [m["type"] for m in events]
    assert kinds.index("session/closed") < kinds.index("pass/result")
    states = [(m["state"], m["session_id"]) for m in events if m["type"] == "state"]
    assert states[0] == ("running", sid) and states[-1] == ("idle", None)
    assert ("holding", stale["id"]) in states
    alarms = [(a["alarm"], a["state"]) for a in of(once(live), "alarm", stale["id"])]
    assert alarms[:1] == [("stale", "raised")]
    # the session's figures and the pass's: the scan's own error profile e(y) and θ(y)
    (closed,) = of(once(live), "session/closed", sid)
    assert closed["cycles"] == summary["cycles"] == len(result.log.t)
    (res,) = of(once(live), "pass/result", sid)
    _y, e, theta = error_profile(result.scan.points)
    e, theta = e[np.isfinite(e)], theta[np.isfinite(theta)]
    assert res["dataset_id"] == dataset_id and res["points"] == e.size
    assert res["mean_mm"] == pytest.approx(float(e.mean()), abs=1e-9)
    assert res["rms_mm"] == pytest.approx(float(np.sqrt(np.mean(e**2))), abs=1e-9)
    assert res["max_abs_mm"] == pytest.approx(float(np.abs(e).max()), abs=1e-9)
    assert res["angle_mean_deg"] == pytest.approx(float(theta.mean()), abs=1e-9)
    assert res["verdict"] == ("PASS" if res["max_abs_mm"] <= TOLERANCE_MM else "FAIL")
    # OPC UA's last pass is the same result
    assert last["SessionId"] == sid and last["Points"] == res["points"]
    for name, key in (
        ("MeanMm", "mean_mm"),
        ("RmsMm", "rms_mm"),
        ("MaxAbsMm", "max_abs_mm"),
        ("AngleMeanDeg", "angle_mean_deg"),
        ("AngleMaxAbsDeg", "angle_max_abs_deg"),
        ("ToleranceMm", "tolerance_mm"),
    ):
        assert last[name] == res[key] and math.isfinite(last[name]), name
    assert last["Verdict"] == res["verdict"]
    wait_until(lambda: outbox_rows(Settings(data_dir=srv.data_dir).url) == 0, "empty outbox")
    assert _health_mqtt(srv)["reason"] is None
