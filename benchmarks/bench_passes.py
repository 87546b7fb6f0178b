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

from lfd_deburr.control import make_policy
from lfd_deburr.learning import IteratePolicy, error_profile, pass_weights, update_feedforward
from lfd_deburr.learning.passes import write_pass_dataset
from lfd_deburr.sim import IdealCompensator, learning_cell, plane_form_error, run_pass
from lfd_deburr.sim.dataset import write_deflection_dataset
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.sim.scanner import write_csv
from lfd_deburr.training import CompensationModel
from lfd_deburr.training.datasets import read_dataset
from lfd_deburr.training.fitting import train

#: calibration runs: name -> (profile, parameters, seed)
FULL_CALIBRATION = {
    "ramp-750": ("ramped", {"depth": 0.75, "start_depth": 0.0}, 450),
    "straight-450": ("straight", {"depth": 0.45}, 1),
}
SHORT_CALIBRATION = {
    "ramp-300": ("ramped", {"depth": 0.30, "start_depth": 0.0}, 450),
    "straight-300": ("straight", {"depth": 0.30}, 1),
}


def calibrate(cell, runs: dict, folder: Path, length: float) -> list:
    """Machine the calibration runs uncompensated on the fresh tool; their datasets."""
    out = []
    for name, (kind, params, seed) in runs.items():
        profile = make_profile(kind, length=length, **params)
        result = run_pass(profile, None, cell, seed=seed)
        out.append(read_dataset(write_deflection_dataset(result, folder / name, name)))
    return out


def run_series(mode: str, cell, calibration: list, passes: int, length: float, folder: Path):
    """Machine the production part ``passes`` times; one dict of metrics per pass."""
    profile = make_profile("straight", depth=0.45, length=length)
    model = CompensationModel.load(train(calibration))
    feedforward = None
    derived = []
    rows = []
    for k in range(passes):
        cfg = cell.for_pass(k)
        seed = 100 + k
        policy = make_policy("dmp-al", cfg.dt, model=model)
        if mode == "iterate" and feedforward is not None:
            policy = IteratePolicy(policy, feedforward)
        result = run_pass(profile, policy, cfg, seed=seed)
        metrics = plane_form_error(result.scan)
        floor = plane_form_error(run_pass(profile, IdealCompensator(cfg), cfg, seed=seed).scan)
        rows.append({"pass": k + 1, **metrics, "floor_rms": floor["linear_rms"]})
        if mode == "iterate":
            y, e, _ = error_profile(result.scan.points)
            feedforward = update_feedforward(feedforward, y, e, source={"pass": k + 1})
        else:
            log = result.log
            scan_file = write_csv(result.scan, folder / f"scan-{k + 1}.csv")
            columns = {c: getattr(log, c) for c in ("t", "y", "fn", "ft", "dz", "dv", "dx")}
            ds_folder = write_pass_dataset(
                folder / f"pass-{k + 1}",
                columns,
                scan_file,
                f"pass {k + 1}",
                {"pass": k + 1},
                answered=False,
            )
            derived.append(read_dataset(ds_folder))
            weights = pass_weights(len(calibration), len(derived))
            model = CompensationModel.load(train([*calibration, *derived], weights=weights))
    return rows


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
            results[mode] = run_series(mode, cell, calibration, args.passes, args.length, folder)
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
