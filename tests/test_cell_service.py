"""The bridge and the service (a real uvicorn on loopback): the model fetched once by id,
sha256 checked and cached; the pass log handed to the service when the pass ends; the
counters on /metrics. The bridge runs with a ``cell`` key, which may do exactly that."""

from __future__ import annotations

import json
import threading

import httpx
import pytest
from cell_support import LOOPBACK, bridge_command, free_udp_port, start_bridge, stop, write_cell
from service_support import SAMPLES, ThreadServer, auth, wait_job, zip_dataset
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.cell.bridge import Bridge, BridgeConfig
from lfd_deburr.cell.remote import fetch_artifact, serve_metrics
from lfd_deburr.cell.rsi import read_rsi_config
from lfd_deburr.cell.sim import FakeCell
from lfd_deburr.control import NullPolicy
from lfd_deburr.errors import InputError
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.profiles import make_profile


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    server = ThreadServer(tmp_path_factory.mktemp("cell-service")).start()
    try:
        with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as client:
            r = client.post(
                "/v1/datasets",
                files={"bundle": ("ramp.zip", zip_dataset(SAMPLES / "ramp-450", "ramp-450"))},
            )
            assert r.status_code == 201, r.text
            r = client.post(
                "/v1/models",
                json={
                    "name": "ramp",
                    "dataset_ids": [r.json()["id"]],
                    "config": {"estimator": "rbf", "angular": True},
                },
            )
            assert r.status_code == 202, r.text
            doc = wait_job(client, f"/v1/models/{r.json()['id']}")
            assert doc["status"] == "ready", doc
        server.model_id = doc["id"]
        # the bridge's key: `lfd-deburr keys create --role cell`, as an integrator makes it
        result = CliRunner().invoke(
            app, ["keys", "create", "--role", "cell", "--data-dir", str(server.data_dir)]
        )
        assert result.exit_code == 0, result.output
        server.key = result.stdout.strip().splitlines()[-1]
        yield server
    finally:
        server.stop()


def test_artifact_fetched_once_checked_and_cached(service, tmp_path):
    cache = tmp_path / "cache"
    path, sha, fetched = fetch_artifact(service.base, service.model_id, service.key, cache)
    assert fetched and json.loads(path.read_text())["format"] == "lfd-deburr/model@1"
    import hashlib

    assert hashlib.sha256(path.read_bytes()).hexdigest() == sha
    # the second start needs no network: the cache holds it intact
    again = fetch_artifact("http://127.0.0.1:9", service.model_id, service.key, cache)
    assert again == (path, sha, False)
    # a damaged cache is not trusted: fetched again, and the same bytes come back
    path.write_bytes(path.read_bytes()[:-5])
    _, sha2, fetched2 = fetch_artifact(service.base, service.model_id, service.key, cache)
    assert fetched2 and sha2 == sha
    with pytest.raises(InputError, match="not a model id"):
        fetch_artifact(service.base, "../../etc/passwd", service.key, cache)
    with pytest.raises(InputError, match="401|403"):
        fetch_artifact(service.base, service.model_id, "wrong-key", tmp_path / "other")
    with pytest.raises(InputError, match="cannot reach"):
        fetch_artifact("http://127.0.0.1:9", service.model_id, service.key, tmp_path / "none")


def test_bridge_with_the_service_runs_a_pass_and_hands_over_its_log(service, tmp_path):
    (tmp_path / "cell").mkdir()
    files = write_cell(tmp_path / "cell", tool_offset=(0.0, 0.0), yaw_deg=0.0)
    from lfd_app.cell import _cell_file, _frame

    cell = FakeCell(
        "rsi",
        (LOOPBACK, free_udp_port()),
        frame=_frame(_cell_file(files["cell"]), files["profile"]),
        answer_timeout=0.5,
        realtime=False,
    )
    cmd = bridge_command(
        "rsi",
        cell.bridge[1],
        cell.ft_address[1],
        files,
        None,
        tmp_path / "log",
        "dmp-al",
        "--service",
        service.base,
        "--model-id",
        service.model_id,
        "--key",
        service.key,
        "--cache-dir",
        str(tmp_path / "cache"),
        "--accept-calibration-mismatch",
    )
    proc = start_bridge(cmd)
    try:
        cell.wait_for_bridge(timeout=60)
        run = cell.run(make_profile("ramped", length=1.0), SimConfig(lead_in=0.2), scan=False)
        out, err = proc.communicate(timeout=60)
    finally:
        stop(proc)
        cell.close()
    assert proc.returncode == 0, err
    assert "fetched" in err and (tmp_path / "cache" / f"{service.model_id}.json").is_file()
    summary = json.loads(out.splitlines()[-1])
    assert summary["cycles"] == run.answers == len(run.result.log)
    # handed to the service as a pass-log dataset, and the log stays on disk, closed
    assert summary["uploaded"] is not None, err
    with httpx.Client(base_url=service.base, headers=auth(), timeout=30) as c:
        doc = c.get(f"/v1/datasets/{summary['uploaded']}").json()
    assert doc["kind"] == "pass-log" and doc["summary"]["n_cycles"] == summary["cycles"], doc
    manifest = json.loads((tmp_path / "log" / "manifest.json").read_text())
    assert manifest["meta"]["status"] == "closed"


