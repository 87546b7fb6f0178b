"""Per-cycle cost of the compensators, and DMP fit/step cost, against baselines in one run.

    .venv/bin/python benchmarks/bench_compensator.py [--cycles 100000] [--repeats 5]

Prints, per policy, the median and p99 of one ``Policy.step`` call (µs, timed call by call
with ``perf_counter_ns``; the timer's own cost is printed and subtracted), the ratio to the
standard process (``none``: the interface's own overhead), and, for scale, one step of our
``DiscreteDMP`` (2 DoF × 20 kernels) beside movement_primitives' ``DMP.step`` when it is
installed (``pip install -e '.[bench]'``; optional, never needed by tests). The DMP
comparison itself (imitation RMSE and step) is ``benchmarks/bench_dmp.py``.

Target (docs/design.md §8): compensator step median ≤ 5 µs.
"""

from __future__ import annotations

import argparse
import gc
import platform
import sys
import time

import numpy as np

from lfd_deburr.control import Measurement, build_artifact, load_policy
from lfd_deburr.force_models import RBFForceModel

TARGET_MEDIAN_US = 5.0
DT = 0.004


def timer_overhead_ns(n: int) -> float:
    clock = time.perf_counter_ns
    samples = np.empty(n)
    for k in range(n):
        a = clock()
        samples[k] = clock() - a
    return float(np.median(samples))


def measured_overhead_ns() -> float:
    """The timer's own cost (ns), printed with the interpreter it was measured on."""
    overhead = timer_overhead_ns(100_000)
    print(
        f"Python {platform.python_version()} ({sys.executable}); "
        f"timer overhead {overhead:.0f} ns (subtracted)"
    )
    return overhead


def time_calls(call, args_list, overhead_ns: float) -> np.ndarray:
    """Per-call wall time (µs) of ``call(*args)`` over ``args_list``."""
    clock = time.perf_counter_ns
    out = np.empty(len(args_list))
    gc.disable()
    try:
        for k, args in enumerate(args_list):
            a = clock()
            call(*args)
            out[k] = clock() - a
    finally:
        gc.enable()
    return (out - overhead_ns) / 1e3


def artifact_for_bench() -> dict:
    rng = np.random.default_rng(0)
    fn = rng.uniform(3.0, 30.0, 400)
    deflection = RBFForceModel().fit(fn[:, None], fn / 290.0 + rng.normal(0, 0.002, fn.size))
    deviation = RBFForceModel().fit(fn[:, None], 0.01 * fn + rng.normal(0, 0.005, fn.size))
    return build_artifact(deflection, 0.05, deviation, 0.05)


def measurements(n: int) -> list[tuple[Measurement]]:
    rng = np.random.default_rng(1)
    fn = 20.0 + rng.normal(0.0, 2.0, n)
    return [(Measurement(DT * (k + 1), float(fn[k]), 0.35 * float(fn[k])),) for k in range(n)]


def summarise(samples: np.ndarray) -> tuple[float, float]:
    return float(np.median(samples)), float(np.percentile(samples, 99))


def bench_policies(cycles: int, repeats: int, overhead: float) -> dict[str, tuple[float, float]]:
    art = artifact_for_bench()
    ms = measurements(cycles)
    cases = {
        "none (interface only)": dict(policy="none"),
        "dmp-l": dict(policy="dmp-l"),
        "dmp-al": dict(policy="dmp-al"),
        "dmp-al + tool offset": dict(policy="dmp-al", tool_offset=(10.0, 150.0)),
    }
    results = {}
    for label, kwargs in cases.items():
        medians, p99s = [], []
        for _ in range(repeats):
            policy = load_policy(art, dt=DT, **kwargs)
            m, p = summarise(time_calls(policy.step, ms, overhead))
            medians.append(m)
            p99s.append(p)
        results[label] = (float(np.median(medians)), float(np.median(p99s)))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    overhead = measured_overhead_ns()
    print(f"\nPolicy.step, {args.cycles} cycles × {args.repeats} runs (median of runs)")
    results = bench_policies(args.cycles, args.repeats, overhead)
    base = results["none (interface only)"][0]
    print(f"{'policy':26s} {'median µs':>10s} {'p99 µs':>10s} {'× none':>8s}")
    for label, (med, p99) in results.items():
        print(f"{label:26s} {med:10.2f} {p99:10.2f} {med / base:8.2f}")
    worst = max(med for label, (med, _) in results.items() if label.startswith("dmp"))
    verdict = "meets" if worst <= TARGET_MEDIAN_US else "MISSES"
    print(
        f"slowest compensator median {worst:.2f} µs: {verdict} the ≤ {TARGET_MEDIAN_US} µs target"
    )

    # The DMP figures (imitation and step against movement_primitives) are bench_dmp.py's;
    # here only the step, to put the compensator beside a whole DMP cycle in one run.
    from bench_dmp import step_timings

    print("\nDMP step, 2 DoF × 20 kernels (benchmarks/bench_dmp.py for the full comparison)")
    timings = step_timings(1000, args.repeats, overhead)
    print(f"{'step':40s} {'median µs':>10s} {'p99 µs':>10s}")
    for label, us in timings.items():
        med, p99 = summarise(us)
        print(f"{label:40s} {med:10.2f} {p99:10.2f}")
    ref = timings.get("movement_primitives DMP.step")
    if ref is not None:
        ref_med = summarise(ref)[0]
        ours = summarise(timings["lfd_deburr DiscreteDMP.step"])[0]
        print(
            f"compensator (dmp-al) / movement_primitives DMP.step: "
            f"{results['dmp-al'][0] / ref_med:.3f}; DiscreteDMP.step / DMP.step: "
            f"{ours / ref_med:.2f}"
        )


if __name__ == "__main__":
    main()
