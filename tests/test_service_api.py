"""The service end to end against a real uvicorn server on a free loopback port.

Runs once on SQLite and once on the PostgreSQL at 127.0.0.1:5432 (a fresh schema, dropped
at the end): upload (zip and multipart), train, sessions over HTTP and WebSocket compared
float for float with the in-process policy, reports, calibrations, restart.
"""

from __future__ import annotations

import csv
import hashlib
import json
import time

import httpx
import pytest
from service_support import (
    ADMIN_KEY,
    SAMPLES,
    auth,
    make_key,
    register_model,
    serve_for_module,
    wait_job,
    zip_dataset,
)
from websockets.sync.client import connect

from lfd_deburr.control import Limits, Measurement, flag_names, tip_compensation
from lfd_deburr.control.artifact import CompensationModel
from service.fastlane import StepFastLane

DT = 0.004


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def server(request, tmp_path_factory):
    yield from serve_for_module(request.param, tmp_path_factory, "lfd")


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as c:
        yield c


def _forces(n: int) -> list[tuple[float, float]]:
    with open(SAMPLES / "ramp-450" / "forces.csv") as fh:
        rows = [(float(r["fn"]), float(r["ft"])) for r in csv.DictReader(fh)]
    out = [rows[(i * 2) % len(rows)] for i in range(n)]
    out[500] = (45.0, 15.0)  # over the 40 N force limit
    return out


def _measurements(n: int = 1000):
    """(seq, t, fn, ft) with a gap of 3 cycles at seq 300."""
    out = []
    for i, (fn, ft) in enumerate(_forces(n)):
        seq = i + 1 if i < 300 else i + 4
        out.append((seq, seq * DT, fn, ft))
    return out


def _expected(artifact: dict, policy="dmp-al", tool_offset=(0.0, 0.0), limits=None):
    p = CompensationModel.load(artifact).policy(
        policy, dt=DT, tool_offset=tool_offset, limits=limits
    )
    return [(seq, *p.step(Measurement(t, fn, ft))) for seq, t, fn, ft in _measurements()]


def _check(answers, expected):
    assert len(answers) == len(expected)
    for got, (seq, dz, dv, dx, flags) in zip(answers, expected):
        assert got["seq"] == seq
        assert (got["dz"], got["dv"], got["dx"]) == (dz, dv, dx)  # identical floats
        assert got["flags"] == flag_names(flags)


def test_health_and_openapi(client):
    h = httpx.get(f"{client.base_url}/v1/health").json()  # no key needed
    assert h["status"] == "ok" and h["version"]
    spec = client.get("/openapi.json").json()
    for path in (
        "/v1/datasets",
        "/v1/models",
        "/v1/sessions",
        "/v1/sessions/{session_id}/step",
        "/v1/reports",
        "/v1/calibrations",
    ):
        assert path in spec["paths"]
    step_out = spec["components"]["schemas"]["StepOut"]["properties"]
    assert "(mm)" in step_out["dz"]["description"] and "(deg)" in step_out["dv"]["description"]


def test_upload_zip_and_multipart_give_one_id(server, client):
    r = client.post(
        "/v1/datasets",
        files={"bundle": ("ramp-450.zip", zip_dataset(SAMPLES / "ramp-450", "ramp-450"))},
    )
    assert r.status_code == 201, r.text
    first = r.json()
    assert first["kind"] == "deflection" and first["name"] == "ramp-450"
    folder = SAMPLES / "ramp-450"
    r = client.post(
        "/v1/datasets",
        data={"manifest": (folder / "manifest.json").read_text()},
        files=[
            ("files", ("forces.csv", (folder / "forces.csv").read_bytes())),
            ("files", ("scan.ply", (folder / "scan.ply").read_bytes())),
        ],
    )
    assert r.status_code == 200, r.text  # same content: stored already
    assert r.json()["id"] == first["id"] and r.json()["sha256"] == first["sha256"]
    r = client.post(
        "/v1/datasets", files={"bundle": ("s.zip", zip_dataset(SAMPLES / "straight-450"))}
    )
    assert r.status_code == 201, r.text
    server.state["ramp"] = first["id"]
    server.state["straight"] = r.json()["id"]
    ids = {d["id"] for d in client.get("/v1/datasets").json()["datasets"]}
    assert ids == {first["id"], r.json()["id"]}
    assert client.get(f"/v1/datasets/{first['id']}").json()["summary"]["n_force_samples"] > 1000


