"""How the cost grows with the work: correction sessions at 250 Hz added one at a time to
one instance until the round trip's p99 passes 4 ms or more than 0.1 % of the answers miss
their cycle; then the same with two instances behind the documented routing (each session
on the instance that created it, reached at the ``stream_url`` it was given).

    python benchmarks/bench_capacity.py [--rate 250] [--level-s 3] [--max-sessions 64]

Needs the PostgreSQL on 127.0.0.1:5432 (a database of its own, dropped afterwards: the
instances share it as a cluster does). Each level adds one session and measures
``--level-s`` seconds of cycles of every open session: p99 of the round trip send → answer
(WebSocket stream, policy ``none``: the service's own per-message cost, no model), the
share of answers that arrived after their next cycle's deadline, and the CPU the
instance(s) spent per message (``/proc``). The knee is the last level within both limits.

The robots are one client process here (asyncio, one connection per session) on the same
machine: its own CPU is taken from the instances', so the knee is a lower bound of what a
dedicated instance host serves; the closing note says so with the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench_service import _cpu_s, _free_port, _wait  # noqa: E402  (this folder)

KEY = "lfd_bench_admin_" + secrets.token_hex(8)
P99_LIMIT_S = 0.004
MISS_LIMIT = 0.001


def _pg(sql: str) -> None:
    import psycopg

    with psycopg.connect(
        "host=127.0.0.1 port=5432 user=postgres dbname=test", autocommit=True
    ) as c:
        c.execute(sql)


def _serve(data: Path, url: str, log_dir: Path) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = dict(os.environ, LFD_ADMIN_KEY=KEY, LFD_DATABASE_URL=url, LFD_JOB_BACKEND="procrastinate")
    env["LFD_MAX_SESSIONS_PER_KEY"] = "1000"  # all the robots share one key here
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from lfd_app.cli import main; main()",
            "serve",
            "--port",
            str(port),
            "--data-dir",
            str(data),
            "--log-level",
            "warning",
            "--advertised-url",
            base,
        ],
        env=env,
        cwd=ROOT,
        stdout=open(log_dir / f"serve-{port}.log", "wb"),
        stderr=subprocess.STDOUT,
    )
    _wait(f"{base}/v1/ready", proc)
    return proc, base


class Robot:
    """One session driven at ``rate`` Hz over its stream; round trips and misses kept."""

    def __init__(self, stream_url: str, rate: float):
        self.url, self.period = stream_url, 1.0 / rate
        self.rtts: list[float] = []
        self.missed = 0
        self.task = None

    async def run(self, stop: asyncio.Event) -> None:
        from websockets.asyncio.client import connect

        headers = {"Authorization": f"Bearer {KEY}"}
        async with connect(self.url, additional_headers=headers, compression=None) as ws:
            start = time.perf_counter()
            seq = 0
            while not stop.is_set():
                seq += 1
                deadline = start + seq * self.period
                delay = deadline - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                fn = 15.0 + 10.0 * ((seq % 1000) / 1000.0)
                t0 = time.perf_counter()
                await ws.send(f'{{"seq":{seq},"t":{seq * self.period!r},"fn":{fn!r},"ft":1.0}}')
                await ws.recv()
                t1 = time.perf_counter()
                self.rtts.append(t1 - t0)
                if t1 > deadline + self.period:
                    self.missed += 1

    def take(self) -> tuple[list[float], int]:
        out, missed = self.rtts, self.missed
        self.rtts, self.missed = [], 0
        return out, missed


async def _ramp(
    bases: list[str], pids: list[int], rate: float, level_s: float, most: int, p99_only: bool
):
    import httpx

    stop = asyncio.Event()
    robots: list[Robot] = []
    levels = []
    async with httpx.AsyncClient(headers={"Authorization": f"Bearer {KEY}"}, timeout=30) as c:
        for n in range(1, most + 1):
            base = bases[(n - 1) % len(bases)]  # round robin over the instances
            r = await c.post(f"{base}/v1/sessions", json={"policy": "none", "dt": 1.0 / rate})
            r.raise_for_status()
            robot = Robot(r.json()["stream_url"], rate)
            robot.task = asyncio.create_task(robot.run(stop))
            robots.append(robot)
            await asyncio.sleep(0.5)  # connected and in step
            for rb in robots:
                rb.take()
            cpu0 = sum(_cpu_s(p) for p in pids)
            await asyncio.sleep(level_s)
            cpu1 = sum(_cpu_s(p) for p in pids)
            rtts, missed = [], 0
            for rb in robots:
                got, m = rb.take()
                rtts += got
                missed += m
            rtts.sort()
            p99 = rtts[int(0.99 * (len(rtts) - 1))] if rtts else float("nan")
            miss = missed / max(1, len(rtts))
            cpu_us = (cpu1 - cpu0) / max(1, len(rtts)) * 1e6
            ok = p99 <= P99_LIMIT_S and (p99_only or miss <= MISS_LIMIT)
            levels.append((n, len(rtts), p99, miss, cpu_us, ok))
            worst = rtts[-1] if rtts else float("nan")
            print(
                f"  {n:3d} sessions: {len(rtts):6d} answers, p99 {p99 * 1e3:6.2f} ms, "
                f"max {worst * 1e3:6.1f} ms, missed {100 * miss:6.3f} %, "
                f"server CPU {cpu_us:6.1f} µs/message" + ("" if ok else "  <- over the limit"),
                flush=True,
            )
            if not ok:
                break
            if any(rb.task.done() for rb in robots):
                for rb in robots:
                    if rb.task.done() and rb.task.exception():
                        raise rb.task.exception()
        stop.set()
        await asyncio.gather(*(rb.task for rb in robots), return_exceptions=True)
    good = [lv for lv in levels if lv[5]]
    return good[-1] if good else None, levels


def _run(coro):
    """``asyncio.run`` on uvloop where installed (its timers wake on time; the default
    loop's can be a millisecond late, which is a quarter of a 250 Hz cycle)."""
    try:
        import uvloop

        return uvloop.run(coro)
    except ImportError:
        return asyncio.run(coro)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=250.0, help="cycle rate per session (Hz)")
    parser.add_argument("--level-s", type=float, default=6.0, help="seconds measured per level")
    parser.add_argument("--max-sessions", type=int, default=64)
    parser.add_argument(
        "--p99-only",
        action="store_true",
        help="the knee by the p99 limit alone (missed cycles printed, not a limit): on a "
        "shared host whose stalls miss cycles with one session already",
    )
    args = parser.parse_args()
    name = "lfd_capacity_" + secrets.token_hex(4)
    _pg(f"CREATE DATABASE {name}")
    url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    tmp = Path(tempfile.mkdtemp(prefix="bench-capacity-"))
    knees = {}
    try:
        for count in (1, 2):
            procs = [_serve(tmp / "data", url, tmp) for _ in range(count)]
            try:
                print(f"{count} instance(s), sessions at {args.rate:g} Hz:", flush=True)
                knee, _ = _run(
                    _ramp(
                        [b for _, b in procs],
                        [p.pid for p, _ in procs],
                        args.rate,
                        args.level_s,
                        args.max_sessions,
                        args.p99_only,
                    )
                )
                knees[count] = knee
                if knee:
                    print(
                        f"  knee: {knee[0]} sessions ({knee[0] / count:g} per instance), "
                        f"p99 {knee[2] * 1e3:.2f} ms, {knee[4]:.1f} µs server CPU per message"
                    )
                else:
                    print("  knee: not even one session within the limits")
            finally:
                for p, _ in procs:
                    p.send_signal(signal.SIGTERM)
                for p, _ in procs:
                    p.wait(timeout=30)
    finally:
        _pg(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
    one = knees.get(1)
    load = os.getloadavg()[0]
    if one:
        cpu_bound = int(1e6 / (one[4] * args.rate)) if one[4] > 0 else 0
        print(
            f"\nOne instance on this {os.cpu_count()}-core machine (load average {load:.1f}, the "
            f"robots' client on the same cores) serves {one[0]} cells at {args.rate:g} Hz within "
            f"p99 ≤ 4 ms{'' if args.p99_only else ' and ≤ 0.1 % missed cycles'} "
            f"({100 * one[3]:.2f} % missed there); at {one[4]:.0f} µs of server CPU per "
            f"message one core's worth is about {cpu_bound} cells (the event loop is one "
            "thread: one core per instance, so a 2-core host runs two instances)."
        )


if __name__ == "__main__":
    main()
