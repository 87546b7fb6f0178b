"""DiscreteDMP against movement_primitives: imitation RMSE and per-step cost, in one run.

    .venv/bin/python benchmarks/bench_dmp.py [--steps 1000] [--repeats 20]

Three demonstrations of 1 s, 1,001 samples, 2 DoF (units of the demonstration, range ≈ 1):
minimum-jerk rest to rest, an S-curve (minimum jerk plus one sine period across), and a
decaying oscillation (the step response of two underdamped systems, 3 and 2 Hz). Each is
imitated with 20 kernels per DoF by our ``DiscreteDMP`` (least squares on the normalised
mixture; also the LWR fit it replaced, for reference) and by movement_primitives'
``DMP(n_dims=2, n_weights_per_dim=20)`` (``imitate`` + ``open_loop``, its default RK4),
both rolled out at the demonstration's dt, and compared sample by sample (RMSE over both
DoF).

Then the per-call wall time of one step (µs; median and p99 of ``--repeats`` movements of
``--steps`` steps, timed call by call with ``perf_counter_ns``, the timer's own cost
subtracted): our compiled ``DiscreteDMP.step``, its numpy ``step_reference``, and
movement_primitives' ``DMP.step``, with the ratio measured in this run (the machine may be
shared: compare ratios, not absolute figures across runs).

Targets (docs/design.md §8): RMSE ≤ 1.0× the peer's on every demonstration; step median ≤ 1/3 of
the peer's. movement_primitives is optional (``pip install -e '.[bench]'``); without it only
our figures are printed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from bench_compensator import measured_overhead_ns, summarise, time_calls

from lfd_deburr.dmp import DiscreteDMP
from lfd_deburr.dmp.basis import lwr_weights

N_BASIS = 20
N_SAMPLES = 1001


def demonstrations(n: int = N_SAMPLES) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (t (n,) s, Y (n, 2)); the same three as tests/test_dmp.py."""
    t = np.linspace(0.0, 1.0, n)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5

    def settling(decay: float, omega: float) -> np.ndarray:
        return 1.0 - np.exp(-decay * t) * (np.cos(omega * t) + decay / omega * np.sin(omega * t))

    return {
        "minimum-jerk rest-to-rest": (t, np.c_[s, -0.5 * s]),
        "S-curve": (t, np.c_[s, 0.4 * s + 0.25 * np.sin(2 * np.pi * s)]),
        "decaying oscillation": (
            t,
            np.c_[settling(5.0, 6 * np.pi), -0.5 * settling(6.0, 4 * np.pi)],
        ),
    }


def rmse(Y_hat: np.ndarray, Y: np.ndarray) -> float:
    n = min(len(Y_hat), len(Y))
    return float(np.sqrt(np.mean((Y_hat[:n] - Y[:n]) ** 2)))


def ours(t: np.ndarray, Y: np.ndarray, lwr: bool = False) -> float:
    dmp = DiscreteDMP(n_dims=Y.shape[1], n_basis=N_BASIS).fit(t, Y)
    if lwr:  # the former fit, on the former (narrow, overlap 0.1) kernels it was tuned for
        dmp = DiscreteDMP(n_dims=Y.shape[1], n_basis=N_BASIS, overlap=0.1).fit(t, Y)
        f_target, _ = dmp.system.forcing_target(t, Y, dmp.goal, dmp.tau)
        x = dmp.canonical.phase(t, dmp.tau)
        dmp.weights = lwr_weights(dmp.basis(x), x[:, None] * (dmp.goal - dmp.start), f_target)
    _, Y_hat = dmp.rollout(dt=float(t[1] - t[0]))
    return rmse(Y_hat, Y)


def peer_class():
    try:
        from movement_primitives.dmp import DMP
    except ImportError:
        print(
            "movement_primitives not installed: pip install -e '.[bench]' to compare",
            file=sys.stderr,
        )
        return None
    return DMP


def peer(DMP, t: np.ndarray, Y: np.ndarray) -> float:
    ref = DMP(
        n_dims=Y.shape[1],
        execution_time=float(t[-1] - t[0]),
        dt=float(t[1] - t[0]),
        n_weights_per_dim=N_BASIS,
    )
    ref.imitate(t, Y)
    _, Y_hat = ref.open_loop()
    return rmse(Y_hat, Y)


def step_timings(steps: int, repeats: int, overhead: float) -> dict[str, np.ndarray]:
    """label -> per-step µs: ours compiled, ours reference, the peer (if installed)."""
    t, Y = demonstrations()["S-curve"]
    dt = float(t[1] - t[0])
    dmp = DiscreteDMP(n_dims=2, n_basis=N_BASIS).fit(t, Y)
    out = {}
    for label, call in (
        ("lfd_deburr DiscreteDMP.step", dmp.step),
        ("lfd_deburr DiscreteDMP.step_reference", dmp.step_reference),
    ):
        runs = []
        for _ in range(repeats):
            dmp.reset()
            runs.append(time_calls(call, [(dt,)] * steps, overhead))
        out[label] = np.concatenate(runs)
    DMP = peer_class()
    if DMP is None:
        return out
    ref = DMP(n_dims=2, execution_time=1.0, dt=dt, n_weights_per_dim=N_BASIS)
    ref.imitate(t, Y)
    state = [None, None]

    def peer_step():
        state[0], state[1] = ref.step(state[0], state[1])

    runs = []
    for _ in range(repeats):
        ref.reset()
        state[:] = Y[0].copy(), np.zeros(2)
        runs.append(time_calls(peer_step, [()] * steps, overhead))
    out["movement_primitives DMP.step"] = np.concatenate(runs)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    overhead = measured_overhead_ns()
    DMP = peer_class()

    print(
        f"\nImitation RMSE, {N_SAMPLES} samples × 2 DoF × {N_BASIS} kernels, rollout at the "
        "demonstration's dt"
    )
    print(f"{'demonstration':28s} {'ours':>10s} {'ours LWR':>10s} {'peer':>10s} {'ours/peer':>10s}")
    worst = 0.0
    for name, (t, Y) in demonstrations().items():
        a, b = ours(t, Y), ours(t, Y, lwr=True)
        if DMP is None:
            print(f"{name:28s} {a:10.2e} {b:10.2e} {'-':>10s} {'-':>10s}")
            continue
        p = peer(DMP, t, Y)
        worst = max(worst, a / p)
        print(f"{name:28s} {a:10.2e} {b:10.2e} {p:10.2e} {a / p:10.2f}")
    if DMP is not None:
        verdict = "meets" if worst <= 1.0 else "MISSES"
        print(f"worst ours/peer {worst:.2f}: {verdict} the ≤ 1.0 target")

    print(f"\nstep, 2 DoF × {N_BASIS} kernels, {args.repeats} movements × {args.steps} steps")
    timings = step_timings(args.steps, args.repeats, overhead)
    print(f"{'step':40s} {'median µs':>10s} {'p99 µs':>10s}")
    for label, us in timings.items():
        med, p99 = summarise(us)
        print(f"{label:40s} {med:10.2f} {p99:10.2f}")
    peer_us = timings.get("movement_primitives DMP.step")
    if peer_us is not None:
        ratio = summarise(timings["lfd_deburr DiscreteDMP.step"])[0] / summarise(peer_us)[0]
        verdict = "meets" if ratio <= 1.0 / 3.0 else "MISSES"
        print(f"median ratio DiscreteDMP.step / DMP.step {ratio:.3f}: {verdict} the ≤ 1/3 target")


if __name__ == "__main__":
    main()
