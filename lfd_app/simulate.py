"""``lfd-deburr simulate``: machine a profile in the simulated cell, write a deflection dataset.

lfd-deburr simulate --profile straight --depth 0.45 --out runs/straight-450
lfd-deburr simulate --profile ramped --policy pid --seed 7 --out runs/ramped-pid
lfd-deburr simulate --calibration-set --out data/samples --log-every 10
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from lfd_deburr.errors import InputError

__all__ = ["simulate", "parse_assignments", "make_sim_policy"]


def parse_assignments(items: list[str], field: str) -> dict:
    """``["feed=0.5", "n_x=41"]`` → ``{"feed": 0.5, "n_x": 41}`` (values parsed as JSON).

    Raises
    ------
    InputError
        An item without ``=`` or with a value that is not a JSON number/bool/string.
    """
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(field, f"expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value  # a bare word: keep it as a string
    return out


def make_sim_policy(name: str, dt: float, config, params: dict):
    """The policy a simulation runs: ``"none"``, a baseline or force-control law's name
    (``pid``, ``parallel-inner``, ...), or ``"ideal"``.

    ``"ideal"`` is :class:`~lfd_deburr.sim.oracle.IdealCompensator` built from the
    simulator's own config (it knows the true deflection law).
    """
    from lfd_deburr.control.base import NullPolicy
    from lfd_deburr.control.baselines import BASELINES
    from lfd_deburr.control.factory import refused_reason
    from lfd_deburr.control.force_control import FORCE_CONTROL
    from lfd_deburr.sim.oracle import IdealCompensator

    laws = {**BASELINES, **FORCE_CONTROL}

    if name == "none":
        if params:
            raise InputError("param", "policy 'none' takes no parameters")
        return NullPolicy(dt)
    if name == "ideal":
        return IdealCompensator(config, dt=dt, **params)
    refused = refused_reason(name)
    if refused is not None:
        raise InputError("policy", refused)
    if name not in laws:
        raise InputError(
            "policy",
            f"unknown policy {name!r}; choose none, ideal or one of {', '.join(laws)}",
        )
    try:
        return laws[name](dt=dt, **params)
    except TypeError as exc:
        raise InputError("param", f"bad parameters for {name!r}: {exc}") from None


def _run_one(
    name: str,
    profile_name: str,
    profile_params: dict,
    policy_name: str,
    policy_params: dict,
    config,
    seed: int,
    out: Path,
    log_every: int,
    pre_scan: bool,
    progress,
    task,
) -> dict:
    from lfd_deburr.sim.dataset import write_deflection_dataset
    from lfd_deburr.sim.profiles import make_profile
    from lfd_deburr.sim.runner import run_pass
    from lfd_deburr.sim.scanner import plane_form_error

    profile = make_profile(profile_name, **profile_params)
    policy = make_sim_policy(policy_name, config.dt, config, policy_params)
    progress.update(task, description=f"{name}", completed=0, total=config.n_cycles(profile.length))

    def report(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    result = run_pass(profile, policy, config, seed=seed, pre_scan=pre_scan, progress=report)
    params = policy.get_params() if hasattr(policy, "get_params") else {}
    write_deflection_dataset(result, out, name, params, log_every)
    metrics = plane_form_error(result.scan)
    on = result.on_material()
    return {"name": name, "folder": str(out), "mean_fn": float(result.log.fn[on].mean()), **metrics}


#: `simulate`'s longer option declarations, named so the command's signature reads at once
_SIMULATE_PROFILE = typer.Option(
    "straight",
    help="straight, ramped, trapezoidal, sinusoidal, random_burrs, large_upsets or scallops.",
)
_SIMULATE_DEPTH = typer.Option(
    None,
    help="Profile depth h0 (mm); the profile's default when omitted (0.45; 0.40 sinusoidal).",
)
_SIMULATE_PROFILE_PARAM = typer.Option(
    [], "--profile-param", help="More profile parameters, KEY=VALUE (e.g. period=10)."
)
_SIMULATE_POLICY = typer.Option(
    "none",
    help="none (standard process), pid, adrc, switching, admittance, a force-control "
    "law (impedance, hybrid-impedance, mpo-impedance, stiffness, parallel, "
    "force-inner-velocity, force-inner-position, parallel-inner), or ideal (knows the "
    "true deflection).",
)
_SIMULATE_POLICY_PARAM = typer.Option(
    [], "--policy-param", help="Policy gains, KEY=VALUE (e.g. force_ref=20)."
)
_SIMULATE_PARAM = typer.Option(
    [],
    "--param",
    help="Simulator parameters, KEY=VALUE (any SimConfig field, e.g. stiffness=250).",
)
_SIMULATE_OUT = typer.Option(
    ...,
    help="Output folder (the dataset; with --calibration-set, the parent of one folder per run).",
)
_SIMULATE_CALIBRATION_SET = typer.Option(
    False,
    "--calibration-set",
    help="Write the "
    "standard sample set (ramp-450, straight-450, "
    "ramped-450, trapezoidal-450, sinusoidal-400).",
)
_SIMULATE_CALIBRATION = typer.Option(
    None,
    help="The calibration profile (calibration.toml, TOML): the "
    "simulated cell takes its tool offset and scan line "
    "spacing (--param still overrides).",
)


def simulate(
    profile: str = _SIMULATE_PROFILE,
    depth: float = _SIMULATE_DEPTH,
    length: float = typer.Option(None, help="Workpiece length along the feed (mm)."),
    width: float = typer.Option(None, help="Width of cut (mm)."),
    profile_param: list[str] = _SIMULATE_PROFILE_PARAM,
    policy: str = _SIMULATE_POLICY,
    policy_param: list[str] = _SIMULATE_POLICY_PARAM,
    param: list[str] = _SIMULATE_PARAM,
    seed: int = typer.Option(0, help="Seed of the force noise and the scanner."),
    out: Path = _SIMULATE_OUT,
    name: str = typer.Option(None, help="Dataset name (default: the folder's name)."),
    log_every: int = typer.Option(1, help="Write one control cycle in N to forces.csv."),
    pre_scan: bool = typer.Option(False, help="Also scan before machining (pre_scan.ply)."),
    calibration_set: bool = _SIMULATE_CALIBRATION_SET,
    calibration: Path = _SIMULATE_CALIBRATION,
) -> None:
    """Machine a profile in the simulated cell and write a deflection dataset folder."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from lfd_deburr.sim.config import SimConfig
    from lfd_deburr.sim.dataset import STANDARD_SET

    console = Console(stderr=True)
    try:
        overrides = parse_assignments(param, "param")
        if calibration is not None:
            # App layer only: the library proper never imports the calibration package.
            from calibration.profile import load_profile
            from calibration.sim import sim_config_from_profile

            config = sim_config_from_profile(load_profile(calibration)).replace(**overrides)
        else:
            config = SimConfig.from_dict(overrides)
        policy_params = parse_assignments(policy_param, "policy_param")
        if log_every < 1:
            raise InputError("log_every", f"must be >= 1, got {log_every}")
        runs = []
        if calibration_set:
            for run_name, (prof, prof_params, run_seed) in STANDARD_SET.items():
                runs.append((run_name, prof, dict(prof_params), run_seed + seed, out / run_name))
        else:
            prof_params = parse_assignments(profile_param, "profile_param")
            for key, value in (("depth", depth), ("length", length), ("width", width)):
                if value is not None:
                    prof_params[key] = value
            runs.append((name or out.name, profile, prof_params, seed, out))
        rows = []
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} cycles"),
            TimeElapsedColumn(),
            console=console,
            transient=False,
        ) as progress:
            task = progress.add_task("simulate", total=None)
            for run_name, prof, prof_params, run_seed, folder in runs:
                rows.append(
                    _run_one(
                        run_name,
                        prof,
                        prof_params,
                        policy,
                        policy_params,
                        config,
                        run_seed,
                        folder,
                        log_every,
                        pre_scan,
                        progress,
                        task,
                    )
                )
    except InputError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(2) from None
    table = Table(title="simulated passes (form error against z = 0)")
    for col in ("dataset", "mean Fn [N]", "mean e [mm]", "RMS e [mm]", "mean angle [deg]"):
        table.add_column(col)
    for r in rows:
        table.add_row(
            r["folder"],
            f"{r['mean_fn']:.2f}",
            f"{r['linear_mean']:.4f}",
            f"{r['linear_rms']:.4f}",
            f"{r['angle_mean']:.4f}",
        )
    console.print(table)
