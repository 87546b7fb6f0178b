"""The per-cycle path and the API beside it (issue 28; docs/design.md §7): a WebSocket
message is capped like an HTTP body, a hostile message is refused without holding the
server, and everything a client can ask of a session costs the same whatever its size.

The stalls themselves are measured in ``benchmarks/bench_busy.py``; here are the rules
that make them impossible: the cap (1009 before the message is read), refusals that name
the problem, summaries that do not grow with the session, logs streamed in pieces."""

from __future__ import annotations

import json
import math
import sys

import httpx
import pytest
from service_support import auth, make_key, serve_for_module
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

DT = 0.001


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    for srv in serve_for_module("sqlite", tmp_path_factory, "isolation", job_warm_up=False):
        srv.controller = make_key(srv.base, "controller", srv.data_dir, srv.database_url)
        yield srv


@pytest.fixture()
def client(server):
    with httpx.Client(base_url=server.base, headers=auth(server.controller), timeout=60) as c:
        yield c


def _open(client, **body) -> str:
    r = client.post("/v1/sessions", json={"dt": DT, "policy": "none", **body})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _stream(server, sid):
    return connect(
        f"{server.ws_base}/v1/sessions/{sid}/stream",
        additional_headers=auth(server.controller),
        max_size=None,
        open_timeout=60,
    )


def test_a_message_over_the_cap_closes_the_stream_with_1009(server, client):
    sid = _open(client)
    with _stream(server, sid) as ws:
        ws.send(json.dumps({"seq": 1, "t": DT, "fn": 1.0}))
        assert json.loads(ws.recv(timeout=60))["seq"] == 1
        ws.send("[" + "1," * 40_000 + "1]")  # 80 KiB of numbers: never parsed
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=60)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    # the session is intact: a new stream goes on from where it was
    with _stream(server, sid) as ws:
        ws.send(json.dumps({"seq": 2, "t": 2 * DT, "fn": 1.0}))
        assert json.loads(ws.recv(timeout=60))["seq"] == 2
    client.delete(f"/v1/sessions/{sid}")


@pytest.mark.parametrize(
    "message, field",
    [
        ("[" * 30_000 + "]" * 30_000, "body"),  # deep nesting, under the cap
        ('{"seq": 3, "t": 0.003, "fn": 1' + "0" * 5000 + "}", "body"),  # 5000 digits
        ('{"seq": 3, "t": 0.003, "fn": 1e999}', "fn"),
        ('"' + "x" * 60_000 + '"', "body"),  # a long string
        (b'{"seq": 3, "t": 0.003, "fn": "\xed\xa0\x80"}', "body"),  # a lone surrogate, bad UTF-8
    ],
    ids=["nesting", "long-number", "inf", "long-string", "bad-utf8"],
)
def test_hostile_messages_under_the_cap_are_refused_naming_the_problem(
    server, client, message, field
):
    sid = _open(client)
    with _stream(server, sid) as ws:
        ws.send(json.dumps({"seq": 1, "t": DT, "fn": 1.0}))
        assert json.loads(ws.recv(timeout=60))["seq"] == 1
        ws.send(message)
        err = json.loads(ws.recv(timeout=60))
        assert err["type"] == "error" and err["status"] == 422 and err["field"] == field
        ws.send(json.dumps({"seq": 4, "t": 4 * DT, "fn": 1.0}))  # and the stream goes on
        assert json.loads(ws.recv(timeout=60))["seq"] == 4
    client.delete(f"/v1/sessions/{sid}")


def test_a_summary_costs_the_same_whatever_the_sessions_size(server, client):
    """The summary reads a fixed histogram: its percentiles are those of every cycle."""
    from service.sessions import LATENCY_BINS, LiveSession

    sid = _open(client)
    n = 3000
    with _stream(server, sid) as ws:
        for k in range(1, n + 1):
            ws.send(json.dumps({"seq": k, "t": k * DT, "fn": 1.0 + 0.001 * k}))
        for _ in range(n):
            ws.recv(timeout=60)
    summary = client.get(f"/v1/sessions/{sid}").json()
    lat = summary["latency_us"]
    assert summary["cycles"] == n and lat["samples"] == n
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    # the histogram is the session's only latency store, of a fixed size
    assert "latency" in LiveSession.__slots__ and LATENCY_BINS < 20_000
    client.delete(f"/v1/sessions/{sid}")


