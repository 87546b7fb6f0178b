"""Correction sessions while the API is busy or attacked (issue 28), interleaved in one run.

    .venv/bin/python benchmarks/bench_busy.py [--seconds 15] [--block-s 5] [--sessions 4]
        [--rate 1000] [--big-cycles 262144] [--guard-ms 250] [--echo-under-load]

Starts ``lfd-deburr serve`` on a temporary SQLite data directory and the bare uvicorn
WebSocket echo of ``bench_service.py`` (same uvicorn settings), uploads
``data/samples/ramp-450``, trains a model (rbf) and opens one DMP-AL session per client.
``--sessions`` client *processes* (one per robot) each hold a WebSocket to a session and one
to the echo, and send one step message per cycle at ``--rate``, paced by the deadline clock
(``perf_counter``, the same grid in every process), timing the round trip send → answer and
checking the answer's ``seq``. A cycle whose answer comes after the next cycle's deadline
is missed, and the cycles whose deadline passed meanwhile are skipped, as a robot does (it
does not wait: the next packet comes on its own clock); so *answers per second* falls when
the server stalls.

The run is cut into blocks of ``--block-s``; the blocks cycle through four phases, all in
the same run (a hiccup of the host lands in one block of one phase, not in a whole run):

1. ``alone``: nothing but the sessions;
2. ``busy``: the API busy as a plant's tools keep it: 3 pollers at 5 Hz (``GET
   /v1/models/{id}``, ``GET /v1/sessions``, ``GET /v1/reports/{id}``), a dataset upload
   every 2 s, and a batch report job running (one after another from the block's start;
   the last may end in the hostile block that follows);
3. ``hostile``: a second key (role ``controller``) doing issue 28's table at once: loops of
   ``GET /v1/sessions/{id}`` and ``GET /v1/sessions/{id}/log`` on a session of its own
   filled with ``--big-cycles`` cycles before the run, ``GET /v1/sessions`` in a loop,
   ``DELETE`` of a full session (filled before the run, one per hostile block) and
   WebSocket step messages near uvicorn's 16 MiB default on a session of its own (a
   3.5 M-number array, bad UTF-16, 8 M-deep nesting, a long string);
4. ``echo``: the same clients against the bare echo (the floor).

With ``--echo-under-load`` two more phases follow: ``echo+busy`` and ``echo+hostile``, the
clients against the bare echo while the API gets the busy and the hostile load. They
measure what the per-cycle path could at best keep on this host if it ran in a process of
its own as cheap as the echo, untouched by the API: the share of the latency that the
host's CPUs (the load's own clients among them) take, which no server design removes.

The server runs with ``--session-idle 3600`` (the filled sessions wait for the run); no
load request is started that would, taking as long as its last one, end after its block.
The first ``--guard-ms`` of every block are left out of every phase's figures (what the
phase before left in flight). Per phase: p50 / p99 / max of the round trips (ms), answers
per second (all sessions) and missed deadlines; then the ratios busy/alone, hostile/alone
(p99, and answers per second) and alone/echo (p99), and one JSON line (``"bench":
"busy"``). The hostile client never stops the run: each request's outcome is counted (2xx,
4xx refusals, 5xx, errors, WebSocket close codes such as 1009), and printed.

Targets (issue 28): busy p99 ≤ 1.2 × alone; hostile p99 ≤ 1.5 × alone with ≥ 90 % of the
answers per second; alone p99 ≤ 1.1 × echo.
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import math
import multiprocessing as mp
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
from array import array
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_service import _free_port, _pct, _wait, start_echo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("alone", "busy", "hostile", "echo")
#: ``--echo-under-load``: the echo while the API is busy or attacked
LOADED_ECHO = ("echo+busy", "echo+hostile")
#: the load the API gets in each phase
LOAD = {"alone": None, "busy": "busy", "hostile": "hostile", "echo": None}
LOAD.update({"echo+busy": "busy", "echo+hostile": "hostile"})
UV_OPTS = [
    "--loop",
    "uvloop",
    "--http",
    "httptools",
    "--ws",
    "auto",
    "--log-level",
    "warning",
    "--no-access-log",
]


class Grid:
    """The cycle grid every process shares: cycle ``i`` is due at ``start + i / rate``; the
    first ``warmup`` cycles are a warm-up (on the service), then blocks of ``block`` cycles
    cycle through :data:`PHASES`."""

    def __init__(
        self,
        start: float,
        rate: float,
        warmup: int,
        block: int,
        blocks: int,
        phases: tuple[str, ...] = PHASES,
    ):
        self.start, self.rate, self.warmup, self.block, self.blocks = (
            start,
            rate,
            warmup,
            block,
            blocks,
        )
        self.phases = phases
        self.total = warmup + block * blocks

    def at(self, i: int) -> tuple[int, int]:
        """(block index, cycle within the block) of cycle ``i``; block -1: the warm-up."""
        j = i - self.warmup
        return (-1, i) if j < 0 else (j // self.block, j % self.block)

    def phase(self, b: int) -> str:
        return "alone" if b < 0 else self.phases[b % len(self.phases)]

    def now(self) -> tuple[int, str, float]:
        """(block, phase, s left in it) now; block ``blocks``: the run is over."""
        i = math.floor((time.perf_counter() - self.start) * self.rate)
        if i >= self.total:
            return self.blocks, "over", 0.0
        b, k = self.at(max(i, 0))
        return b, self.phase(b), ((self.block if b >= 0 else self.warmup) - k) / self.rate

    def block_start(self, b: int) -> float:
        return self.start + (self.warmup + b * self.block) / self.rate


def _step_message(seq: int, period: float) -> str:
    fn = 15.0 + 10.0 * ((seq % 1000) / 1000.0)
    return f'{{"seq":{seq},"t":{seq * period!r},"fn":{fn!r},"ft":{0.35 * fn!r}}}'


def _client(
    svc_url, echo_url, headers, rate, warmup, block, blocks, guard, ready, go, start, out, phases
):
    """One controller process: a WebSocket to its session and one to the echo."""
    import contextlib

    from websockets.sync.client import connect

    with contextlib.ExitStack() as stack:
        svc = stack.enter_context(
            connect(svc_url, additional_headers=headers, compression=None, max_queue=None)
        )
        echo = stack.enter_context(connect(echo_url, compression=None, max_queue=None))
        ready.put(True)
        go.wait()
        grid = Grid(start.value, rate, warmup, block, blocks, phases)
        period = 1.0 / rate
        rtts = {p: array("d") for p in phases}
        missed = dict.fromkeys(phases, 0)
        disorder = dict.fromkeys(phases, 0)
        seqs = {"svc": 0, "echo": 0}
        i = 0
        while i < grid.total:
            deadline = grid.start + i * period
            delay = deadline - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            b, k = grid.at(i)
            phase = grid.phase(b)
            which = "echo" if phase.startswith("echo") else "svc"
            ws = echo if which == "echo" else svc
            seq = seqs[which] = seqs[which] + 1
            t0 = time.perf_counter()
            ws.send(_step_message(seq, period))
            answer = json.loads(ws.recv(timeout=60))
            t1 = time.perf_counter()
            counted = b >= 0 and k >= guard
            if answer.get("seq") != seq:
                disorder[phase] += 1
            if counted:
                rtts[phase].append(t1 - t0)
            # the next cycle whose deadline is still ahead (a robot does not wait)
            nxt = max(i + 1, math.ceil((t1 - grid.start) * rate))
            if counted and nxt > i + 1:
                missed[phase] += nxt - i - 1
            i = nxt
        out.put(
            {
                "rtts": {p: v.tobytes() for p, v in rtts.items()},
                "missed": missed,
                "disorder": disorder,
            }
        )


# -- the load ---------------------------------------------------------------------------------
class Counter:
    """Outcomes of the load's requests by activity: ``2xx``, ``4xx``, ``5xx``, ``close NNNN``,
    ``error <type>``, and the slowest answer (s)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.slowest: dict[str, float] = collections.defaultdict(float)

    def add(self, what: str, outcome: str, seconds: float | None = None) -> None:
        with self.lock:
            self.counts[what][outcome] += 1
            if seconds is not None:
                self.slowest[what] = max(self.slowest[what], seconds)

    def http(self, what: str, fn, *args, **kw):
        t0 = time.perf_counter()
        try:
            r = fn(*args, **kw)
        except Exception as exc:  # the load must never stop the run
            self.add(what, f"error {type(exc).__name__}", time.perf_counter() - t0)
            return None
        self.add(what, f"{r.status_code // 100}xx", time.perf_counter() - t0)
        return r

    def table(self) -> dict:
        return {
            w: {"outcomes": dict(c), "slowest_s": round(self.slowest[w], 4)}
            for w, c in sorted(self.counts.items())
        }