def test_train_model(server, client):
    # Trained for a calibrated cell: its force limit is used, its hash recorded.
    cal = client.post("/v1/calibrations", json={"cell_name": "cell-7", "force_limit": 45.0})
    assert cal.status_code == 201, cal.text
    cal = cal.json()
    r = client.post(
        "/v1/models",
        json={
            "name": "ramp",
            "dataset_ids": [server.state["ramp"]],
            "config": {"estimator": "rbf", "angular": True},
            "calibration_id": cal["id"],
        },
    )
    assert r.status_code == 202, r.text
    assert r.json()["status"] in ("queued", "running")
    model_id = r.json()["id"]
    assert client.get(f"/v1/models/{model_id}/artifact").status_code in (200, 409)
    doc = wait_job(client, f"/v1/models/{model_id}")
    assert doc["status"] == "ready", doc
    assert doc["progress"] == 1.0 and doc["metrics"]
    art = client.get(f"/v1/models/{model_id}/artifact")
    assert art.status_code == 200
    artifact = art.json()
    assert artifact["format"] == "lfd-deburr/model@1"
    assert artifact["training"]["datasets"][0]["id"] == server.state["ramp"]
    assert artifact["training"]["calibration"] == {
        "hash": cal["content_hash"],
        "cell_name": "cell-7",
    }
    assert artifact["force_limit"] == 45.0 and doc["calibration"]["id"] == cal["id"]
    missing = client.post(
        "/v1/models",
        json={"name": "x", "dataset_ids": [server.state["ramp"]], "calibration_id": "cal_nope"},
    )
    assert missing.status_code == 404 and missing.json()["field"] == "calibration_id"
    server.state["model"] = model_id
    server.state["artifact"] = artifact
    # a failing job says why
    r = client.post(
        "/v1/models",
        json={
            "name": "bad",
            "dataset_ids": [server.state["ramp"]],
            "config": {"tau_min": 1.0, "tau_max": 0.5},
        },
    )
    assert r.status_code == 422 and r.json()["field"].startswith("config")


def _open(client, server, **body):
    body = {"model_id": server.state["model"], "policy": "dmp-al", "dt": DT, **body}
    r = client.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()


