"""Learning across passes in the simulated learning cell (docs/design.md §10), in-process.

    .venv/bin/python benchmarks/bench_passes.py [--passes 5] [--length 40]

The cell (:func:`lfd_deburr.sim.learning_cell`, not the default): the robot's stiffness
varies ±15 % along y, a fixture in series, the tool wears 3 % in k_c per pass. The same
workpiece (straight, 450 µm) is machined N times under DMP-AL, each pass on its own noise
seed, in four series:

- ``iterate, defaults`` (the issue's "Done when"): a model from calibration runs that stop
  short of the production force (ramp to 0.30 mm, straight 0.30 mm: Fn ≤ ≈ 18 N against
  ≈ 25 N in production), no setting changed: the session continues above the model's range
  at a bounded slope (``beyond_range`` ``slope``, an iterate session's default), the scan of
  each pass updates u(y) and the tilt u_v(y) (L = 0.5), which the next pass adds;
- ``iterate, hold``: the same with ``beyond_range: "hold"`` (the default before), the
  baseline of the ratio;
- ``iterate, full calibration``: calibration runs that cover the production force;
- ``refine``: the short calibration; after each pass the model is retrained on the
  calibration runs plus every pass so far (newest weighted highest) — on this cell the
  safe refine refuses the passes (force and deflection anticorrelated along them), so the
  parent runs on (docs/design.md §10).

The noise floor of each pass is the ideal compensator (knows K_z(y)) on the same cell, seed
and wear. Prints one row per pass (mean, RMS, angle, floor, share of cycles above the
model's force range) and the bars of the issue for ``iterate, defaults``: after 3 passes
RMS ≤ 1.15× the floor (pass 4; pass 3 printed too) and ≤ 0.7× pass 1, no pass more than
10 % worse than the one before; and its RMS against the baseline's, pass by pass.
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

SERIES = {
    # name: (mode, calibration runs, beyond_range: None = what a session does by default)
    "iterate, defaults": ("iterate", SHORT_CALIBRATION, None),
    "iterate, hold": ("iterate", SHORT_CALIBRATION, "hold"),
    "iterate, full calibration": ("iterate", FULL_CALIBRATION, None),
    "refine": ("refine", SHORT_CALIBRATION, None),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=5)
    parser.add_argument("--length", type=float, default=40.0)
    args = parser.parse_args()
    if args.passes < 4:
        parser.error("--passes must be >= 4 (the bars are about pass 4)")
    cell = learning_cell()
    start = time.perf_counter()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for i, (name, (mode, runs, rule)) in enumerate(SERIES.items()):
            folder = tmp / f"series-{i}"
            calibration = calibrate(cell, runs, folder, args.length)
            profile = make_profile("straight", depth=0.45, length=args.length)
            results[name] = run_series(
                mode, cell, calibration, args.passes, profile, folder, beyond_range=rule
            )
    print(f"learning cell, straight 450 µm × {args.length:g} mm, DMP-AL; ", end="")
    print(f"{time.perf_counter() - start:.0f} s")
    print()
    print(
        "| series | pass | mean (mm) | RMS (mm) | angle mean (°) | floor RMS (mm) | RMS/floor "
        "| beyond range |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, rows in results.items():
        for r in rows:
            print(
                f"| {name} | {r['pass']} | {r['linear_mean']:.4f} | {r['linear_rms']:.4f} | "
                f"{r['angle_mean']:.4f} | {r['floor_rms']:.4f} | "
                f"{r['linear_rms'] / r['floor_rms']:.2f} | {r['beyond_share']:.0%} |"
            )
    it = results["iterate, defaults"]
    rms = np.array([r["linear_rms"] for r in it])
    floor = np.array([r["floor_rms"] for r in it])
    base = np.array([r["linear_rms"] for r in results["iterate, hold"]])
    print()
    print("iterate, defaults against the targets:")
    print(f"- pass 3 RMS / floor {rms[2] / floor[2]:.2f} (printed; the bar is pass 4)")
    step = rms[1:] / rms[:-1]
    checks = [
        (f"pass 4 RMS / floor {rms[3] / floor[3]:.2f} <= 1.15", rms[3] <= 1.15 * floor[3]),
        (f"pass 4 RMS / pass 1 {rms[3] / rms[0]:.2f} <= 0.7", rms[3] <= 0.7 * rms[0]),
        (
            f"worst pass / the one before {step.max():.2f} <= 1.10 (over {rms.size} passes)",
            bool((step <= 1.10).all()),
        ),
    ]
    for text, ok in checks:
        print(f"- {'met' if ok else 'MISSED'}: {text}")
    print(
        "- RMS against the baseline (iterate, hold), pass by pass: "
        + " ".join(f"{a / b:.2f}" for a, b in zip(rms, base))
    )
    rf = results["refine"]
    verdict = rf[0].get("refine") or ""
    print(
        f"- refine: pass 2 RMS / pass 1 {rf[1]['linear_rms'] / rf[0]['linear_rms']:.2f}; "
        f"the refit after pass 1: {verdict[:160]}"
    )


if __name__ == "__main__":
    main()
