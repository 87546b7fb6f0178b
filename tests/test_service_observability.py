"""What an orchestrator and a monitoring stack read: readiness, Prometheus metrics (the
step histogram counts every cycle without a per-step cost) and JSON log lines that carry
the request and session ids."""

from __future__ import annotations

import json
import logging

import httpx
import pytest
from service_support import ThreadServer, auth


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ThreadServer(tmp_path_factory.mktemp("obs"), job_warm_up=False, json_logs=True).start()
    try:
        yield srv
    finally:
        srv.stop()


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " ") or line.startswith(name + "{"):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{name} not in the metrics")


def test_ready_and_metrics_count_every_step(server):
    assert httpx.get(f"{server.base}/v1/ready").json()["status"] == "ok"
    with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
        before = _metric(c.get("/metrics").text, "lfd_step_latency_seconds_count")
        sid = c.post("/v1/sessions", json={"policy": "none", "dt": 0.004}).json()["id"]
        for seq in range(1, 51):
            r = c.post(
                f"/v1/sessions/{sid}/step",
                json={"seq": seq, "t": seq * 0.004, "fn": 10.0, "ft": 3.0},
            )
            assert r.status_code == 200, r.text
        text = c.get("/metrics").text
        assert _metric(text, "lfd_step_latency_seconds_count") == before + 50
        assert _metric(text, "lfd_sessions_open") == 1
        assert 'lfd_job_queue_depth{queue="train"} 0.0' in text
        # every cycle in a bucket: the +Inf bucket is the count
        assert _metric(text, 'lfd_step_latency_seconds_bucket{le="+Inf"}') == before + 50
        # folded once: a second scrape adds nothing
        assert _metric(c.get("/metrics").text, "lfd_step_latency_seconds_count") == before + 50
        c.delete(f"/v1/sessions/{sid}")


def test_json_log_lines_carry_the_request_and_session_ids(server):
    from service.logs import JsonFormatter, RequestIds, request_id, session_id

    assert RequestIds  # installed by json_logs: the header comes back
    r = httpx.get(f"{server.base}/v1/health", headers={"X-Request-ID": "req-42"})
    assert r.headers["x-request-id"] == "req-42"
    assert len(httpx.get(f"{server.base}/v1/health").headers["x-request-id"]) == 16
    t1, t2 = request_id.set("req-42"), session_id.set("se_1")
    try:
        record = logging.LogRecord("service", logging.WARNING, __file__, 1, "x %d", (3,), None)
        doc = json.loads(JsonFormatter().format(record))
    finally:
        request_id.reset(t1)
        session_id.reset(t2)
    assert doc["msg"] == "x 3" and doc["level"] == "warning"
    assert doc["request_id"] == "req-42" and doc["session_id"] == "se_1"
    assert doc["ts"].endswith("Z")


def test_json_logs_make_every_line_json_uvicorns_and_start_ups_too(tmp_path):
    """``lfd-deburr serve --json-logs`` as a real process: every line it writes, from
    start-up to shutdown (its own start-up lines, uvicorn's error and access loggers, the
    migration's), parses as one JSON object."""
    from service_support import ProcessServer

    data = tmp_path / "data"
    data.mkdir()
    srv = ProcessServer(data, extra_args=["--json-logs", "--log-level", "info"]).start()
    try:
        assert httpx.get(f"{srv.base}/v1/health").status_code == 200
        assert httpx.get(f"{srv.base}/v1/models").status_code == 401  # an access line
    finally:
        srv.stop()
    lines = [x for x in (tmp_path / f"server-{srv.port}.log").read_text().splitlines() if x]
    docs = []
    for line in lines:
        try:
            docs.append(json.loads(line))
        except ValueError:
            raise AssertionError(f"not a JSON log line: {line!r}") from None
    loggers = {d["logger"] for d in docs}
    assert {"uvicorn.error", "uvicorn.access", "lfd.serve"} <= loggers, loggers
    assert any(d["msg"].startswith("database: ") for d in docs)
    assert any("/v1/models" in d["msg"] and "401" in d["msg"] for d in docs)


def test_a_job_that_ends_before_the_first_scrape_is_counted(tmp_path):
    """A fresh instance, a report job that ends before anything scraped /metrics: the first
    scrape has it in lfd_job_duration_seconds (counted from the instance's start)."""
    from report_support import draw_parts, part_points
    from service_support import wait_job

    from lfd_deburr.metrology import write_scan

    srv = ThreadServer(tmp_path / "fresh", job_warm_up=False).start()
    try:
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=60) as c:
            (part,) = draw_parts(1, seed=9, small=True)
            scan = write_scan(tmp_path / "p.ply", part_points(part))
            manifest = {
                "format": "lfd-deburr/dataset@1",
                "kind": "scan",
                "name": "p",
                "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
                "scan": "scan.ply",
            }
            r = c.post(
                "/v1/datasets",
                data={"manifest": json.dumps(manifest)},
                files=[("files", ("scan.ply", scan.read_bytes()))],
            )
            assert r.status_code == 201, r.text
            r = c.post(
                "/v1/reports", json={"scans": [{"dataset_id": r.json()["id"], "label": "p"}]}
            )
            assert wait_job(c, f"/v1/reports/{r.json()['id']}")["status"] == "ready"
            text = c.get("/metrics").text  # the first scrape of this instance
            name = 'lfd_job_duration_seconds_count{kind="report",status="ready"}'
            assert _metric(text, name) == 1.0
            assert _metric(c.get("/metrics").text, name) == 1.0  # counted once
    finally:
        srv.stop()