def test_http_session_matches_in_process_policy(server, client):
    session = _open(client, server, limits={"max_dz": 0.5})
    sid = session["id"]
    answers = []
    for seq, t, fn, ft in _measurements():
        r = client.post(f"/v1/sessions/{sid}/step", json={"seq": seq, "t": t, "fn": fn, "ft": ft})
        assert r.status_code == 200, r.text
        answers.append(r.json())
    expected = _expected(server.state["artifact"], limits=Limits(max_dz=0.5))
    _check(answers, expected)
    assert any("force_limit" in a["flags"] for a in answers)
    summary = client.delete(f"/v1/sessions/{sid}").json()
    assert summary["cycles"] == 1000 and summary["status"] == "closed"
    lat = summary["latency_us"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert summary["flags"].get("force_limit", 0) >= 1
    assert (
        client.post(f"/v1/sessions/{sid}/step", json={"seq": 2000, "t": 9.0, "fn": 1.0}).status_code
        == 404
    )


def test_session_beyond_range_overrides_the_model(server, client):
    # Just above a model's training range (and below its force limit): 'hold' (the
    # model's default) keeps the correction at its top-of-range value, 'extrapolate'
    # follows the fitted curve; both answer as the in-process policy does. The model is a
    # near-linear δ(fn) fitted on 3-30 N, whose curve goes on rising past 30 N (a fit to
    # the sample data may flatten there, and then the two rules agree).
    model_id = register_model(server, "mdl_beyond_range")
    artifact = client.get(f"/v1/models/{model_id}/artifact").json()
    above = float(artifact["training"]["fn_range"][1]) + 2.0
    steps = [(k + 1, (k + 1) * DT, above, 12.0) for k in range(150)]
    last = {}
    for rule in (None, "extrapolate"):
        body = {} if rule is None else {"beyond_range": rule}
        r = client.post(
            "/v1/sessions", json={"model_id": model_id, "policy": "dmp-l", "dt": DT, **body}
        )
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        answers = [
            client.post(
                f"/v1/sessions/{sid}/step", json={"seq": s, "t": t, "fn": fn, "ft": ft}
            ).json()
            for s, t, fn, ft in steps
        ]
        client.delete(f"/v1/sessions/{sid}")
        p = CompensationModel.load(artifact).policy("dmp-l", dt=DT, beyond_range=rule)
        expected = [(s, *p.step(Measurement(t, fn, ft))) for s, t, fn, ft in steps]
        _check(answers, expected)
        assert "extrapolating" in answers[-1]["flags"]
        last[rule] = answers[-1]["dz"]
    assert last["extrapolate"] < last[None] - 0.003  # deeper: the curve goes on rising
    for body, field in (
        ({"beyond_range": "clip"}, "beyond_range"),
        ({"policy": "pid", "beyond_range": "hold"}, "beyond_range"),
    ):
        r = client.post(
            "/v1/sessions",
            json={"model_id": server.state["model"], "policy": "dmp-l", "dt": DT, **body},
        )
        assert r.status_code == 422 and r.json()["field"] == field, r.text


def test_websocket_session_matches_in_process_policy(server, client):
    sid = _open(client, server)["id"]
    answers = []
    url = f"{server.ws_base}/v1/sessions/{sid}/stream"
    with connect(url, additional_headers=auth()) as ws:
        for seq, t, fn, ft in _measurements():
            ws.send(json.dumps({"seq": seq, "t": t, "fn": fn, "ft": ft}))
            answers.append(json.loads(ws.recv(timeout=10)))
        ws.send("{not json")
        err = json.loads(ws.recv(timeout=10))
        assert err["type"] == "error" and err["status"] == 422
    _check(answers, _expected(server.state["artifact"]))
    summary = client.delete(f"/v1/sessions/{sid}").json()
    assert summary["cycles"] == 1000


def test_websocket_auth_message_and_refusals(server, client):
    sid = _open(client, server)["id"]
    url = f"{server.ws_base}/v1/sessions/{sid}/stream"
    with connect(url) as ws:
        ws.send(json.dumps({"type": "auth", "key": ADMIN_KEY}))
        assert json.loads(ws.recv(timeout=10)) == {"type": "auth", "ok": True}
        ws.send(json.dumps({"seq": 1, "t": DT, "fn": 10.0, "ft": 3.0}))
        assert json.loads(ws.recv(timeout=10))["seq"] == 1
    with connect(url) as ws:
        ws.send(json.dumps({"type": "auth", "key": "wrong"}))
        assert json.loads(ws.recv(timeout=10))["status"] == 401
    other = make_key(server.base, "controller", server.data_dir, server.database_url)
    with connect(url, additional_headers=auth(other)) as ws:
        assert json.loads(ws.recv(timeout=10))["status"] == 404
    client.delete(f"/v1/sessions/{sid}")


def test_seq_repeat_stale_gap(server, client):
    sid = _open(client, server)["id"]
    step = lambda **m: client.post(f"/v1/sessions/{sid}/step", json=m)  # noqa: E731
    a1 = step(seq=5, t=0.02, fn=20.0, ft=7.0).json()
    again = step(seq=5, t=0.02, fn=25.0, ft=7.0).json()
    assert again == a1  # answered from cache, not integrated twice
    old = step(seq=4, t=0.016, fn=20.0, ft=7.0).json()
    assert old["flags"] == ["stale"] and (old["dz"], old["dv"]) == (a1["dz"], a1["dv"])
    gap = step(seq=9, t=0.036, fn=20.0, ft=7.0).json()  # 4 cycles later: integrated over 16 ms
    p = CompensationModel.load(server.state["artifact"]).policy("dmp-al", dt=DT)
    p.step(Measurement(0.02, 20.0, 7.0))
    assert gap["dz"] == p.step(Measurement(0.036, 20.0, 7.0)).dz
    bad = step(seq=10, t=0.04, fn="x")
    assert bad.status_code == 422 and bad.json()["field"] == "fn"
    summary = client.delete(f"/v1/sessions/{sid}").json()
    assert summary["cycles"] == 2 and summary["repeats"] == 1 and summary["flags"]["stale"] == 1


def _in_pieces(body: bytes, size: int):
    """``body`` as a chunked upload, a pause between pieces so they arrive apart."""
    for i in range(0, len(body), size):
        yield body[i : i + size]
        time.sleep(0.002)


def test_http_step_bodies_the_fast_lane_hands_on(server, client):
    """StepFastLane answers plain steps and hands everything else to the route: a body in
    pieces and a refused one are answered as the route documents; one larger than the lane
    reads is over the service's body cap (413 at the edge). Neither refusal changes the
    session's state."""
    sid = _open(client, server)["id"]
    url = f"/v1/sessions/{sid}/step"
    expected = _expected(server.state["artifact"])[:3]
    msgs = [
        json.dumps({"seq": s, "t": t, "fn": fn, "ft": ft}).encode()
        for s, t, fn, ft in _measurements()[:3]
    ]
    json_type = {"content-type": "application/json"}
    answers = [client.post(url, content=_in_pieces(msgs[0], 7), headers=json_type).json()]
    padded = msgs[1] + b" " * (StepFastLane.MAX_BODY + 5000)
    over = client.post(url, content=_in_pieces(padded, 16384), headers=json_type)
    assert over.status_code == 413 and over.json()["field"] == "body"
    answers.append(client.post(url, content=msgs[1], headers=json_type).json())
    refused = client.post(url, content=b'{"seq": 3, "t": 9.0, "fn": "x"}', headers=json_type)
    assert refused.status_code == 422 and refused.json()["field"] == "fn"
    assert refused.headers["content-type"].startswith("application/problem+json")
    answers.append(client.post(url, content=msgs[2], headers=json_type).json())
    _check(answers, expected)
    assert client.delete(f"/v1/sessions/{sid}").json()["cycles"] == 3


def test_calibration_profile_sets_tool_offset(server, client):
    profile = {"cell_name": "test-cell", "tool_offset": {"dx": 2.0, "dz": -35.0}}
    r = client.post("/v1/calibrations", json=profile)
    assert r.status_code == 201, r.text
    cal = r.json()
    assert client.post("/v1/calibrations", json=profile).json()["id"] == cal["id"]
    assert cal["id"] in {c["id"] for c in client.get("/v1/calibrations").json()["calibrations"]}
    assert client.get(f"/v1/calibrations/{cal['id']}").json()["content_hash"] == cal["content_hash"]
    bad = client.post("/v1/calibrations", json={"tool_offset": {"dx": "far"}})
    assert bad.status_code == 422 and "tool_offset.dx" in bad.json()["field"]
    session = _open(client, server, calibration_id=cal["id"])
    assert session["tool_offset"] == {"dx": 2.0, "dz": -35.0}
    assert session["calibration_hash"] == cal["content_hash"]
    sid = session["id"]
    answers = [
        client.post(f"/v1/sessions/{sid}/step", json={"seq": s, "t": t, "fn": fn, "ft": ft}).json()
        for s, t, fn, ft in _measurements()[:200]
    ]
    expected = _expected(server.state["artifact"], tool_offset=(2.0, -35.0))[:200]
    _check(answers, expected)
    assert any(a["dx"] != 0.0 for a in answers)
    client.delete(f"/v1/sessions/{sid}")
    # Another profile: same tilt, and dx/dz move exactly by the change of the tip
    # kinematics (6.7/6.9 as derived in lfd_deburr.control.compensator).
    other = client.post(
        "/v1/calibrations", json={"cell_name": "long-tool", "tool_offset": {"dx": 0.0, "dz": 120.0}}
    )
    sid2 = _open(client, server, calibration_id=other.json()["id"])["id"]
    answers2 = [
        client.post(f"/v1/sessions/{sid2}/step", json={"seq": s, "t": t, "fn": fn, "ft": ft}).json()
        for s, t, fn, ft in _measurements()[:200]
    ]
    client.delete(f"/v1/sessions/{sid2}")
    for a1, a2 in zip(answers, answers2):
        assert a2["dv"] == a1["dv"]
        x1, z1 = tip_compensation(a1["dv"], 2.0, -35.0)
        x2, z2 = tip_compensation(a1["dv"], 0.0, 120.0)
        assert a2["dx"] == pytest.approx(a1["dx"] - x1 + x2, abs=1e-12)
        assert a2["dz"] == pytest.approx(a1["dz"] - z1 + z2, abs=1e-12)


def test_baseline_session_needs_no_model(client):
    r = client.post("/v1/sessions", json={"policy": "none", "dt": DT})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    a = client.post(f"/v1/sessions/{sid}/step", json={"seq": 0, "t": 0.0, "fn": 20.0}).json()
    assert (a["dz"], a["dv"], a["dx"]) == (0.0, 0.0, 0.0)
    assert (
        client.post("/v1/sessions", json={"policy": "dmp-l", "dt": DT}).json()["field"]
        == "model_id"
    )
    assert (
        client.post("/v1/sessions", json={"policy": "warp", "dt": DT}).json()["field"] == "policy"
    )
    client.delete(f"/v1/sessions/{sid}")


def test_report_job(server, client):
    r = client.post(
        "/v1/reports",
        json={
            "scans": [
                {"dataset_id": server.state["straight"], "label": "SGP"},
                {"dataset_id": server.state["ramp"], "label": "ramp"},
            ],
            "reference": {"type": "plane", "z": 0.0},
            "title": "Straight 450 µm",
            "tolerances": {"mean": 0.05, "angle_across": 5.0},
        },
    )
    assert r.status_code == 202, r.text
    rid = r.json()["id"]
    doc = wait_job(client, f"/v1/reports/{rid}")
    assert doc["status"] == "ready", doc
    assert doc["result"]["format"] == "lfd-deburr/report@1"
    scans = doc["result"]["scans"]
    assert [s["label"] for s in scans] == ["SGP", "ramp"]
    # rows name the dataset, never the job's scratch folder
    assert scans[0]["source"] == f"dataset 'straight-450' ({server.state['straight']})"
    assert all("tmp" not in s["source"] and "/" not in s["source"] for s in scans)
    # the tolerances are checked per scan: SGP leaves ≈ 0.07 mm, over the 0.05 mm limit
    assert scans[0]["tolerance"]["checks"]["mean"]["pass"] is False, scans[0]["tolerance"]
    assert scans[0]["tolerance"]["pass"] is False
    refused = client.post(
        "/v1/reports",
        json={
            "scans": [{"dataset_id": server.state["straight"], "label": "SGP"}],
            "tolerances": {"roughness": 1.0},
        },
    )
    assert refused.status_code == 422 and refused.json()["field"] == "tolerances"
    csv_text = client.get(f"/v1/reports/{rid}.csv")
    assert csv_text.status_code == 200 and csv_text.headers["content-type"].startswith("text/csv")
    assert "SGP" in csv_text.text
    html = client.get(f"/v1/reports/{rid}.html")
    assert html.status_code == 200 and "<html" in html.text.lower()
    assert client.get(f"/v1/reports/{rid}.json").json()["table"]
    bad = client.post("/v1/reports", json={"scans": [{"dataset_id": "nope", "label": "x"}]})
    assert bad.status_code == 404 and bad.json()["field"] == "scans.0.dataset_id"


def test_restart_keeps_datasets_and_models(server, client):
    before_ds = client.get("/v1/datasets").json()["datasets"]
    before_models = client.get("/v1/models").json()["models"]
    artifact = client.get(f"/v1/models/{server.state['model']}/artifact").content
    server.stop()
    server.start()
    with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as c:
        assert c.get("/v1/datasets").json()["datasets"] == before_ds
        assert [m["status"] for m in c.get("/v1/models").json()["models"]] == [
            m["status"] for m in before_models
        ]
        assert c.get(f"/v1/models/{server.state['model']}/artifact").content == artifact
        blobs = server.app.state.lfd.blobs
        for name in blobs.names():
            assert blobs.verify(name), name
        with server.app.state.lfd.db() as db:
            from service.storage.models import DatasetRow

            for row in db.query(DatasetRow):
                assert hashlib.sha256(blobs.read(row.blob_sha256)).hexdigest() == row.blob_sha256
        # and a model still drives a session after the restart
        r = c.post(
            "/v1/sessions", json={"model_id": server.state["model"], "policy": "dmp-l", "dt": DT}
        )
        assert r.status_code == 201
        c.delete(f"/v1/sessions/{r.json()['id']}")
