"""The cells on OPC UA (service/opcua.py, docs/deploy.md) through a live server and
asyncua's own client over Basic256Sha256 SignAndEncrypt: a cell's state while a session
runs, its alarm when the measurements go stale, its last pass's figures after the scan,
the feedforward version the scan made; anonymous and wrong-key logins refused; a
read-only key, and a key that did not open the session, cannot close it; its own key can.
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import httpx
import numpy as np
import pytest
from plant_support import (
    DEADLINE_S,
    Cell,
    calibration,
    make_client_cert,
    opc_client,
    steps,
)
from plant_support import secure as _secure
from service_support import ADMIN_KEY, ROOT, ThreadServer, auth, free_port, make_key, register_model

asyncua = pytest.importorskip("asyncua")
from asyncua import ua  # noqa: E402

from service.opcua import NAMESPACE  # noqa: E402

TOLERANCE_MM = 0.2


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    port = free_port()
    srv = ThreadServer(
        tmp_path_factory.mktemp("opcua-server"),
        opcua_url=f"opc.tcp://127.0.0.1:{port}",
        pass_tolerance_mm=TOLERANCE_MM,
        job_warm_up=False,
    ).start()
    srv.opcua = f"opc.tcp://127.0.0.1:{port}"
    srv.keys = {
        role: make_key(srv.base, role, srv.data_dir, None)
        for role in ("controller", "cell", "engineer")
    }
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def client_cert(tmp_path_factory):
    return make_client_cert(tmp_path_factory.mktemp("opcua-client"))


def _client(server, client_cert, password: str | None, user: str = "key"):
    return opc_client(server.opcua, client_cert, password, user)


def _steps(server, key: str, session_id: str, seqs) -> list[dict]:
    return steps(server.base, session_id, seqs, key)


def test_a_pass_seen_through_opcua(server, client_cert, tmp_path):
    from lfd_deburr.learning import error_profile
    from lfd_deburr.metrology import write_scan
    from lfd_deburr.sim import learning_cell, run_pass
    from lfd_deburr.sim.profiles import make_profile
    from service.client import Client as Rest
    from service.client import RemotePathPolicy

    cell = "cell-opc"
    operator = server.keys["controller"]
    model_id = register_model(server, "mdl_opcua_pass")
    calibration_id = calibration(server.base, cell)
    sim_cell = learning_cell(feed=2.0)

    async def scenario():
        client = _client(server, client_cert, operator)
        await _secure(client, client_cert)
        async with client:
            ns = await client.get_namespace_index(NAMESPACE)
            c = Cell(client, ns, cell)
            await c.wait("State", lambda v: v == "idle", "idle cell (its calibration)")
            with Rest(server.base, operator) as rest:
                session = await asyncio.to_thread(
                    rest.open_session,
                    model_id=model_id,
                    policy="dmp-al",
                    dt=sim_cell.dt,
                    calibration_id=calibration_id,
                    learning="iterate",
                )
                await c.wait("Session/Id", lambda v: v == session["id"], "running session")
                assert await c.read("State") == "running"
                assert await c.read("Session/Policy") == "dmp-al"
                assert await c.read("Session/ModelId") == model_id
                assert await c.read("Feedforward/CellVersion") == -1  # no u(y) learnt yet
                policy = RemotePathPolicy(rest, session)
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
                cycles = len(result.log.t)
                await c.wait("Session/Cycles", lambda v: v == cycles, "the pass's cycles")
                live = rest.request("GET", f"/v1/sessions/{session['id']}").json()
                assert await c.read("Session/P99Us") == live["latency_us"]["p99"]
                # the cell's own key closes it through OPC UA, as DELETE would
                closed = await c.close_session()
                assert closed == session["id"]
                await c.wait("State", lambda v: v == "idle", "idle after CloseSession")
                assert await c.read("Session/Id") == ""
                listed = rest.request("GET", "/v1/sessions", params={"status": "closed"})
                assert session["id"] in [s["id"] for s in listed.json()["sessions"]]
                scan = write_scan(tmp_path / "scan.csv", result.scan.points)
                out = await asyncio.to_thread(rest.attach_scan, session["id"], scan)
            dataset_id = out["dataset"]["id"]
            await c.wait("LastPass/DatasetId", lambda v: v == dataset_id, "the pass's result")
            y, e, theta = error_profile(result.scan.points)
            e = e[np.isfinite(e)]
            theta = theta[np.isfinite(theta)]
            assert await c.read("LastPass/SessionId") == session["id"]
            assert await c.read("LastPass/Points") == e.size
            assert await c.read("LastPass/MeanMm") == pytest.approx(float(e.mean()), abs=1e-9)
            rms = float(np.sqrt(np.mean(e**2)))
            assert await c.read("LastPass/RmsMm") == pytest.approx(rms, abs=1e-9)
            max_abs = float(np.abs(e).max())
            assert await c.read("LastPass/MaxAbsMm") == pytest.approx(max_abs, abs=1e-9)
            angle = await c.read("LastPass/AngleMeanDeg")
            assert angle == pytest.approx(float(theta.mean()), abs=1e-9) and math.isfinite(angle)
            assert await c.read("LastPass/ToleranceMm") == TOLERANCE_MM
            verdict = "PASS" if max_abs <= TOLERANCE_MM else "FAIL"
            assert await c.read("LastPass/Verdict") == verdict
            # the scan updated the cell's u(y): its first version, read from the database
            await c.wait("Feedforward/CellVersion", lambda v: v == 1, "the cell's feedforward")
            assert await c.read("Feedforward/ModelId") == model_id
            # a report over the pass's dataset is named by the pass
            with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as h:
                r = h.post(
                    "/v1/reports", json={"scans": [{"dataset_id": dataset_id, "label": "pass 1"}]}
                )
                assert r.status_code in (200, 201, 202), r.text
                report_id = r.json()["id"]
            await c.wait("LastPass/ReportId", lambda v: v == report_id, "the pass's report")
            return session["id"], dataset_id, verdict, angle

    session_id, dataset_id, verdict, angle = asyncio.run(scenario())

    # another instance on the same database (or this one after a restart) shows the same
    # last pass: read from the session's row, not from the memory of the instance that ran it
    port = free_port()
    other = ThreadServer(
        server.data_dir,
        opcua_url=f"opc.tcp://127.0.0.1:{port}",
        pass_tolerance_mm=TOLERANCE_MM,
        job_warm_up=False,
    ).start()
    try:

        async def elsewhere():
            client = opc_client(f"opc.tcp://127.0.0.1:{port}", client_cert, operator, "key")
            await _secure(client, client_cert)
            async with client:
                c = Cell(client, await client.get_namespace_index(NAMESPACE), cell)
                await c.wait("LastPass/SessionId", lambda v: v == session_id, "the stored pass")
                assert await c.read("LastPass/DatasetId") == dataset_id
                assert await c.read("LastPass/ModelId") == model_id
                assert await c.read("LastPass/Verdict") == verdict
                assert await c.read("LastPass/AngleMeanDeg") == pytest.approx(angle, abs=1e-9)
                assert await c.read("LastPass/ToleranceMm") == TOLERANCE_MM
                assert await c.read("State") == "idle"  # no session of its own there

        asyncio.run(elsewhere())
    finally:
        other.stop()


def _open_pid_session(server, key: str, cell: str) -> str:
    """A PID session of ``key`` on ``cell`` (its calibration stored): its id."""
    with httpx.Client(base_url=server.base, headers=auth(key), timeout=30) as h:
        r = h.post(
            "/v1/sessions",
            json={"policy": "pid", "dt": 0.004, "calibration_id": calibration(server.base, cell)},
        )
        assert r.status_code == 201, r.text
        return r.json()["id"]


def test_stale_measurements_hold_the_cell_and_raise_its_alarm(server, client_cert):
    cell = "cell-stale-opc"
    operator = server.keys["controller"]
    session_id = _open_pid_session(server, operator, cell)

    async def scenario():
        client = _client(server, client_cert, operator)
        await _secure(client, client_cert)
        async with client:
            c = Cell(client, await client.get_namespace_index(NAMESPACE), cell)
            await c.wait("State", lambda v: v == "running", "running cell")
            assert await c.read("Alarms/StaleSensor") is False
            await asyncio.to_thread(_steps, server, operator, session_id, range(1, 11))
            answers = await asyncio.to_thread(_steps, server, operator, session_id, [5, 6])
            assert all("stale" in a["flags"] for a in answers)
            await c.wait("State", lambda v: v == "holding", "holding on stale measurements")
            assert await c.read("Alarms/StaleSensor") is True
            assert await c.read("Alarms/Active") == "stale"
            assert await c.read("Alarms/FaultedSensor") is False
            # fresh samples again: cleared after the MQTT events' one second, running
            await asyncio.to_thread(_steps, server, operator, session_id, range(11, 15))
            await c.wait("Alarms/StaleSensor", lambda v: v is False, "cleared stale alarm")
            assert await c.read("State") == "running"

    asyncio.run(scenario())


def test_logins_and_rights(server, client_cert):
    cell = "cell-rights"
    operator = server.keys["controller"]
    session_id = _open_pid_session(server, operator, cell)

    async def refused(password):
        client = _client(server, client_cert, password)
        await _secure(client, client_cert)
        with pytest.raises(ua.UaStatusCodeError) as info:
            await client.connect()
        await client.disconnect()  # whatever of the channel was opened
        return info.value

    async def scenario():
        anonymous = await refused(None)
        assert isinstance(
            anonymous, ua.uaerrors.BadIdentityTokenRejected | ua.uaerrors.BadUserAccessDenied
        ), anonymous
        wrong = await refused("lfd_not-a-key-of-this-service")
        assert isinstance(wrong, ua.uaerrors.BadUserAccessDenied), wrong
        # a cell key reads, but may not call a method; another controller key may call,
        # but not close a session it did not open (as DELETE answers it 404)
        for key in (server.keys["cell"], server.keys["engineer"]):
            client = _client(server, client_cert, key)
            await _secure(client, client_cert)
            async with client:
                c = Cell(client, await client.get_namespace_index(NAMESPACE), cell)
                await c.wait("Session/Id", lambda v: v == session_id, "the running session")
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await c.close_session()
        with httpx.Client(base_url=server.base, headers=auth(operator), timeout=30) as h:
            assert h.get(f"/v1/sessions/{session_id}").status_code == 200  # still open
        # an admin key closes any session, as DELETE does
        client = _client(server, client_cert, ADMIN_KEY)
        await _secure(client, client_cert)
        async with client:
            c = Cell(client, await client.get_namespace_index(NAMESPACE), cell)
            await c.wait("Session/Id", lambda v: v == session_id, "the running session")
            assert await c.close_session() == session_id
            await c.wait("State", lambda v: v == "idle", "idle after the admin's close")

    asyncio.run(scenario())


def test_an_unusable_opcua_url_stops_serve_naming_the_option(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lfd_app.cli import main; main()",
            "serve",
            "--data-dir",
            str(tmp_path / "d"),
            "--opcua",
            "http://127.0.0.1:4840",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=DEADLINE_S * 2,
    )
    assert proc.returncode == 2, proc.stderr
    assert "--opcua" in proc.stderr and "opc.tcp://" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_every_variable_is_in_the_node_table_of_docs_deploy():
    from service.opcua import VARIABLES

    text = (ROOT / "docs" / "deploy.md").read_text()
    section = text.split("## Connecting a plant's MES (OPC UA)", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `cells/<cell>/")]
    for path in [*VARIABLES, "CloseSession"]:
        group, _, name = path.rpartition("/")
        prefix = f"`cells/<cell>/{group}/" if group else f"`cells/<cell>/{name}`"
        assert any(prefix in row and name in row for row in rows), path
    assert NAMESPACE in section
