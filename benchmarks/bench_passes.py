"""Learning across passes in the simulated learning cell (docs/design.md §10), in-process.

    .venv/bin/python benchmarks/bench_passes.py [--passes 5] [--length 40]

The cell (:func:`lfd_deburr.sim.learning_cell`, not the default): the robot's stiffness
varies ±15 % along y, a fixture in series, the tool wears 3 % in k_c per pass. The same
workpiece (straight, 450 µm) is machined N times under DMP-AL, each pass on its own noise
seed, in two series:

- ``iterate``: a model from calibration runs that cover the production force; after each
  pass its scan updates the feedforward u(y) (u_{k+1} = Q[u_k − L e_k], L = 0.5), which the
  next pass adds to dz;
- ``refine``: a model from calibration runs that stop short of the production force
  (ramp to 0.30 mm, straight 0.30 mm: Fn ≤ ≈ 18 N against ≈ 25 N in production); after each
  pass the model is retrained on the calibration runs plus every pass so far (newest
  weighted highest).

The noise floor of each pass is the ideal compensator (knows K_z(y)) on the same cell, seed
and wear. Prints one row per pass (mean, RMS, angle, floor) and the bars of the issue: after 3
passes with iterate RMS ≤ 1.15× floor and ≤ 0.7× pass 1; RMS non-increasing in ≥ 4 of 5
steps; refine improves pass 2 over pass 1.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from lfd_deburr.learning.series import (
    FULL_CALIBRATION,
    SHORT_CALIBRATION,
    calibrate,
    run_series,
)
from lfd_deburr.sim import learning_cell
from lfd_deburr.sim.profiles import make_profile


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=6)
    parser.add_argument("--length", type=float, default=40.0)
    args = parser.parse_args()
    cell = learning_cell()
    start = time.perf_counter()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for mode, runs in (("iterate", FULL_CALIBRATION), ("refine", SHORT_CALIBRATION)):
            folder = tmp / mode
            calibration = calibrate(cell, runs, folder, args.length)
            profile = make_profile("straight", depth=0.45, length=args.length)
            results[mode] = run_series(mode, cell, calibration, args.passes, profile, folder)
    print(f"learning cell, straight 450 µm × {args.length:g} mm, DMP-AL; ", end="")
    print(f"{time.perf_counter() - start:.0f} s")
    print()
    print("| series | pass | mean (mm) | RMS (mm) | angle mean (°) | floor RMS (mm) | RMS/floor |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for mode, rows in results.items():
        for r in rows:
            print(
                f"| {mode} | {r['pass']} | {r['linear_mean']:.4f} | {r['linear_rms']:.4f} | "
                f"{r['angle_mean']:.4f} | {r['floor_rms']:.4f} | "
                f"{r['linear_rms'] / r['floor_rms']:.2f} |"
            )
    it = results["iterate"]
    rms = np.array([r["linear_rms"] for r in it])
    print()
    checks = []
    if len(it) >= 4:
        after3 = it[3]
        checks.append(
            (
                "iterate: pass 4 (after 3 learning passes) RMS <= 1.15x floor",
                after3["linear_rms"] <= 1.15 * after3["floor_rms"],
            )
        )
        checks.append(("iterate: pass 4 RMS <= 0.7x pass 1", after3["linear_rms"] <= 0.7 * rms[0]))
    steps = np.diff(rms) <= 0
    checks.append(
        (
            f"iterate: RMS non-increasing in {int(steps.sum())} of {steps.size} steps (>= 4)",
            steps.sum() >= min(4, steps.size),
        )
    )
    rf = results["refine"]
    checks.append(("refine: pass 2 RMS < pass 1", rf[1]["linear_rms"] < rf[0]["linear_rms"]))
    for text, ok in checks:
        print(f"- {'met' if ok else 'MISSED'}: {text}")


if __name__ == "__main__":
    main()
