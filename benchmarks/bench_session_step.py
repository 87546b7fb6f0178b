"""The per-cycle cost of a session in-process: :meth:`service.sessions.LiveSession.handle`
(parse, policy step, log row, answer) on one DMP-AL session, message after message.

    .venv/bin/python benchmarks/bench_session_step.py [--cycles 200000] [--repeats 5]

Prints the median over ``--repeats`` runs of the mean ns per message, for a message without
``y`` and one with it (the session's per-cycle log on, docs/design.md §10). Run it from
another checkout's root (``PYTHONPATH=<checkout>``) to compare before and after a change;
on a checkout without session logs it times what that checkout does.
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from calibration.profile import default_profile
    from lfd_deburr.control import CompensationModel, make_policy
    from lfd_deburr.training.fitting import train
    from service.sessions import LiveSession

    model = CompensationModel.load(
        train([ROOT / "data" / "samples" / "ramp-450"], {"estimator": "rbf"})
    )
    logs = "log_rows" in inspect.signature(LiveSession).parameters
    n = args.cycles

    def session():
        policy = make_policy("dmp-al", 0.001, model=model)
        kw = {"log_rows": n + 10} if logs else {}
        return LiveSession("ss_bench", policy, "h", "k", default_profile(), {}, **kw)

    def messages(with_y: bool) -> list[bytes]:
        out = []
        for i in range(1, n + 1):
            t = 0.001 * i
            fn = 20.0 + (i % 17) * 0.1
            y = f',"y":{0.0005 * i!r}' if with_y else ""
            out.append(f'{{"seq":{i},"t":{t!r},"fn":{fn!r},"ft":{0.35 * fn!r}{y}}}'.encode())
        return out

    print(f"{'with session logs' if logs else 'without session logs'}; {n} cycles per run")
    for with_y in (False, True):
        msgs = messages(with_y)
        label = "with y   " if with_y else "without y"
        try:
            session().handle(msgs[0])
        except Exception as exc:  # a checkout whose steps take no y
            print(f"  {label}: refused ({type(exc).__name__}: {exc})")
            continue
        runs = []
        for _ in range(args.repeats):
            s = session()
            handle = s.handle
            t0 = time.perf_counter_ns()
            for m in msgs:
                handle(m)
            runs.append((time.perf_counter_ns() - t0) / n)
            assert s.cycles == n
        print(
            f"  {label}: min {min(runs):.0f}, median {statistics.median(runs):.0f} ns/message "
            f"(runs: {', '.join(f'{r:.0f}' for r in runs)})"
        )


if __name__ == "__main__":
    main()