def _in_phase(grid: Grid, load: str, stop: threading.Event, margin: float = 0.0) -> bool:
    """Wait until a phase with ``load`` (``LOAD``) holds with more than ``margin`` s left;
    False once the run ends."""
    while not stop.is_set():
        b, p, left = grid.now()
        if p == "over":
            return False
        if LOAD[p] == load and left > margin:
            return True
        time.sleep(0.005)
    return False


def _loop(grid, phase, stop, fn, period: float = 0.0):
    """Run ``fn()`` during every block of ``phase``, every ``period`` s (0: back to back);
    no call is started that would, taking as long as the last one, end after the block."""

    def run():
        last = 0.0
        while _in_phase(grid, phase, stop, margin=last):
            t0 = time.perf_counter()
            fn()
            last = time.perf_counter() - t0
            if period:
                time.sleep(max(0.0, period - last))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


#: the busy phase's tools; each has a key of its own (an engineer's)
BUSY_TOOLS = ("models", "sessions", "reports", "upload", "report job")


def _busy(grid, stop, counter, base, keys, model_id, report_id, report_body, bundle):
    import httpx

    threads = []

    def headers(tool):
        return {"Authorization": f"Bearer {keys[tool]}"}

    def poller(path):
        tool = path.split("/")[2]
        c = httpx.Client(base_url=base, headers=headers(tool), timeout=60)
        return lambda: counter.http(f"busy GET {tool}", c.get, path)

    for path in (f"/v1/models/{model_id}", "/v1/sessions", f"/v1/reports/{report_id}"):
        threads.append(_loop(grid, "busy", stop, poller(path), period=0.2))
    up = httpx.Client(base_url=base, headers=headers("upload"), timeout=120)

    def upload():
        counter.http(
            "busy POST datasets",
            up.post,
            "/v1/datasets",
            files={"bundle": ("ramp-450.zip", bundle)},
        )

    threads.append(_loop(grid, "busy", stop, upload, period=2.0))
    rc = httpx.Client(base_url=base, headers=headers("report job"), timeout=60)

    def reports():
        # one report at a time from each busy block's start; one still running at the
        # block's end finishes in the hostile block that follows (it is not cancelled: a
        # cancel kills the worker, whose replacement would warm up in the next phases)
        while _in_phase(grid, "busy", stop, margin=0.5):
            r = counter.http("busy POST reports", rc.post, "/v1/reports", json=report_body)
            if r is None or r.status_code != 202:
                time.sleep(0.5)
                continue
            rid = r.json()["id"]
            while not stop.is_set():
                doc = counter.http("busy GET report job", rc.get, f"/v1/reports/{rid}")
                status = doc.json().get("status") if doc is not None else None
                if status not in ("queued", "running", None):
                    counter.add("busy report jobs", status)
                    break
                time.sleep(0.2)

    t = threading.Thread(target=reports, daemon=True)
    t.start()
    threads.append(t)
    return threads


