"""The closed-loop experiment of thesis ch. 7: workpieces × processes in the simulated cell.

One definition serves the in-process benchmark (``benchmarks/closed_loop.py``) and the
end-to-end demo, which differ only in where the policies live: the caller passes
``make_policy(process) -> Policy`` — in-process objects, or proxies that ask the service
over a WebSocket each cycle. The simulator cannot tell the difference.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from lfd_deburr.control.base import Policy
from lfd_deburr.control.baselines import FORCE_HOLDING, depth_force_ref
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.profiles import Profile, make_profile
from lfd_deburr.sim.runner import PassResult, run_pass
from lfd_deburr.sim.scanner import plane_form_error

__all__ = [
    "WORKPIECES",
    "PROCESSES",
    "PassRecord",
    "workpiece",
    "baseline_setpoints",
    "baseline_params",
    "setpoint_note",
    "run_experiment",
    "summarise_runs",
]

#: The workpieces of thesis Fig. 6.5 / Tables 7.2–7.6: name → (profile, parameters).
WORKPIECES: dict[str, tuple[str, dict]] = {
    "straight-450": ("straight", {"depth": 0.45}),
    "ramped-450": ("ramped", {"depth": 0.45}),
    "trapezoidal-450": ("trapezoidal", {"depth": 0.45}),
    "sinusoidal-400": ("sinusoidal", {"depth": 0.40}),
    "straight-300": ("straight", {"depth": 0.30}),
}

#: Policy name → the process label of the thesis's tables (SGP = standard process).
PROCESSES: dict[str, str] = {
    "none": "SGP",
    "dmp-l": "DMP-L",
    "dmp-al": "DMP-AL",
    "pid": "PID",
    "adrc": "ADRC",
    "switching": "Switching",
    "admittance": "Admittance",
}


def workpiece(name: str, length: float | None = None) -> Profile:
    """The profile of a named workpiece (:data:`WORKPIECES`), optionally shortened (mm)."""
    kind, params = WORKPIECES[name]
    params = dict(params)
    if length is not None:
        params["length"] = length
    return make_profile(kind, **params)


def baseline_setpoints(k_c: float, workpieces: Iterable[str]) -> dict[str, float]:
    """The force-holding baselines' setpoint per workpiece (N), by one rule:
    :func:`~lfd_deburr.control.baselines.depth_force_ref` with the cutting stiffness ``k_c``
    (N/mm) the calibration measured (a model's ``metrics.loop_gain.k_c_n_per_mm``) and the
    workpiece's nominal depth (its :data:`WORKPIECES` depth, mm)."""
    return {name: depth_force_ref(k_c, WORKPIECES[name][1]["depth"]) for name in workpieces}


def baseline_params(process: str, setpoint: float | None) -> dict[str, float]:
    """The gains a pass of ``process`` is built with: ``force_ref`` = ``setpoint`` (N) for
    a force-holding baseline (:data:`~lfd_deburr.control.baselines.FORCE_HOLDING`), the
    defaults otherwise (switching's limit is a damage limit, not a setpoint)."""
    if setpoint is not None and process in FORCE_HOLDING:
        return {"force_ref": setpoint}
    return {}


def setpoint_note(k_c: float, setpoints: dict[str, float], force_limit: float) -> str:
    """One line: the rule of :func:`baseline_setpoints`, ``k_c`` (N/mm), each workpiece's
    setpoint (N) and switching's ``force_limit`` (N), readable without the sources."""
    each = "; ".join(
        f"{name} (h0 = {WORKPIECES[name][1]['depth'] * 1000:.0f} µm): {f:.2f} N"
        for name, f in setpoints.items()
    )
    return (
        f"PID, ADRC and admittance hold F_ref = k_c · h0, the force that cuts the part's "
        f"nominal depth h0, with k_c = {k_c:.1f} N/mm the cutting stiffness the calibration "
        f"runs measured (force per mm of engaged depth, from the model's training): {each}. "
        "A constant force removes a constant depth, so on the ramped, trapezoidal and "
        "sinusoidal parts it cuts too deep where the excess is thin. Switching keeps its "
        f"force limit F_lim = {force_limit:g} N (a damage limit, not a setpoint)."
    )


@dataclass
class PassRecord:
    """One machined workpiece.

    Attributes
    ----------
    workpiece, process : str
        Workpiece name and policy name.
    label : str
        The thesis's process label.
    seed : int
    metrics : dict
        :func:`~lfd_deburr.sim.scanner.plane_form_error` of the scan (mm, deg).
    mean_fn : float
        Mean normal force over the workpiece (N).
    result : PassResult
        The pass itself (force log, scan), for writing datasets.
    """

    workpiece: str
    process: str
    label: str
    seed: int
    metrics: dict
    mean_fn: float
    result: PassResult = field(repr=False)


def run_experiment(
    make_policy: Callable[[str], Policy],
    workpieces: Iterable[str],
    processes: Iterable[str],
    config: SimConfig | None = None,
    seeds: Iterable[int] = (0,),
    length: float | None = None,
    on_pass: Callable[[PassRecord], None] | None = None,
    labels: dict[str, str] | None = None,
) -> list[PassRecord]:
    """Machine every workpiece with every process (and seed), scan and measure it.

    Parameters
    ----------
    make_policy : callable
        ``make_policy(process_name) -> Policy``, a fresh policy per pass.
    workpieces, processes : iterable of str
        Keys of :data:`WORKPIECES` and :data:`PROCESSES`.
    config : SimConfig, optional
        The simulated cell (defaults: the thesis's magnitudes).
    seeds : iterable of int
        Simulator seeds; each (workpiece, seed) sees the same noise under every process.
    length : float, optional
        Shorten every workpiece to this length (mm), for quick runs.
    on_pass : callable, optional
        Called with each :class:`PassRecord` as it completes (progress).
    labels : dict, optional
        Process name → table label; :data:`PROCESSES` by default.

    Returns
    -------
    list of PassRecord
    """
    config = config or SimConfig()
    labels = PROCESSES if labels is None else labels
    records = []
    for name in workpieces:
        profile = workpiece(name, length)
        for seed in seeds:
            for process in processes:
                result = run_pass(profile, make_policy(process), config, seed=seed)
                on = result.on_material()
                record = PassRecord(
                    name,
                    process,
                    labels[process],
                    seed,
                    plane_form_error(result.scan),
                    float(result.log.fn[on].mean()),
                    result,
                )
                records.append(record)
                if on_pass is not None:
                    on_pass(record)
    return records


def summarise_runs(records: list[PassRecord]) -> dict[tuple[str, str], dict[str, tuple]]:
    """Mean and spread (sample std over seeds) of each metric per (workpiece, process)."""
    groups: dict[tuple[str, str], list[PassRecord]] = {}
    for r in records:
        groups.setdefault((r.workpiece, r.process), []).append(r)
    out = {}
    for key, rs in groups.items():
        keys = [*rs[0].metrics, "mean_fn"]
        values = {
            k: np.array([r.metrics[k] if k != "mean_fn" else r.mean_fn for r in rs]) for k in keys
        }
        out[key] = {
            k: (float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0)
            for k, v in values.items()
        }
    return out
