"""Wall time of one simulated pass (docs/design.md §5, §8: 10,000 cycles in <= 1 s).

    .venv/bin/python benchmarks/bench_sim.py [--repeats 15]

Prints median and p99 of the pass wall time and the cost per control cycle for: a
bare Python loop of the same length (the floor any per-cycle Python loop pays),
the standard process (NullPolicy), the ideal compensator, and the PID baseline; for a
10,000-cycle pass (20 mm at 0.5 mm/s, 4 ms) and the thesis's full 40 mm pass (20,501 cycles).
Scanning is excluded (it runs once per pass, vectorised); a separate line times it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from lfd_deburr.control.base import Measurement, NullPolicy
from lfd_deburr.control.baselines import PIDForceControl
from lfd_deburr.sim import IdealCompensator, SimConfig, run_pass, straight


def _bare_loop(n: int) -> None:
    """The floor: a Python loop that builds a Measurement and steps a NullPolicy."""
    policy = NullPolicy(0.004)
    step = policy.step
    for k in range(n):
        step(Measurement(0.004 * k, 20.0, 7.0))


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _report(label: str, times: list[float], cycles: int) -> None:
    med = statistics.median(times)
    p99 = float(np.percentile(times, 99))
    print(
        f"{label:44s} median {med * 1e3:8.1f} ms   p99 {p99 * 1e3:8.1f} ms   "
        f"{med / cycles * 1e6:6.2f} µs/cycle"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    cfg = SimConfig(lead_in=0.0)
    for length in (20.0 - cfg.feed * cfg.dt, 40.0):  # 10,000 cycles; the full 40 mm pass
        profile = straight(0.45, length=length)
        n = cfg.n_cycles(profile.length)
        print(f"-- straight 450 µm, {profile.length:g} mm, {n} cycles at dt = {cfg.dt} s")
        _report(
            "baseline: bare Python loop + NullPolicy.step",
            _time(lambda n=n: _bare_loop(n), args.repeats),
            n,
        )
        for label, make in (
            ("pass, standard process (NullPolicy)", lambda: NullPolicy(cfg.dt)),
            ("pass, ideal compensator", lambda: IdealCompensator(cfg)),
            ("pass, PID baseline", lambda: PIDForceControl(cfg.dt)),
        ):
            times = _time(
                lambda make=make, profile=profile: run_pass(
                    profile, make(), cfg, seed=0, scan=False
                ),
                args.repeats,
            )
            _report(label, times, n)
    profile = straight(0.45)
    result = run_pass(profile, None, cfg, seed=0, scan=False)
    from lfd_deburr.sim.runner import _scan

    times = _time(
        lambda: _scan(result.machined_height, profile, cfg, np.random.default_rng(0)), args.repeats
    )
    print(
        f"scan of the 40 mm pass ({int(40 / cfg.scan_line_spacing) + 1} lines): "
        f"median {statistics.median(times) * 1e3:.1f} ms"
    )


if __name__ == "__main__":
    main()
