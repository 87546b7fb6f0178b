"""Benchmark: per-cycle latency of the skill policy in-process (target median ≤ 20 µs).

Baselines in the same run: ``DiscreteDMP.step_reference`` (2 DoF, the same 60 kernels), the
numpy step the skill's closure is specialised from, ``DiscreteDMP.step`` (its compiled
closure), and the skill's reference step
``SkillDMP.step`` (numpy + the network's predict).

    .venv/bin/python benchmarks/bench_skills.py [--cycles 20000]
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from lfd_deburr.dmp import DiscreteDMP
from lfd_deburr.sim.demonstrator import demonstration_set
from lfd_deburr.skills import SkillDMP


def latencies(step, cycles: int) -> np.ndarray:
    """µs per call of ``step(k)``."""
    out = np.empty(cycles)
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for k in range(cycles):
            t0 = clock()
            step(k)
            out[k] = clock() - t0
    finally:
        gc.enable()
    return out / 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=20000)
    args = parser.parse_args()
    demos = demonstration_set(4, seed=1)
    skill = SkillDMP({"n_hidden": 8, "mlp_alpha": 1.0}).fit(demos)
    d = demos[0]
    dt = 0.004
    fn = np.interp(np.arange(args.cycles) * dt % d.duration, d.t, d.fn).tolist()
    ft = np.interp(np.arange(args.cycles) * dt % d.duration, d.t, d.ft).tolist()

    policy = skill.policy(dt)
    skill_us = latencies(lambda k: policy.step((k + 1) * dt, fn[k], ft[k]), args.cycles)

    dmp = DiscreteDMP(n_dims=2, n_basis=skill.config.n_basis).fit(d.t, np.c_[d.dc, d.p])
    dmp.reset()
    dmp_us = latencies(lambda k: dmp.step(dt), args.cycles)
    dmp.reset()
    dmp_ref_us = latencies(lambda k: dmp.step_reference(dt), min(args.cycles, 3000))

    skill.reset()
    n_ref = min(args.cycles, 3000)
    ref_us = latencies(lambda k: skill.step(dt, fn[k], ft[k]), n_ref)

    print(f"{'step':38s} {'median µs':>10s} {'p99 µs':>10s}")
    for label, us in (
        ("SkillPolicy.step (compiled)", skill_us),
        ("DiscreteDMP.step (compiled, 2 DoF)", dmp_us),
        ("DiscreteDMP.step_reference (numpy)", dmp_ref_us),
        ("SkillDMP.step (reference, numpy+MLP)", ref_us),
    ):
        print(f"{label:38s} {np.median(us):10.2f} {np.percentile(us, 99):10.2f}")
    verdict = "OK" if np.median(skill_us) <= 20.0 else "ABOVE TARGET"
    print(f"target median ≤ 20 µs: {verdict}")


if __name__ == "__main__":
    main()
