"""Correction sessions attacked through a live server: limits hold on the wire, one bad
clock value cannot poison a session, one key cannot lock the others out, one driver at a
time, summaries survive a database outage.

Each test replays an attack that worked before (a baseline answering dz = 86,360 mm with
``limits.max_dz = 0.05``; DMP-AL sending 4.44 mm through a 1e4 mm tool offset; one message
with ``t = 1e12`` leaving a session ``stale`` for ever; one key opening every session).
"""

from __future__ import annotations

import json
import math
import time

import httpx
import pytest
from service_support import auth, make_key, register_model, serve_for_module
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

DT = 0.004


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def server(request, tmp_path_factory):
    for srv in serve_for_module(
        request.param,
        tmp_path_factory,
        "attack",
        max_sessions_per_key=3,
        step_time_window_s=5.0,
        job_warm_up=False,
    ):
        srv.controller = make_key(srv.base, "controller", srv.data_dir, srv.database_url)
        srv.model_id = register_model(srv, "md_attack")
        yield srv


@pytest.fixture()
def client(server):
    with httpx.Client(base_url=server.base, headers=auth(server.controller), timeout=30) as c:
        yield c


def _open(client, **body) -> str:
    r = client.post("/v1/sessions", json={"dt": DT, **body})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _close(client, session_id):
    client.delete(f"/v1/sessions/{session_id}")


def _check(answers, max_dz, max_rate, max_dv=2.0, max_dv_rate=5.0):
    prev = {"dz": 0.0, "dv": 0.0, "dx": 0.0}
    for a in answers:
        assert abs(a["dz"]) <= max_dz + 1e-12 and abs(a["dx"]) <= max_dz + 1e-12, a
        assert abs(a["dv"]) <= max_dv + 1e-12, a
        for k, rate in (("dz", max_rate), ("dx", max_rate), ("dv", max_dv_rate)):
            assert abs(a[k] - prev[k]) <= rate * DT + 1e-12, (a, prev)
        prev = a


# Forces and times a hostile controller sends: spikes, repeats, a clock jumping ahead.
HOSTILE = [(DT * k, f) for k, f in enumerate([5.0, 39.0, 1e9, -1e9, 25.0, 1e6, 0.0, 30.0], 1)]
HOSTILE += [(0.04 + DT * k, 35.0) for k in range(60)]
HOSTILE += [(2.0, 1e9), (2.0, 1e9), (2.004, -1e9), (4.0, 20.0)]


@pytest.mark.parametrize(
    "policy, params",
    [
        ("pid", {"max_offset": 5.0, "ki": 100.0, "kp": 1.0}),
        ("adrc", {"max_offset": 5.0, "omega_c": 1000.0}),
        ("switching", {"max_offset": 5.0, "force_limit": 3.0}),
        ("admittance", {"max_offset": 5.0, "stiffness": 0.0, "mass": 1e-6}),
        # the force-control family's laws with integrators, at their most aggressive
        ("force-inner-velocity", {"max_offset": 5.0, "kf": 1e4, "kv": 0.0}),
        ("force-inner-position", {"max_offset": 5.0, "kic": 1e3, "kp": 1e6}),
        ("parallel-inner", {"max_offset": 5.0, "kf": 1e4, "kb": 0.0}),
        ("mpo-impedance", {"max_offset": 5.0, "k_min": 1e-3, "max_step": 10.0}),
    ],
)
def test_baselines_keep_the_session_limits_over_http(client, policy, params):
    sid = _open(client, policy=policy, params=params, limits={"max_dz": 0.05, "max_rate": 1.0})
    answers = []
    for seq, (t, fn) in enumerate(HOSTILE, 1):
        r = client.post(f"/v1/sessions/{sid}/step", json={"seq": seq, "t": t, "fn": fn, "ft": 0.0})
        assert r.status_code == 200, r.text
        answers.append(r.json())
    _check(answers, 0.05, 1.0)
    assert any("clamped" in a["flags"] for a in answers)
    _close(client, sid)


def test_dmp_al_bounds_what_is_sent_after_the_tool_kinematics(server, client):
    sid = _open(
        client,
        policy="dmp-al",
        model_id=server.model_id,
        tool_offset={"dx": 2000.0, "dz": 2000.0},
        limits={"max_dz": 0.1, "max_rate": 1.0, "max_dv": 0.5, "max_dv_rate": 2.0},
    )
    url = f"{server.ws_base}/v1/sessions/{sid}/stream"
    answers = []
    with connect(url, additional_headers=auth(server.controller)) as ws:
        for seq, (t, fn) in enumerate(HOSTILE, 1):
            ws.send(json.dumps({"seq": seq, "t": t, "fn": fn, "ft": 0.3 * fn}))
            answers.append(json.loads(ws.recv()))
    _check(answers, 0.1, 1.0, 0.5, 2.0)
    assert any("clamped" in a["flags"] for a in answers)
    _close(client, sid)