def test_metrics_endpoint_reports_the_counters(tmp_path):
    (tmp_path / "cell").mkdir()
    files = write_cell(tmp_path / "cell")
    cell = FakeCell("rsi", (LOOPBACK, 0), answer_timeout=0.5, realtime=False)
    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        cell.ft_address,
        rsi=read_rsi_config(files["rsi_config"]),
        log_dir=tmp_path / "log",
        controller_timeout_s=0.3,
    )
    bridge = Bridge(config, NullPolicy(0.004))
    cell.bridge = bridge.address
    server = serve_metrics(bridge.counters, LOOPBACK, 0)
    thread = threading.Thread(target=bridge.run, daemon=True)
    thread.start()
    try:
        cell.wait_for_bridge()
        run = cell.run(make_profile("straight", length=0.5), SimConfig(lead_in=0.1), scan=False)
        thread.join(10)
        text = httpx.get(f"http://{LOOPBACK}:{server.server_address[1]}/metrics").text
    finally:
        server.shutdown()
        bridge.close()
        cell.close()
    assert f"lfd_bridge_cycles_total {run.answers}" in text
    assert (
        "# TYPE lfd_bridge_malformed_total counter" in text and "lfd_bridge_last_fn_newtons" in text
    )


def test_a_cell_key_may_fetch_models_and_upload_pass_logs_and_nothing_else(service, tmp_path):
    cell = auth(service.key)
    base, mid = service.base, service.model_id
    # what the bridge's --service mode calls
    assert httpx.get(f"{base}/v1/models/{mid}", headers=cell).json()["status"] == "ready"
    r = httpx.get(f"{base}/v1/models/{mid}/artifact", headers=cell)
    assert r.status_code == 200 and r.headers["ETag"]
    r = httpx.get(f"{base}/v1/models/{mid}/feedforward", headers=cell)
    assert r.status_code == 404 and "no feedforward" in r.json()["detail"]  # admitted
    # a dataset that is not a pass log: refused after validation, nothing stored
    with httpx.Client(base_url=base, headers=auth(), timeout=30) as admin:
        before = [d["id"] for d in admin.get("/v1/datasets").json()["datasets"]]
    r = httpx.post(
        f"{base}/v1/datasets",
        files={"bundle": ("ramp.zip", zip_dataset(SAMPLES / "ramp-450", "ramp-450"))},
        headers=cell,
        timeout=60,
    )
    assert r.status_code == 403 and "'cell'" in r.json()["detail"], r.text
    assert "pass log" in r.json()["detail"]
    with httpx.Client(base_url=base, headers=auth(), timeout=30) as admin:
        assert [d["id"] for d in admin.get("/v1/datasets").json()["datasets"]] == before
    # everything else is another role's: 403 naming the cell role
    refused = [
        ("GET", "/v1/datasets", None),
        ("GET", f"/v1/datasets/{before[0]}", None),
        ("DELETE", f"/v1/datasets/{before[0]}", None),
        ("GET", "/v1/models", None),
        ("POST", "/v1/models", {"name": "x", "dataset_ids": [before[0]]}),
        ("POST", f"/v1/models/{mid}/refine", {"session_ids": ["ss_x"]}),
        ("DELETE", f"/v1/models/{mid}", None),
        ("POST", "/v1/sessions", {"model_id": mid, "dt": 0.004}),
        ("POST", "/v1/reports", {"scans": [{"dataset_id": before[0], "label": "a"}]}),
        ("GET", "/v1/calibrations", None),
        ("GET", "/v1/keys", None),
        ("DELETE", "/v1/keys/key_x", None),
    ]
    for method, path, body in refused:
        r = httpx.request(method, base + path, json=body, headers=cell, timeout=30)
        assert r.status_code == 403, (method, path, r.status_code, r.text)
        assert "'cell'" in r.json()["detail"] and r.json()["field"] == "Authorization"