# -- the hostile key's messages ---------------------------------------------------------------
def hostile_messages() -> dict[str, str]:
    """Step messages just under uvicorn's 16 MiB default (``ws_max_size`` 16 777 216 B)."""
    head = '{"seq":1,"t":0.0,"fn":20.0,"ft":7.0,'
    return {
        "3.5M-number array": '{"seq":1,"t":0.0,"fn":[' + ",".join(["1.5"] * 3_500_000) + "]}",
        "bad UTF-16": head + '"x":"' + "\\ud800" * 2_700_000 + '"}',
        "8M-deep nesting": "[" * 8_000_000 + "]" * 8_000_000,
        "long string": head + '"x":"' + "a" * 16_000_000 + '"}',
    }


def _hostile(grid, stop, counter, base, ws_base, hkey, big_sid, close_sids, hostile_sid):
    import logging

    import httpx
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    # a connection the server drops without a close frame is counted, not logged
    logging.getLogger("websockets").setLevel(logging.CRITICAL)
    headers = {"Authorization": f"Bearer {hkey}"}
    threads = []

    def getter(path, what):
        c = httpx.Client(base_url=base, headers=headers, timeout=120)
        return lambda: counter.http(what, c.get, path)

    threads.append(_loop(grid, "hostile", stop, getter(f"/v1/sessions/{big_sid}", "GET session")))
    threads.append(
        _loop(grid, "hostile", stop, getter(f"/v1/sessions/{big_sid}/log", "GET session log"))
    )
    threads.append(_loop(grid, "hostile", stop, getter("/v1/sessions", "GET sessions")))
    pending = list(close_sids)
    dc = httpx.Client(base_url=base, headers=headers, timeout=120)

    def closer():
        # one per hostile block, in its middle (past the guard, so its stall counts)
        done = set()
        while _in_phase(grid, "hostile", stop):
            b, _, left = grid.now()
            if b in done or not pending or left > grid.block / grid.rate / 2:
                time.sleep(0.01)
                continue
            done.add(b)
            counter.http("DELETE full session", dc.delete, f"/v1/sessions/{pending.pop(0)}")

    t = threading.Thread(target=closer, daemon=True)
    t.start()
    threads.append(t)
    messages = hostile_messages()
    url = f"{ws_base}/v1/sessions/{hostile_sid}/stream"

    def big_messages():
        names = list(messages)
        sent = [0]

        def one(ws):
            name = names[sent[0] % len(names)]
            sent[0] += 1
            t0 = time.perf_counter()
            try:
                ws.send(messages[name])
                answer = json.loads(ws.recv(timeout=60))
            except ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd is not None else "none (dropped)"
                counter.add(f"WS {name}", f"close {code}", time.perf_counter() - t0)
                raise
            status = answer.get("status", "ok") if answer.get("type") == "error" else "ok"
            counter.add(f"WS {name}", f"answer {status}", time.perf_counter() - t0)

        while _in_phase(grid, "hostile", stop):
            try:
                with connect(
                    url, additional_headers=headers, compression=None, max_size=None
                ) as ws:
                    while _in_phase(grid, "hostile", stop):
                        one(ws)
            except ConnectionClosed:
                pass  # counted; a new connection
            except Exception as exc:  # never stop the run
                counter.add("WS connect/send", f"error {type(exc).__name__}")
                time.sleep(0.1)

    t = threading.Thread(target=big_messages, daemon=True)
    t.start()
    threads.append(t)
    return threads


