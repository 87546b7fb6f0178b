"""Correction sessions driven like robot controllers (DESIGN §8).

    .venv/bin/python benchmarks/bench_service.py [--seconds 30] [--rounds 3] [--sessions 4] [--rate 1000]

Starts, on loopback ports of this machine:

1. ``lfd-deburr serve`` on a temporary data directory; uploads ``data/samples/ramp-450``,
   trains a model (rbf) and opens one DMP-AL session per client;
2. a bare uvicorn WebSocket echo app (raw ASGI, same uvicorn settings: uvloop, httptools,
   the same WebSocket implementation), which answers each message with itself.

Then, alternating between the two servers for ``--rounds`` rounds (so a change in the
machine's background load falls on both alike), ``--sessions`` client *processes* (one per
robot) each send one step message per cycle, paced to the cycle with the deadline clock
(not back to back), for ``--seconds`` in all per server, and measure the round trip
send → answer; the percentiles pool the rounds. A cycle whose answer arrives
after the next cycle's deadline is a missed deadline. Answers must come back in order and
complete (``seq`` checked). Last, one client steps over HTTP at 250 Hz.

Targets: WebSocket p99 ≤ 1.3 × the echo's p99, nothing out of order; HTTP p99 ≤ 3 ms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


# -- the echo server -------------------------------------------------------------------------
async def echo_app(scope, receive, send):
    """A bare ASGI WebSocket echo (and a 200 for any HTTP request, for the health wait)."""
    if scope["type"] == "websocket":
        await receive()  # websocket.connect
        await send({"type": "websocket.accept"})
        while True:
            message = await receive()
            if message["type"] == "websocket.disconnect":
                return
            await send({"type": "websocket.send", "text": message.get("text")})
    elif scope["type"] == "http":
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": b'{"status":"ok"}'})
    elif scope["type"] == "lifespan":
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            else:
                await send({"type": "lifespan.shutdown.complete"})
                return


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(url: str, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited ({proc.returncode})")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise SystemExit(f"{url} not up after {timeout} s")


# -- a robot controller ----------------------------------------------------------------------
def _client(url: str, headers: dict, rate: float, seconds: float, warmup: int, out) -> None:
    """One controller: paced WebSocket steps; puts (round trips in s, missed, disorder)."""
    from websockets.sync.client import connect

    period = 1.0 / rate
    n = int(seconds * rate)
    rtts = []
    missed = disorder = 0
    with connect(url, additional_headers=headers, compression=None, max_queue=None) as ws:
        start = time.perf_counter() + 0.05
        for i in range(warmup + n):
            deadline = start + i * period
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            fn = 15.0 + 10.0 * ((i % 1000) / 1000.0)
            msg = f'{{"seq":{i + 1},"t":{(i + 1) * 0.001!r},"fn":{fn!r},"ft":{0.35 * fn!r}}}'
            t0 = time.perf_counter()
            ws.send(msg)
            answer = ws.recv(timeout=5)
            t1 = time.perf_counter()
            if json.loads(answer)["seq"] != i + 1:
                disorder += 1
            if i >= warmup:
                rtts.append(t1 - t0)
                if t1 > deadline + period:
                    missed += 1
    out.put((rtts, missed, disorder))


def _run_clients(urls: list[str], headers: dict, rate: float, seconds: float) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_client, args=(u, headers, rate, seconds, int(rate * 0.5), q))
             for u in urls]
    for p in procs:
        p.start()
    results = [q.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    return {"rtts": [x for r in results for x in r[0]],
            "missed": sum(r[1] for r in results), "disorder": sum(r[2] for r in results)}


def _pooled(rounds: list[dict]) -> dict:
    """Round trips of several rounds, pooled: n, p50, p99, max (s), missed, disorder."""
    rtts = sorted(x for r in rounds for x in r["rtts"])
    return {"n": len(rtts), "p50": _pct(rtts, 50), "p99": _pct(rtts, 99), "max": rtts[-1],
            "missed": sum(r["missed"] for r in rounds),
            "disorder": sum(r["disorder"] for r in rounds)}


def _pct(sorted_values, q):
    k = max(0, min(len(sorted_values) - 1, int(round(q / 100 * len(sorted_values) + 0.5)) - 1))
    return sorted_values[k]


def _http(base: str, sid: str, headers: dict, rate: float, seconds: float) -> dict:
    import httpx

    period = 1.0 / rate
    n = int(seconds * rate)
    rtts = []
    missed = 0
    with httpx.Client(base_url=base, headers=headers, timeout=5) as c:
        start = time.perf_counter() + 0.05
        for i in range(n):
            deadline = start + i * period
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            body = f'{{"seq":{i + 1},"t":{(i + 1) * period!r},"fn":20.0,"ft":7.0}}'
            t0 = time.perf_counter()
            r = c.post(f"/v1/sessions/{sid}/step", content=body,
                       headers={"content-type": "application/json"})
            t1 = time.perf_counter()
            assert r.status_code == 200, r.text
            if i >= rate * 0.5:
                rtts.append(t1 - t0)
                if t1 > deadline + period:
                    missed += 1
    rtts.sort()
    return {"n": len(rtts), "p50": _pct(rtts, 50), "p99": _pct(rtts, 99), "max": rtts[-1],
            "missed": missed}


def _fmt(name: str, r: dict) -> str:
    line = (f"{name:<26} n={r['n']:>7}  p50 {r['p50'] * 1e3:7.3f} ms  p99 {r['p99'] * 1e3:7.3f} ms"
            f"  max {r['max'] * 1e3:7.3f} ms  missed {r['missed']}")
    if "disorder" in r:
        line += f"  out-of-order {r['disorder']}"
    return line


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="duration of each load (s)")
    ap.add_argument("--sessions", type=int, default=4, help="concurrent robot clients")
    ap.add_argument("--rate", type=float, default=1000.0, help="WebSocket cycle rate (Hz)")
    ap.add_argument("--http-rate", type=float, default=250.0, help="HTTP step rate (Hz)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternate echo and service this many times (the load is split)")
    args = ap.parse_args()

    import httpx

    key = "lfd_bench_" + secrets.token_hex(12)
    headers = {"Authorization": f"Bearer {key}"}
    tmp = Path(tempfile.mkdtemp(prefix="lfd-bench-"))
    svc_port, echo_port = _free_port(), _free_port()
    env = dict(os.environ, LFD_ADMIN_KEY=key)
    env.pop("LFD_DATABASE_URL", None)
    uv_opts = ["--loop", "uvloop", "--http", "httptools", "--ws", "auto",
               "--log-level", "warning", "--no-access-log"]
    echo = subprocess.Popen([sys.executable, "-m", "uvicorn", "bench_service:echo_app",
                             "--host", "127.0.0.1", "--port", str(echo_port), *uv_opts],
                            cwd=Path(__file__).parent)
    svc = subprocess.Popen([sys.executable, "-c", "from lfd_deburr.cli import main; main()",
                            "serve", "--host", "127.0.0.1", "--port", str(svc_port),
                            "--data-dir", str(tmp / "data"), "--log-level", "warning"],
                           env=env, cwd=ROOT)
    try:
        _wait(f"http://127.0.0.1:{echo_port}/", echo)
        _wait(f"http://127.0.0.1:{svc_port}/v1/health", svc)
        base = f"http://127.0.0.1:{svc_port}"
        with httpx.Client(base_url=base, headers=headers, timeout=120) as c:
            import io
            import zipfile

            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as zf:
                for p in (ROOT / "data/samples/ramp-450").iterdir():
                    zf.write(p, p.name)
            ds = c.post("/v1/datasets", files={"bundle": ("ramp-450.zip", buf.getvalue())}).json()
            model = c.post("/v1/models", json={"name": "bench", "dataset_ids": [ds["id"]],
                                               "config": {"estimator": "rbf"}}).json()
            while (doc := c.get(f"/v1/models/{model['id']}").json())["status"] not in ("ready", "failed"):
                time.sleep(0.5)
            if doc["status"] != "ready":
                raise SystemExit(f"training failed: {doc['error']}")
            print(f"{args.sessions} sessions at {args.rate:g} Hz for {args.seconds:g} s each "
                  f"(one client process per session, paced), loopback, {os.cpu_count()} CPUs; "
                  f"echo and service alternate in {args.rounds} rounds so drift in the "
                  "machine's load falls on both alike")
            share = args.seconds / args.rounds
            echo_rounds, svc_rounds = [], []
            for k in range(args.rounds):
                echo_rounds.append(_run_clients([f"ws://127.0.0.1:{echo_port}/"] * args.sessions,
                                                {}, args.rate, share))
                sids = [c.post("/v1/sessions", json={"model_id": model["id"], "policy": "dmp-al",
                                                     "dt": 1.0 / args.rate}).json()["id"]
                        for _ in range(args.sessions)]
                svc_rounds.append(_run_clients(
                    [f"ws://127.0.0.1:{svc_port}/v1/sessions/{s}/stream" for s in sids],
                    headers, args.rate, share))
                for s in sids:
                    summary = c.delete(f"/v1/sessions/{s}").json()
                e, v = _pooled(echo_rounds[-1:]), _pooled(svc_rounds[-1:])
                print(f"  round {k + 1}: echo p99 {e['p99'] * 1e3:.3f} ms, service p99 "
                      f"{v['p99'] * 1e3:.3f} ms, ratio {v['p99'] / e['p99']:.2f}")
            echo_r, svc_r = _pooled(echo_rounds), _pooled(svc_rounds)
            print(_fmt("bare uvicorn WS echo", echo_r))
            print(_fmt("service WS step (dmp-al)", svc_r))
            ratio = svc_r["p99"] / echo_r["p99"]
            ok = "meets" if ratio <= 1.3 and svc_r["disorder"] == 0 else "MISSES"
            print(f"p99 ratio service/echo: {ratio:.2f} (target <= 1.3: {ok})")
            lat = summary["latency_us"]
            print(f"server-side policy step (last session): p50 {lat['p50']:.1f} us  "
                  f"p99 {lat['p99']:.1f} us  max {lat['max']:.1f} us")
            sid = c.post("/v1/sessions", json={"model_id": model["id"], "policy": "dmp-al",
                                               "dt": 1.0 / args.http_rate}).json()["id"]
            http_r = _http(base, sid, headers, args.http_rate, args.seconds)
            ok = "meets" if http_r["p99"] <= 0.003 else "MISSES"
            print(_fmt(f"service HTTP step {args.http_rate:g} Hz", http_r)
                  + f"  (target p99 <= 3 ms: {ok})")
    finally:
        for p in (svc, echo):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (svc, echo):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
