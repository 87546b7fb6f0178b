"""``lfd-deburr demo`` (interim): the library's pieces on the simulated cell, in-process.

The end-to-end demo (service, uploads over HTTP, WebSocket sessions, batch report) replaces
this once it lands (issue 7). Until then this shows, in a few seconds:

1. a discrete DMP learning an approach motion and generalising it to a new goal;
2. the standard process (no correction) on the straight 450 µm profile, against the
   thesis's Table 7.2;
3. DMP-L and DMP-AL compensators driven by a deflection/deviation model fitted on a
   simulated ramp calibration run (the simulator's force log and its true tool deflection,
   standing in for the scan-based training pipeline), closing the loop in the simulator.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from lfd_deburr.control import make_policy
from lfd_deburr.dmp import DiscreteDMP
from lfd_deburr.force_models import RBFForceModel
from lfd_deburr.sim import SimConfig, plane_form_error, ramped, run_pass, straight
from lfd_deburr.training import CompensationModel, build_artifact

__all__ = ["run_demo"]


def _dmp_example(console: Console) -> None:
    t = np.linspace(0.0, 2.0, 501)
    s = t / t[-1]
    approach = np.c_[40.0 * (10 * s**3 - 15 * s**4 + 6 * s**5),  # y: 0 → 40 mm
                     5.0 - 5.0 * s**2 + 1.5 * np.sin(np.pi * s)]  # z: 5 mm → surface
    dmp = DiscreteDMP(n_dims=2, n_basis=20).fit(t, approach)
    _, rebuilt = dmp.rollout(dt=0.004)
    rmse = np.sqrt(np.mean((rebuilt - approach) ** 2, axis=0))
    _, moved = dmp.rollout(dt=0.004, goal=[30.0, -0.2], duration=1.5)
    console.print(f"[bold]1. DMP[/] learned a 2-DoF approach (20 kernels): RMSE y {rmse[0]:.3f} mm, "
                  f"z {rmse[1]:.3f} mm; new goal (30, −0.2) mm in 1.5 s reached at "
                  f"({moved[-1, 0]:.2f}, {moved[-1, 1]:.2f}) mm")


def run_demo(out: Path | None = None, seed: int = 0, console: Console | None = None) -> dict:
    """Run the interim demo; return the closed-loop figures per process.

    Parameters
    ----------
    out : Path, optional
        Folder for ``demo.json`` (figures per process).
    seed : int
        Simulator seed.
    """
    console = console or Console()
    _dmp_example(console)

    cfg = SimConfig()
    with console.status("simulating a ramp calibration run …"):
        calib = run_pass(ramped(0.60), config=cfg, seed=seed + 1, scan=False)
    log = calib.log
    contact = log.fn > 1.0
    X = log.fn[contact, None]
    deflection = RBFForceModel().fit(X, log.deflection[contact])
    deviation = RBFForceModel().fit(X, log.deviation[contact])
    model = CompensationModel.load(build_artifact(deflection, 0.02, deviation, 0.02))
    console.print(f"[bold]2. Model[/] fitted on {contact.sum()} cycles of a ramp run "
                  f"(Fn {X.min():.1f}–{X.max():.1f} N): δ̂(20 N) = "
                  f"{deflection.predict([[20.0]])[0]:.4f} mm, θ̂(20 N) = "
                  f"{deviation.predict([[20.0]])[0]:.3f}°")

    results = {}
    table = Table(title="3. Straight 450 µm, closed loop in the simulator")
    for col in ("process", "mean linear (mm)", "RMS (mm)", "mean angle (°)", "mean Fn (N)"):
        table.add_column(col, justify="right")
    table.add_row("thesis SGP", "0.0701", "", "0.2005", "")
    for name in ("none", "dmp-l", "dmp-al"):
        policy = make_policy(name, dt=cfg.dt, model=model if name != "none" else None)
        with console.status(f"machining with {name} …"):
            res = run_pass(straight(0.45), policy=policy, config=cfg, seed=seed)
        fe = plane_form_error(res.scan)
        fn = float(res.log.fn[res.on_material()].mean())
        results[name] = {**fe, "mean_fn": fn}
        table.add_row(name, f"{fe['linear_mean']:.4f}", f"{fe['linear_rms']:.4f}",
                      f"{fe['angle_mean']:.4f}", f"{fn:.2f}")
    console.print(table)
    if out is not None:
        import json

        out.mkdir(parents=True, exist_ok=True)
        (out / "demo.json").write_text(json.dumps(results, indent=2))
        console.print(f"figures written to {out / 'demo.json'}")
    return results