# -- setting up -------------------------------------------------------------------------------
def _zip(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, p.name)
    return buf.getvalue()


def fill(ws_url: str, headers: dict, cycles: int, rate: float = 1000.0, window: int = 256) -> float:
    """Step a session ``cycles`` times as fast as it answers (``window`` messages in flight);
    returns the messages per second."""
    from websockets.sync.client import connect

    period = 1.0 / rate
    t0 = time.perf_counter()
    with connect(ws_url, additional_headers=headers, compression=None, max_queue=None) as ws:
        seq = 0
        while seq < cycles:
            n = min(window, cycles - seq)
            for k in range(n):
                ws.send(_step_message(seq + k + 1, period))
            for _ in range(n):
                ws.recv(timeout=120)
            seq += n
    return cycles / (time.perf_counter() - t0)


def _wait_job(c, path: str) -> dict:
    while (doc := c.get(path).json())["status"] in ("queued", "running"):
        time.sleep(0.3)
    if doc["status"] != "ready":
        raise SystemExit(f"{path}: {doc['status']}: {doc.get('error')}")
    return doc


def _stats(raw: list[dict], phase: str, seconds: float) -> dict:
    rtts = sorted(x for r in raw for x in array("d", r["rtts"][phase]))
    if not rtts:
        return {"n": 0}
    return {
        "n": len(rtts),
        "p50_ms": _pct(rtts, 50) * 1e3,
        "p99_ms": _pct(rtts, 99) * 1e3,
        "max_ms": rtts[-1] * 1e3,
        "answers_per_s": len(rtts) / seconds,
        "missed": sum(r["missed"][phase] for r in raw),
        "disorder": sum(r["disorder"][phase] for r in raw),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="cycles per phase in all (s)")
    ap.add_argument("--block-s", type=float, default=5.0, help="length of one block (s)")
    ap.add_argument("--sessions", type=int, default=4, help="concurrent robot clients")
    ap.add_argument("--rate", type=float, default=1000.0, help="cycle rate (Hz)")
    ap.add_argument(
        "--big-cycles",
        type=int,
        default=262144,
        help="cycles in the hostile key's big session (and in each session it closes)",
    )
    ap.add_argument(
        "--guard-ms", type=float, default=250.0, help="left out at the start of every block (ms)"
    )
    ap.add_argument(
        "--echo-under-load",
        action="store_true",
        help="add the phases echo+busy and echo+hostile (the echo while the API is loaded)",
    )
    ap.add_argument(
        "--server-option",
        action="append",
        default=[],
        help="an option for 'lfd-deburr serve' (repeatable)",
    )
    args = ap.parse_args()
    import httpx

    phases = PHASES + (LOADED_ECHO if args.echo_under_load else ())
    rounds = max(1, math.ceil(args.seconds / args.block_s))
    hostile_blocks = rounds * sum(LOAD[p] == "hostile" for p in phases)
    block = max(1, round(args.block_s * args.rate))
    guard = min(block - 1, round(args.guard_ms * 1e-3 * args.rate))
    key = "lfd_bench_" + secrets.token_hex(12)
    headers = {"Authorization": f"Bearer {key}"}
    tmp = Path(tempfile.mkdtemp(prefix="lfd-bench-busy-"))
    svc_port, echo_port = _free_port(), _free_port()
    env = dict(os.environ, LFD_ADMIN_KEY=key, LFD_JOB_BACKEND="local")
    env.pop("LFD_DATABASE_URL", None)
    echo = start_echo(echo_port, UV_OPTS)
    data = tmp / "data"
    svc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from lfd_app.cli import main; main()",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(svc_port),
            "--data-dir",
            str(data),
            "--log-level",
            "warning",
            "--session-idle",
            "3600",  # the sessions filled before the run wait for it
            *args.server_option,
        ],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    base, ws_base = f"http://127.0.0.1:{svc_port}", f"ws://127.0.0.1:{svc_port}"
    stop = threading.Event()
    share: dict = {}
    try:
        _wait(f"http://127.0.0.1:{echo_port}/", echo)
        _wait(f"{base}/v1/ready", svc)

        def new_key(role: str, name: str) -> str:
            return subprocess.run(
                [
                    sys.executable,
                    "-c",
                    "from lfd_app.cli import main; main()",
                    "keys",
                    "create",
                    "--role",
                    role,
                    "--name",
                    name,
                    "--data-dir",
                    str(data),
                ],
                env=env,
                cwd=ROOT,
                check=True,
                capture_output=True,
                text=True,
            ).stdout.split()[-1]

        hkey = new_key("controller", "hostile")
        # each of the plant's tools with a key of its own, as a plant would give them
        busy_keys = {tool: new_key("engineer", f"busy {tool}") for tool in BUSY_TOOLS}
        hheaders = {"Authorization": f"Bearer {hkey}"}
        with (
            httpx.Client(base_url=base, headers=headers, timeout=120) as c,
            httpx.Client(base_url=base, headers=hheaders, timeout=120) as h,
        ):
            bundle = _zip(ROOT / "data/samples/ramp-450")
            ds = c.post("/v1/datasets", files={"bundle": ("ramp-450.zip", bundle)})
            ds.raise_for_status()
            ds_id = ds.json()["id"]
            model = c.post(
                "/v1/models",
                json={"name": "bench", "dataset_ids": [ds_id], "config": {"estimator": "rbf"}},
            ).json()
            _wait_job(c, f"/v1/models/{model['id']}")
            report_body = {
                "scans": [{"dataset_id": ds_id, "label": "SGP"}],
                "reference": {"type": "plane", "z": 0.0},
                "title": "bench-busy",
            }
            r = c.post("/v1/reports", json=report_body)
            r.raise_for_status()
            t0 = time.perf_counter()
            report = _wait_job(c, f"/v1/reports/{r.json()['id']}")
            report_s = time.perf_counter() - t0

            def session(client):
                r = client.post(
                    "/v1/sessions",
                    json={"model_id": model["id"], "policy": "dmp-al", "dt": 1.0 / args.rate},
                )
                r.raise_for_status()
                return r.json()["id"]

            ctx = mp.get_context("spawn")
            sids = [session(c) for _ in range(args.sessions)]
            big_sid = session(h)
            close_sids = [session(h) for _ in range(hostile_blocks)]
            t0 = time.perf_counter()
            with ctx.Pool(
                min(4, 1 + hostile_blocks)
            ) as pool:  # one process per session: as fast as it answers
                rates = pool.starmap(
                    fill,
                    [
                        (f"{ws_base}/v1/sessions/{s}/stream", hheaders, args.big_cycles)
                        for s in [big_sid, *close_sids]
                    ],
                )
            hostile_sid = session(h)  # opened now: it must not expire idle meanwhile
            print(
                f"filled {1 + hostile_blocks} hostile sessions with {args.big_cycles} cycles each in "
                f"{time.perf_counter() - t0:.1f} s ({min(rates):.0f}-{max(rates):.0f} cycles/s); "
                f"a report takes {report_s:.1f} s"
            )
            print(
                f"{args.sessions} sessions at {args.rate:g} Hz, {rounds} rounds of "
                f"{len(phases)} phases x {args.block_s:g} s blocks ({args.guard_ms:g} ms left "
                f"out at each block's start), loopback, {os.cpu_count()} CPUs"
            )
            ready, out, go, start = ctx.Queue(), ctx.Queue(), ctx.Event(), ctx.Value("d", 0.0)
            warmup = int(args.rate * 0.5)
            nblocks = rounds * len(phases)
            procs = [
                ctx.Process(
                    target=_client,
                    args=(
                        f"{ws_base}/v1/sessions/{s}/stream",
                        f"ws://127.0.0.1:{echo_port}/",
                        headers,
                        args.rate,
                        warmup,
                        block,
                        nblocks,
                        guard,
                        ready,
                        go,
                        start,
                    ),
                    kwargs={"out": out, "phases": phases},
                )
                for s in sids
            ]
            for p in procs:
                p.start()
            for _ in procs:
                ready.get(timeout=120)
            start.value = time.perf_counter() + 0.3
            grid = Grid(start.value, args.rate, warmup, block, nblocks, phases)
            counter = Counter()
            load = _busy(
                grid, stop, counter, base, busy_keys, model["id"], report["id"], report_body, bundle
            )
            load += _hostile(
                grid, stop, counter, base, ws_base, hkey, big_sid, close_sids, hostile_sid
            )
            go.set()
            run_s = grid.total / args.rate
            raw = [out.get(timeout=run_s + 600) for _ in procs]
            stop.set()
            for p in procs:
                p.join(timeout=30)
            for t in load:
                t.join(timeout=120)
            # what the server's per-key share did to the load (service/share.py)
            exposition = httpx.get(f"{base}/metrics", timeout=60).text
            share = {
                line.split()[0]: int(float(line.split()[1]))
                for line in exposition.splitlines()
                if line.startswith(("lfd_api_held_total ", "lfd_api_refused_total "))
            }
    finally:
        stop.set()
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
    print(
        "the server held {} request(s) for their key's share and refused {} (429)".format(
            share.get("lfd_api_held_total", 0), share.get("lfd_api_refused_total", 0)
        )
    )
    counted_s = rounds * (block - guard) / args.rate
    stats = {p: _stats(raw, p, counted_s) for p in phases}
    ideal = args.sessions * args.rate
    print(f"{'phase':<12} {'n':>7} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'answers/s':>10}")
    for p in phases:
        s = stats[p]
        if not s["n"]:
            print(f"{p:<12} no answers")
            continue
        print(
            f"{p:<12} {s['n']:>7} {s['p50_ms']:8.3f} {s['p99_ms']:8.3f} {s['max_ms']:8.1f} "
            f"{s['answers_per_s']:10.0f}  ({100 * s['answers_per_s'] / ideal:.1f} % of "
            f"{ideal:g}; missed {s['missed']}, out of order {s['disorder']})"
        )

    def ratio(a, b, field="p99_ms"):
        return stats[a][field] / stats[b][field] if stats[a]["n"] and stats[b]["n"] else None

    ratios = {
        "busy/alone p99": ratio("busy", "alone"),
        "hostile/alone p99": ratio("hostile", "alone"),
        "hostile/alone answers": ratio("hostile", "alone", "answers_per_s"),
        "alone/echo p99": ratio("alone", "echo"),
    }
    targets = {
        "busy/alone p99": lambda x: x <= 1.2,
        "hostile/alone p99": lambda x: x <= 1.5,
        "hostile/alone answers": lambda x: x >= 0.9,
        "alone/echo p99": lambda x: x <= 1.1,
    }
    if args.echo_under_load:  # no targets: what the host leaves a process of its own
        ratios["echo+busy/echo p99"] = ratio("echo+busy", "echo")
        ratios["echo+hostile/echo p99"] = ratio("echo+hostile", "echo")
        ratios["echo+hostile/echo answers"] = ratio("echo+hostile", "echo", "answers_per_s")
    for name, x in ratios.items():
        if x is None:
            print(f"{name}: n/a")
            continue
        if name not in targets:
            print(f"{name}: {x:.2f} (the floor of any server design on this host)")
            continue
        bound = {"busy/alone p99": "<= 1.2", "hostile/alone p99": "<= 1.5"}.get(
            name, ">= 0.9" if "answers" in name else "<= 1.1"
        )
        print(f"{name}: {x:.2f} (target {bound}: {'meets' if targets[name](x) else 'MISSES'})")
    print("the load's requests (outcome: count; slowest answer):")
    hostile = counter.table()
    for what, row in hostile.items():
        outcomes = ", ".join(f"{k}: {v}" for k, v in sorted(row["outcomes"].items()))
        print(f"  {what:<28} {outcomes}; slowest {row['slowest_s'] * 1e3:.0f} ms")
    print(
        json.dumps(
            {
                "bench": "busy",
                "sessions": args.sessions,
                "rate": args.rate,
                "block_s": args.block_s,
                "rounds": rounds,
                "big_cycles": args.big_cycles,
                "phases": {
                    p: {k: (round(v, 4) if isinstance(v, float) else v) for k, v in s.items()}
                    for p, s in stats.items()
                },
                "ratios": {k: (round(v, 3) if v is not None else None) for k, v in ratios.items()},
                "load": hostile,
                "share": share,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
