"""Each key's share of the API (issue 28; service/share.py, docs/design.md §7): a key over
its share waits, then gets 429 with Retry-After; another key and the per-cycle path never
wait for it; the event loop's thread runs above the rest.

Over a real uvicorn server and real sockets. Nothing here is timed against a bound: the
order of events shows who waited (a held request is still unanswered while another key's
is answered), and every wait has a deadline a machine 10x slower still meets."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from service_support import ADMIN_KEY, ProcessServer, auth, make_key, serve_for_module
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

DT = 0.001


def test_a_key_over_its_share_waits_while_another_key_is_answered(tmp_path_factory):
    # a share so small that one request's charge (ms) is a wait of seconds, a hold longer
    # than that: the greedy key's next request waits while the other key is answered
    for srv in serve_for_module(
        "sqlite",
        tmp_path_factory,
        "share",
        job_warm_up=False,
        api_share=0.0002,
        api_burst_s=0.0,
        api_hold_s=30.0,
    ):
        greedy = make_key(srv.base, "controller", srv.data_dir, srv.database_url)
        other = make_key(srv.base, "controller", srv.data_dir, srv.database_url)
        share = srv.app.state.lfd.share
        # with no session open the share does not apply: a key may use the whole server
        with httpx.Client(base_url=srv.base, headers=auth(greedy), timeout=60) as c:
            for _ in range(5):
                assert c.get("/v1/sessions").status_code == 200
        assert share.held == 0 and share.refused == 0
        # a cell's session is open (a third key's): now the greedy key gets its share
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=60) as c:
            r = c.post("/v1/sessions", json={"dt": DT, "policy": "none"})
            assert r.status_code == 201, r.text
        assert httpx.get(f"{srv.base}/v1/sessions", headers=auth(greedy), timeout=60).is_success
        with ThreadPoolExecutor(1) as pool:
            held = pool.submit(
                httpx.get, f"{srv.base}/v1/sessions", headers=auth(greedy), timeout=120
            )
            r = httpx.get(f"{srv.base}/v1/sessions", headers=auth(other), timeout=60)
            assert r.status_code == 200
            assert not held.done(), "the greedy key's request was not held"
            assert held.result(timeout=120).status_code == 200  # delayed, not refused
        assert share.held >= 1 and share.refused == 0


def test_the_share_delays_but_never_refuses(tmp_path_factory):
    # a share whose waits would be minutes: each is cut at the hold and the request served
    for srv in serve_for_module(
        "sqlite",
        tmp_path_factory,
        "sharehold",
        job_warm_up=False,
        api_share=0.0001,
        api_burst_s=0.0,
        api_hold_s=0.5,
    ):
        share = srv.app.state.lfd.share
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=120) as c:
            assert c.post("/v1/sessions", json={"dt": DT, "policy": "none"}).status_code == 201
            assert all(c.get("/v1/sessions").status_code == 200 for _ in range(4))
        assert share.held >= 3 and share.refused == 0
        # the probes are never held
        assert httpx.get(f"{srv.base}/v1/health", timeout=60).status_code == 200
        assert httpx.get(f"{srv.base}/v1/ready", timeout=60).status_code == 200


def test_a_key_with_its_queue_full_gets_429_with_retry_after_at_once(tmp_path_factory):
    for srv in serve_for_module(
        "sqlite",
        tmp_path_factory,
        "share429",
        job_warm_up=False,
        api_concurrency=1,
        api_queue=1,
        body_timeout_s=120.0,
    ):
        share = srv.app.state.lfd.share
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=120) as c:
            sid = c.post("/v1/sessions", json={"dt": DT, "policy": "none"}).json()["id"]
        with contextlib.ExitStack() as stack:
            sock = _trickle_upload(srv.base, ADMIN_KEY)  # holds the key's one slot
            stack.callback(sock.close)
            _wait_until(_slot_taken, share)
            pool = stack.enter_context(ThreadPoolExecutor(1))
            queued = pool.submit(httpx.get, f"{srv.base}/v1/datasets", headers=auth(), timeout=120)
            _wait_until(_someone_waits, share)
            r = httpx.get(f"{srv.base}/v1/datasets", headers=auth(), timeout=60)
            assert r.status_code == 429, r.text
            assert r.headers["content-type"] == "application/problem+json"
            assert int(r.headers["retry-after"]) >= 1
            body = r.json()
            assert body["status"] == 429 and body["field"] == "Authorization"
            assert "waiting" in body["detail"]
            # a stream's opening is a request like the others: refused in its handshake
            with pytest.raises(InvalidStatus) as refused_ws:
                connect(
                    f"{srv.ws_base}/v1/sessions/{sid}/stream",
                    additional_headers=auth(),
                    open_timeout=120,
                )
            assert refused_ws.value.response.status_code == 429
            assert int(refused_ws.value.response.headers["Retry-After"]) >= 1
            assert not queued.done()  # still waiting for the slot, not refused
            sock.close()
            assert queued.result(timeout=120).status_code == 200
        assert share.refused == 2


def _slot_taken(share) -> bool:
    return any(caller.active for caller in share.callers.values())


def _someone_waits(share) -> bool:
    return any(caller.queue for caller in share.callers.values())


def _wait_until(condition, share, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition(share):
        assert time.monotonic() < deadline, "never happened"
        time.sleep(0.01)


def _trickle_upload(base: str, key: str) -> socket.socket:
    """Start a ``POST /v1/datasets`` whose body never finishes: in service until closed."""
    host, port = base.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=60)
    head = (
        "POST /v1/datasets HTTP/1.1\r\n"
        f"Host: {host}\r\nAuthorization: Bearer {key}\r\n"
        "Content-Type: multipart/form-data; boundary=xyz\r\nContent-Length: 100000\r\n\r\n"
        "--xyz\r\n"
    )
    sock.sendall(head.encode())
    return sock


def test_a_keys_requests_beyond_its_concurrency_wait_but_its_cycles_do_not(tmp_path_factory):
    for srv in serve_for_module(
        "sqlite",
        tmp_path_factory,
        "shareslot",
        job_warm_up=False,
        api_concurrency=1,
        api_hold_s=60.0,
        body_timeout_s=120.0,
    ):
        other = make_key(srv.base, "engineer", srv.data_dir, srv.database_url)
        share = srv.app.state.lfd.share
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=60) as c:
            sid = c.post("/v1/sessions", json={"dt": DT, "policy": "none"}).json()["id"]
        with contextlib.ExitStack() as stack:
            ws = stack.enter_context(
                connect(
                    f"{srv.ws_base}/v1/sessions/{sid}/stream",
                    additional_headers=auth(),
                    open_timeout=60,
                )
            )
            sock = _trickle_upload(srv.base, ADMIN_KEY)
            stack.callback(sock.close)
            # the upload holds the admin key's one slot (its key checked, its body awaited)
            _wait_until(_slot_taken, share)
            with ThreadPoolExecutor(1) as pool:
                second = pool.submit(
                    httpx.get, f"{srv.base}/v1/datasets", headers=auth(), timeout=120
                )
                # another key is answered; the same key's cycles are answered, on both
                # transports, while its second API request still waits for the slot
                r = httpx.get(f"{srv.base}/v1/datasets", headers=auth(other), timeout=60)
                assert r.status_code == 200
                for seq in range(1, 21):
                    ws.send(json.dumps({"seq": seq, "t": seq * DT, "fn": 1.0}))
                    assert json.loads(ws.recv(timeout=60))["seq"] == seq
                ws.close()
                for seq in range(21, 41):
                    r = httpx.post(
                        f"{srv.base}/v1/sessions/{sid}/step",
                        json={"seq": seq, "t": seq * DT, "fn": 1.0},
                        headers=auth(),
                        timeout=60,
                    )
                    assert r.status_code == 200, r.text
                assert not second.done(), "the key's second request did not wait for its slot"
                sock.close()  # the upload ends: the slot passes to the waiting request
                assert second.result(timeout=120).status_code == 200


def test_the_event_loop_thread_runs_above_the_threads_it_starts(tmp_path):
    srv = ProcessServer(tmp_path / "data").start()
    try:
        # a request handled in the thread pool, so that at least one pool thread exists
        assert httpx.get(f"{srv.base}/v1/datasets", headers=auth(), timeout=60).status_code == 200
        pid = srv.proc.pid
        nice = {
            int(tid): os.getpriority(os.PRIO_PROCESS, int(tid))
            for tid in os.listdir(f"/proc/{pid}/task")
        }
    finally:
        srv.stop()
    others = [n for tid, n in nice.items() if tid != pid]
    assert others, nice
    if os.geteuid() == 0:  # root may raise a thread's priority: the default -10 applies
        assert nice[pid] == -10, nice
    else:  # nobody else may: the loop keeps the process's priority, and says so in its log
        assert nice[pid] == os.getpriority(os.PRIO_PROCESS, 0)
        assert "needs root or CAP_SYS_NICE" in (tmp_path / f"server-{srv.port}.log").read_text()
    # the pool threads, the job workers' watchers and the rest start at nice 0 again
    assert min(others) >= 0, nice
