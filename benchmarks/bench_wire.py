"""The bridge's per-packet wire work, compiled (``lfd_deburr/cell/_wire.c``) against what it
replaced (its Python twins and expat), in-process.

    .venv/bin/python benchmarks/bench_wire.py [--calls 20000] [--paced-ms 4]

For each piece (recognising an RSI controller packet, rendering the answer, reading one
cycle: the controller packet over loopback and the F/T socket drained, and one cycle's
answer: the DMP-AL guarded step, its clamp, the frame mapping and the rendered answer,
compiled ``_cycle.c`` against :class:`~lfd_deburr.cell.cycle.PassState`), prints the median
and p99 ns per call of the compiled function and of the Python one, and their ratio, twice:
back to back (hot caches) and paced one call per ``--paced-ms`` ms as the bridge is (cold:
what the idle time between packets leaves). The paced run interleaves the two
implementations, so the host's state lands on both alike.
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lfd_deburr.cell import netft, wire  # noqa: E402
from lfd_deburr.cell.rsi import (  # noqa: E402
    SIM_RSI_CONFIG,
    SenEncoder,
    format_rob,
    parse_rob,
    parse_rsi_config,
)

KORR = tuple(f"RKorr.{a}" for a in "XYZABC")


def _pieces():
    """name → (compiled call, Python call), each taking the call's index."""
    packet = format_rob(1_000_000, {"RIst": {"X": 0.0, "Y": 0.0, "Z": 0.0}})
    config = parse_rsi_config(SIM_RSI_CONFIG)
    values = {e.tag: ("" if e.type == "STRING" else 0) for e in config.receive}
    dynamic = tuple(t for t in KORR if t in values)
    sen = SenEncoder(config.sentype, config.layout(), values, dynamic)
    index = [KORR.index(t) for t in dynamic]
    order = tuple(index[j] for j in sen.order)
    out = (0.0123, 0.0, -0.0456, 0.0, 0.0789, 0.0)

    robot, ft, controller, sensor = (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in "1234"
    )
    for s in (robot, ft, controller, sensor):
        s.bind(("127.0.0.1", 0))
    for s in (robot, ft):
        s.setsockopt(socket.SOL_SOCKET, wire.SO_TIMESTAMPNS, 1)
    key = wire.address_key(sensor.getsockname())
    record = netft.encode_record(1, 1, 0, (0, -7e6, 2e7, 0, 0, 0))
    readers = {
        c: wire.cycle_reader(
            wire.Datagrams(robot, c), wire.Datagrams(ft, c), key, netft.RECORD_SIZE
        )
        for c in (True, False)
    }

    def cycle(compiled: bool):
        read = readers[compiled]

        def call(_k: int):
            sensor.sendto(record, ft.getsockname())
            controller.sendto(packet, robot.getsockname())
            t0 = time.perf_counter_ns()
            got = read(1.0)
            elapsed = time.perf_counter_ns() - t0
            assert got is not None and got[3] == record
            return elapsed

        return call

    def timed(fn):
        def call(k: int):
            t0 = time.perf_counter_ns()
            fn(k)
            return time.perf_counter_ns() - t0

        return call

    def answers():
        """The common cycle after the reads: a DMP-AL step, frame, answer; both ways."""
        from lfd_deburr.cell.cycle import STEP, PassState, compiled_cycle
        from lfd_deburr.cell.frames import CorrectionFrame, WrenchToForces, rotation_zyx
        from lfd_deburr.control import DeflectionCompensator
        from lfd_deburr.force_models import ForceTable, RBFForceModel

        rng = np.random.default_rng(0)
        fn = rng.uniform(3.0, 30.0, 300)[:, None]
        z = ForceTable(RBFForceModel().fit(fn, fn[:, 0] / 290.0))
        v = ForceTable(RBFForceModel().fit(fn, 0.01 * fn[:, 0]))
        frame = CorrectionFrame(rotation_zyx(0.0, 0.0, 180.0), "tip", (40.0, 0.0))

        def policy():
            return DeflectionCompensator(z, 0.004, 0.05, deviation=v, tool_offset=(40.0, 0.0))

        twin = compiled_cycle(
            policy(), frame, WrenchToForces(), 1e6, (sen.parts, order), False, -1, 0.012, 0.1
        )
        state = PassState(
            policy(), frame.to_frame, lambda c, _p, o: sen(c, [o[i] for i in index]), False, {}
        )
        for one in (twin, state):
            one.reset()

        def call(one):
            return lambda k: one.answer(STEP, k, None, k * 0.004, 20.0 + (k % 50) * 0.1, 7.0)

        return timed(call(twin)), timed(call(state))

    return {
        "one cycle's answer: step, frame, render": answers(),
        "recognise an RSI packet (vs expat)": (
            timed(lambda k: wire.scan_rob(packet)),
            timed(lambda k: parse_rob(packet).ipoc),
        ),
        "render the RSI answer (vs str.format)": (
            timed(lambda k: wire.render(sen.parts, out, order, k)),
            timed(lambda k: sen(k, [out[i] for i in index])),
        ),
        "read a cycle: packet + F/T drained": (cycle(True), cycle(False)),
    }


def _run(calls, n: int, paced_s: float) -> list[np.ndarray]:
    """ns per call of each of ``calls``, ``n`` rounds (one call of each per round), a round
    every ``paced_s`` s (0: back to back)."""
    times = [np.empty(n) for _ in calls]
    next_due = time.perf_counter()
    for k in range(n):
        for call, out in zip(calls, times):
            if paced_s:
                next_due += paced_s / len(calls)
                time.sleep(max(0.0, next_due - time.perf_counter()))
            out[k] = call(k)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000, help="calls per piece, back to back")
    ap.add_argument("--paced-ms", type=float, default=4.0, help="period of the paced run (ms)")
    ap.add_argument("--paced-calls", type=int, default=1500, help="calls per piece, paced")
    args = ap.parse_args()
    if not wire.COMPILED:
        sys.exit("lfd_deburr.cell._wire is not built: run scripts/setup.sh")
    print(
        f"{'piece':42s} {'run':6s} {'compiled p50/p99 ns':>22s} {'Python p50/p99 ns':>20s}  ratio p50"
    )
    for name, (compiled, python) in _pieces().items():
        for run, n, paced in (
            ("hot", args.calls, 0.0),
            ("paced", args.paced_calls, args.paced_ms / 1e3),
        ):
            if paced:  # interleaved, each call after its own idle time
                c, p = _run((compiled, python), n, paced)
            else:
                (c,), (p,) = _run((compiled,), n, 0.0), _run((python,), n, 0.0)
            cq, pq = np.percentile(c, [50, 99]), np.percentile(p, [50, 99])
            print(
                f"{name:42s} {run:6s} {cq[0]:10.0f} / {cq[1]:8.0f} {pq[0]:10.0f} / {pq[1]:8.0f}"
                f"  {pq[0] / cq[0]:5.1f}×"
            )


if __name__ == "__main__":
    main()