def test_histogram_percentiles_agree_with_the_samples():
    from service.sessions import LiveSession

    class _Answers:
        initial = (0.0, 0.0, 0.0)
        logged = False

        def __init__(self, delays):
            self.delays = iter(delays)

        def advance(self, t, fn, ft, y):
            return (0.0, 0.0, 0.0), 0

        @staticmethod
        def render(seq, values, bits):
            return ""

    session = LiveSession("ss_x", None, "h", "k", None, {}, answers=_Answers([]))
    import random

    rng = random.Random(3)
    samples = [int(rng.lognormvariate(10, 1.0)) for _ in range(20_000)]  # ~22 µs, a long tail
    for ns in samples:  # what step() records, without the policy's own timing
        b = ns >> 8
        if b >= 1 << 14:
            b = (1 << 14) + min(63, (ns >> 22).bit_length())
        session.latency[b] += 1
        session.max_ns = max(session.max_ns, ns)
        session.cycles += 1
    lat = session.summary()["latency_us"]
    ordered = sorted(samples)
    for q, key in ((0.5, "p50"), (0.99, "p99")):
        exact = ordered[math.ceil(q * len(ordered)) - 1] / 1000.0
        if exact < 4000:  # the fine bins: 0.256 µs
            assert abs(lat[key] - exact) <= 0.26
        else:  # the coarse ones: within a factor of two, never above the true maximum
            assert exact / 2 <= lat[key] <= exact
    assert lat["max"] == max(samples) / 1000.0


def test_the_log_is_streamed_in_pieces(server, client):
    sid = _open(client)
    with _stream(server, sid) as ws:
        for k in range(1, 501):
            ws.send(json.dumps({"seq": k, "t": k * DT, "fn": 2.0}))
        for _ in range(500):
            ws.recv(timeout=60)
    with client.stream("GET", f"/v1/sessions/{sid}/log") as r:
        assert r.status_code == 200
        assert "content-length" not in r.headers  # streamed, not rendered whole first
        text = b"".join(r.iter_bytes()).decode()
    lines = text.splitlines()
    assert lines[0].startswith("counter,t,") and len(lines) == 501
    client.delete(f"/v1/sessions/{sid}")
    r = client.get(f"/v1/sessions/{sid}/log")  # stored when it closed: the same rows
    assert r.status_code == 200 and r.text.splitlines() == lines


def test_the_service_runs_with_a_short_gil_switch_interval(server):
    """The event loop waits at most this long for a REST handler's thread to let go."""
    assert sys.getswitchinterval() == pytest.approx(0.0001)


def test_the_log_pieces_are_the_row_writers_lines():
    """The whole-piece formatting writes each line exactly as the bridge's row writer."""
    import numpy as np

    from lfd_deburr.learning.passlog import format_pass_log_row, pass_log_csv_chunks

    rng = np.random.default_rng(5)
    n = 2500
    rows = np.column_stack(
        [
            np.arange(n) * 7 + 2**40,
            np.cumsum(rng.uniform(0, 0.01, n)),
            rng.normal(0, 100, n),
            rng.choice([1.5, -0.0, np.nan, np.inf, 1e300, 1e-300, 12345.678], n),
            rng.normal(0, 1e6, n),
            rng.normal(0, 1e-3, n),
            rng.normal(0, 1, n),
            rng.choice([-0.0, 1e-9, 0.1], n),
            rng.integers(0, 512, n),
            rng.lognormal(3, 1, n),
        ]
    )
    for with_y in (False, True):
        got = b"".join(pass_log_csv_chunks(rows, with_y, chunk_rows=333)).decode()
        want = [
            format_pass_log_row(
                int(r[0]),
                r[1],
                r[3],
                r[4],
                r[5],
                r[6],
                r[7],
                int(r[8]),
                r[9],
                r[2] if with_y else None,
            )
            for r in rows.tolist()
        ]
        assert got.splitlines(keepends=True)[1:] == want