def test_a_session_without_limits_is_bounded_by_the_defaults(server, client):
    r = client.post(
        "/v1/sessions", json={"dt": DT, "policy": "dmp-al", "model_id": server.model_id}
    )
    assert r.status_code == 201
    assert r.json()["limits"] == {
        "max_dz": 1.0,
        "max_rate": 2.0,
        "max_dv": 2.0,
        "max_dv_rate": 5.0,
        "max_gap_cycles": 10,
    }
    sid = r.json()["id"]
    answers = [
        client.post(f"/v1/sessions/{sid}/step", json={"seq": k, "t": DT * k, "fn": 39.0}).json()
        for k in range(1, 40)
    ]
    _check(answers, 1.0, 2.0)
    _close(client, sid)


def test_a_clock_far_ahead_is_refused_and_does_not_poison_the_session(client):
    sid = _open(client, policy="pid")
    step = f"/v1/sessions/{sid}/step"
    assert client.post(step, json={"seq": 1, "t": 0.004, "fn": 20.0}).status_code == 200
    bad = client.post(step, json={"seq": 2, "t": 1e12, "fn": 20.0})
    assert bad.status_code == 422 and bad.json()["field"] == "t"
    assert "1e+12" in bad.json()["detail"] or "1000000000000" in bad.json()["detail"]
    # the same seq, with a sane t, is a normal cycle (nothing was consumed by the refusal)
    ok = client.post(step, json={"seq": 2, "t": 0.008, "fn": 20.0}).json()
    assert "stale" not in ok["flags"]
    # a jump inside the window is integrated over at most max_gap_cycles and flagged
    gap = client.post(step, json={"seq": 3, "t": 3.0, "fn": 20.0}).json()
    assert gap["flags"] == ["gap"] or "gap" in gap["flags"]
    after = client.post(step, json={"seq": 4, "t": 3.004, "fn": 20.0}).json()
    assert "gap" not in after["flags"] and "stale" not in after["flags"]
    _close(client, sid)


def test_a_clock_far_ahead_is_refused_over_the_stream_too(server, client):
    sid = _open(client, policy="none")
    with connect(
        f"{server.ws_base}/v1/sessions/{sid}/stream", additional_headers=auth(server.controller)
    ) as ws:
        ws.send(json.dumps({"seq": 1, "t": 0.004, "fn": 1.0}))
        assert json.loads(ws.recv())["seq"] == 1
        ws.send(json.dumps({"seq": 2, "t": 1e12, "fn": 1.0}))
        err = json.loads(ws.recv())
        assert err["type"] == "error" and err["field"] == "t" and err["seq"] == 2
        ws.send(json.dumps({"seq": 2, "t": 0.008, "fn": 1.0}))
        assert json.loads(ws.recv())["flags"] == []
    _close(client, sid)


