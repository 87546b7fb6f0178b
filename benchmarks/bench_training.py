"""Wall time of training (docs/design.md §8: three datasets of 200,000 points / 10,000 force samples ≤ 10 s).

    .venv/bin/python benchmarks/bench_training.py [--repeats 3] [--estimator auto]

Three deflection datasets are simulated once (not timed): a calibration ramp to 0.6 mm, a
straight 0.45 mm and a sinusoidal 0.40 mm pass of 40 mm, scanned densely (lines every
0.05 mm, points every 0.032 mm: 801 × 251 ≈ 201,000 points) with the log thinned to every
second cycle (10,251 force samples). Then :func:`lfd_deburr.training.train` runs on the
folders ``--repeats`` times and the median seconds of each stage are printed: read
(validation, PLY and CSV parsing, hashing), align (form error δ(y), θ(y), force bins),
fit z, fit v (grouped-CV model selection), τ replay, total. Open3D is imported before the
first repeat, so its one-time import cost (~1.5 s) is not in the figures.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from lfd_deburr.datasets import read_dataset
from lfd_deburr.sim import SimConfig, make_profile, run_pass
from lfd_deburr.sim.dataset import write_deflection_dataset
from lfd_deburr.training.fitting import TrainConfig, train

TARGET_S = 10.0
RUNS = {
    "ramp": ("ramped", {"depth": 0.60, "start_depth": 0.0}, 1),
    "straight": ("straight", {"depth": 0.45}, 2),
    "sinusoidal": ("sinusoidal", {"depth": 0.40}, 3),
}


def make_datasets(root: Path) -> list[Path]:
    """Simulate and write the three benchmark datasets under ``root``."""
    config = SimConfig(scan_line_spacing=0.05, scan_point_spacing=0.032)
    out = []
    for name, (profile, params, seed) in RUNS.items():
        result = run_pass(make_profile(profile, **params), config=config, seed=seed)
        out.append(write_deflection_dataset(result, root / name, name, log_every=2))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--estimator", default="auto")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        folders = make_datasets(Path(tmp))
        sizes = [read_dataset(f).summary() for f in folders]  # also imports Open3D
        print(
            f"datasets simulated in {time.perf_counter() - t0:.1f} s: "
            + ", ".join(
                f"{s['name']} {s['n_scan_points']:,} points / {s['n_force_samples']:,} samples"
                for s in sizes
            )
        )
        stages = ("read", "align", "fit deflection", "fit deviation", "tau", "total")
        runs = {k: [] for k in stages}
        for i in range(args.repeats):
            timings: dict = {}
            art = train(folders, TrainConfig(estimator=args.estimator), timings=timings)
            for k in stages:
                runs[k].append(timings[k])
            print(f"  repeat {i + 1}: total {timings['total']:.2f} s")
        print(f"\ntraining, median of {args.repeats} (s), estimator={args.estimator}:")
        labels = {
            "read": "read",
            "align": "align",
            "fit deflection": "fit z",
            "fit deviation": "fit v",
            "tau": "τ replay",
            "total": "total",
        }
        for k in stages:
            print(f"  {labels[k]:<10} {statistics.median(runs[k]):7.2f}")
        total = statistics.median(runs["total"])
        m = art["metrics"]
        print(
            f"\nchosen: z {m['deflection']['estimator']} {m['deflection']['params']}, "
            f"v {m['deviation']['estimator']} {m['deviation']['params']}, "
            f"τ_z {art['deflection']['tau']:.3g} s, τ_v {art['deviation']['tau']:.3g} s, "
            f"{art['training']['n_pairs']} pairs"
        )
        print(
            f"target: total ≤ {TARGET_S:.0f} s -> {'PASS' if total <= TARGET_S else 'FAIL'} "
            f"({total:.2f} s)"
        )


if __name__ == "__main__":
    main()
