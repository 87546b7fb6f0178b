"""The method's quality in the simulated cell, in-process, over several seeds (docs/design.md §8).

    .venv/bin/python benchmarks/closed_loop.py [--seeds 3] [--length 40] [--linear]

Trains a model from the committed calibration samples (``data/samples/ramp-450`` and
``straight-450``) with the training pipeline, then machines the five workpieces of thesis
ch. 7 with every process — SGP, DMP-L, DMP-AL and the baselines — plus the ideal
compensator (knows the plant: the noise floor), and prints mean ± spread over seeds of each
metric beside the thesis's figures, and the bars of docs/design.md §8:

- DMP-L cuts the mean linear error ≥ 80 % vs SGP on every workpiece;
- DMP-AL cuts the mean angular error ≥ 60 % vs DMP-L;
- DMP-AL's linear RMS within 1.3× the noise floor (the ideal compensator's RMS).

The default cell's deflection law is ``lfd_deburr.sim.config.THESIS_SGP_FIT`` (backlash:
every SGP row within 20 % of the thesis). ``--linear`` runs the former default instead, a
linear cell (K_z = 290 N/mm, no backlash) that matches only straight 450 µm, and trains on
calibration runs machined in that cell (the standard set's ``ramp-450`` and
``straight-450``, same seeds) instead of the committed samples.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from lfd_deburr.control import CompensationModel, make_policy
from lfd_deburr.datasets import read_dataset
from lfd_deburr.reports.thesis import thesis_figures
from lfd_deburr.sim import IdealCompensator, SimConfig, make_profile, run_pass
from lfd_deburr.sim.dataset import STANDARD_SET, write_deflection_dataset
from lfd_deburr.sim.experiment import (
    PROCESSES,
    WORKPIECES,
    baseline_params,
    baseline_setpoints,
    run_experiment,
    setpoint_note,
    summarise_runs,
)
from lfd_deburr.training.fitting import train

SAMPLES = Path(__file__).resolve().parent.parent / "data" / "samples"


def _calibration_run(name: str, cfg: SimConfig, folder: Path) -> Path:
    """Machine the standard set's ``name`` without compensation in ``cfg``'s cell."""
    kind, params, seed = STANDARD_SET[name]
    result = run_pass(make_profile(kind, **params), make_policy("none", cfg.dt), cfg, seed=seed)
    return write_deflection_dataset(result, folder / name, name, {}, 10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--length", type=float, default=None, help="workpiece length (mm)")
    parser.add_argument(
        "--linear", action="store_true", help="the linear cell (K_z = 290 N/mm, no backlash)"
    )
    args = parser.parse_args()
    console = Console()

    start = time.perf_counter()
    cfg = SimConfig(stiffness=290.0, backlash=0.0) if args.linear else SimConfig()
    with tempfile.TemporaryDirectory() as tmp:
        folders = [SAMPLES / name for name in ("ramp-450", "straight-450")]
        if args.linear:
            folders = [
                _calibration_run(name, cfg, Path(tmp)) for name in ("ramp-450", "straight-450")
            ]
        datasets = [read_dataset(folder) for folder in folders]
        artifact = train(datasets)
        model = CompensationModel.load(artifact)
    console.print(f"trained on {[d.name for d in datasets]} in {time.perf_counter() - start:.1f} s")
    # the force-holding baselines' setpoint per workpiece: the demo's rule, F_ref = k_c · h0
    k_c = artifact["metrics"]["loop_gain"]["k_c_n_per_mm"]
    setpoints = baseline_setpoints(k_c, WORKPIECES)
    console.print(setpoint_note(k_c, setpoints, make_policy("switching").force_ref))

    def policy_for(process: str, setpoint: float):
        if process == "ideal":
            return IdealCompensator(cfg, cfg.dt)
        dmp = model if process.startswith("dmp") else None
        return make_policy(process, cfg.dt, model=dmp, **baseline_params(process, setpoint))

    labels = {**PROCESSES, "ideal": "Ideal"}
    processes = [*labels]
    seeds = range(100, 100 + args.seeds)
    start = time.perf_counter()
    records = []
    for name in WORKPIECES:
        records += run_experiment(
            lambda process, _f=setpoints[name]: policy_for(process, _f),
            [name],
            processes,
            cfg,
            seeds,
            args.length,
            labels=labels,
        )
    console.print(f"{len(records)} passes in {time.perf_counter() - start:.1f} s")
    stats = summarise_runs(records)

    def cell(key, metric):
        mean, spread = stats[key][metric]
        return f"{mean:.4f} ± {spread:.4f}"

    failures = []
    for name in WORKPIECES:
        table = Table(title=f"{name}: mean ± std over {args.seeds} seeds (thesis in brackets)")
        table.add_column("process")
        for col in ("linear MEAN (mm)", "linear RMS (mm)", "angular MEAN (°)", "mean Fn (N)"):
            table.add_column(col, justify="right")
        for process in processes:
            label = labels[process]
            ref = thesis_figures(name, label) or {}
            row = [label]
            for metric, (group, stat) in (
                ("linear_mean", ("linear", "mean")),
                ("linear_rms", ("linear", "rms")),
                ("angle_mean", ("angular", "mean")),
            ):
                theirs = ref.get(group, {}).get(stat)
                row.append(
                    cell((name, process), metric)
                    + (f" [{theirs:.4f}]" if theirs is not None else "")
                )
            row.append(f"{stats[(name, process)]['mean_fn'][0]:.2f}")
            table.add_row(*row)
        console.print(table)
        sgp = abs(stats[(name, "none")]["linear_mean"][0])
        dmp_l = stats[(name, "dmp-l")]
        dmp_al = stats[(name, "dmp-al")]
        floor = stats[(name, "ideal")]["linear_rms"][0]
        cut_l = 100 * (1 - abs(dmp_l["linear_mean"][0]) / sgp)
        cut_al = 100 * (1 - abs(dmp_al["angle_mean"][0]) / abs(dmp_l["angle_mean"][0]))
        rms_ratio = dmp_al["linear_rms"][0] / floor
        console.print(
            f"  DMP-L vs SGP mean linear error: −{cut_l:.1f} % (bar 80 %); "
            f"DMP-AL vs DMP-L mean angle: −{cut_al:.1f} % (bar 60 %); "
            f"DMP-AL RMS / floor {rms_ratio:.2f} (bar 1.3)"
        )
        failures += [
            f"{name}: {what}"
            for what, ok in (
                ("DMP-L linear", cut_l >= 80),
                ("DMP-AL angle", cut_al >= 60),
                ("RMS floor", rms_ratio <= 1.3),
            )
            if not ok
        ]
    console.print("all docs/design.md §8 bars met" if not failures else f"bars missed: {failures}")


if __name__ == "__main__":
    main()