@pytest.mark.parametrize(
    "body, field",
    [
        ({"policy": "pid", "params": {"max_offset": 86360.0}}, "params.max_offset"),
        ({"policy": "adrc", "params": {"b0": 0.0}}, "params.b0"),
        ({"policy": "pid", "params": {"kp": 1e9}}, "params.kp"),
        (
            {"policy": "dmp-al", "model_id": "md_attack", "tool_offset": {"dx": 1e4, "dz": 0.0}},
            "tool_offset.dx",
        ),
        ({"policy": "pid", "limits": {"max_dz": 1e6}}, "limits.max_dz"),
        ({"policy": "pid", "limits": {"max_rate": math.inf}}, "limits.max_rate"),
        ({"policy": "pid", "dt": "0.004"}, "dt"),
        ({"policy": "pid", "limits": {"max_dz": "0.1"}}, "limits.max_dz"),
        ({"policy": "pid", "params": {"kp": "0.002"}}, "params.kp"),
    ],
)
def test_implausible_settings_are_refused_naming_the_field(client, body, field):
    text = json.dumps({"dt": DT, **body}).replace("Infinity", "1e999")
    r = client.post("/v1/sessions", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    doc = r.json()
    fields = [doc.get("field")] + [e.get("field") for e in doc.get("errors") or []]
    assert field in fields, doc


@pytest.mark.parametrize("law", ["tde-ivf", "nac", "ifbic", "svf", "torque-impedance"])
def test_a_joint_torque_law_is_refused_naming_policy_and_why(client, law):
    """[5]'s laws command a joint torque, which a session's pose correction is not: 422
    naming ``policy`` and the reason, with or without its gains, and no session opened."""
    before = client.get("/v1/sessions").json()["sessions"]
    for params in ({}, {"max_torque": 1.0}):
        r = client.post("/v1/sessions", json={"dt": DT, "policy": law, "params": params})
        assert r.status_code == 422, r.text
        doc = r.json()
        assert doc["field"] == "policy", doc
        assert "joint-torque law" in doc["detail"] and "use policy 'impedance'" in doc["detail"]
    assert client.get("/v1/sessions").json()["sessions"] == before


def test_one_key_cannot_take_every_session(server, client):
    ids = [_open(client, policy="none") for _ in range(3)]  # the module's quota is 3
    r = client.post("/v1/sessions", json={"dt": DT, "policy": "none"})
    assert r.status_code == 429 and "quota" in r.json()["detail"]
    # another cell's key still gets a session
    other = make_key(server.base, "controller", server.data_dir, server.database_url)
    with httpx.Client(base_url=server.base, headers=auth(other), timeout=30) as c2:
        sid = _open(c2, policy="none")
        # ... which the first key cannot close, but an admin can
        assert client.delete(f"/v1/sessions/{sid}").status_code == 404
        r = httpx.delete(f"{server.base}/v1/sessions/{sid}", headers=auth(), timeout=30)
        assert r.status_code == 200 and r.json()["status"] == "closed"
        assert (
            c2.post(f"/v1/sessions/{sid}/step", json={"seq": 1, "t": DT, "fn": 1.0}).status_code
            == 404
        )
    for sid in ids:
        _close(client, sid)
    assert client.post("/v1/sessions", json={"dt": DT, "policy": "none"}).status_code == 201


def test_one_stream_at_a_time_drives_a_session(server, client):
    sid = _open(client, policy="none")
    url = f"{server.ws_base}/v1/sessions/{sid}/stream"
    with connect(url, additional_headers=auth(server.controller)) as ws:
        ws.send(json.dumps({"seq": 1, "t": DT, "fn": 1.0}))
        assert json.loads(ws.recv())["seq"] == 1
        with connect(url, additional_headers=auth(server.controller)) as second:
            err = json.loads(second.recv())
            assert err["status"] == 409
            with pytest.raises(ConnectionClosed) as info:
                second.recv()
            assert info.value.rcvd.code == 4409
        # HTTP steps are refused while the stream drives the session (fast lane included)
        r = client.post(f"/v1/sessions/{sid}/step", json={"seq": 2, "t": 2 * DT, "fn": 1.0})
        assert r.status_code == 409
        ws.send(json.dumps({"seq": 2, "t": 2 * DT, "fn": 1.0}))
        assert json.loads(ws.recv())["seq"] == 2
    # once the stream is gone, HTTP may drive it again
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        r = client.post(f"/v1/sessions/{sid}/step", json={"seq": 3, "t": 3 * DT, "fn": 1.0})
        if r.status_code == 200:
            break
        time.sleep(0.05)
    assert r.status_code == 200
    _close(client, sid)


def _sql(server, statement: str, params=()):
    """Run one statement on the server's own database, beside the server (autocommit)."""
    if server.schema is None:
        import sqlite3

        with sqlite3.connect(server.data_dir / "lfd.sqlite3", timeout=10) as c:
            return c.execute(statement.replace("{schema}.", ""), params).fetchone()
    import psycopg

    with psycopg.connect(
        "host=127.0.0.1 port=5432 user=postgres dbname=test", autocommit=True
    ) as c:
        cur = c.execute(statement.replace("{schema}", server.schema).replace("?", "%s"), params)
        return cur.fetchone() if cur.description else None


def test_a_summary_closed_during_a_database_outage_is_stored_later(server, client):
    sid = _open(client, policy="none")
    for k in range(1, 6):
        client.post(f"/v1/sessions/{sid}/step", json={"seq": k, "t": DT * k, "fn": 1.0})
    # the outage: the sessions table is gone for the server
    _sql(server, "ALTER TABLE {schema}.sessions RENAME TO sessions_away")
    try:
        r = client.delete(f"/v1/sessions/{sid}")
        assert r.status_code == 200 and r.json()["cycles"] == 5  # the summary is not lost
        assert sid in server.app.state.lfd.sessions.unsaved
    finally:
        _sql(server, "ALTER TABLE {schema}.sessions_away RENAME TO sessions")
    deadline = time.monotonic() + 20
    stored = None
    while time.monotonic() < deadline:
        stored = _sql(server, "SELECT status, cycles FROM {schema}.sessions WHERE id = ?", (sid,))
        if stored and stored[0] == "closed":
            break
        time.sleep(0.25)
    assert tuple(stored) == ("closed", 5)
    assert sid not in server.app.state.lfd.sessions.unsaved
