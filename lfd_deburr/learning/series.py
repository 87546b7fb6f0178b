"""Passes in series on the simulated learning cell, in-process (docs/design.md §10): the
experiment behind ``benchmarks/bench_passes.py`` and the learning tests.

The same workpiece is machined ``passes`` times under DMP-AL, pass k on the cell as worn
by k passes (:meth:`SimConfig.for_pass`) and on its own noise seed; after each pass its
scan either updates the feedforward u(y) (``iterate``) or is added to the training data of
a refit (``refine``), for the next pass.
"""

from __future__ import annotations

from pathlib import Path

from lfd_deburr.control import Flag, make_policy
from lfd_deburr.errors import InputError
from lfd_deburr.learning.ilc import (
    DEFAULT_GAIN,
    DEFAULT_SMOOTH_MM,
    ITERATE_BEYOND_RANGE,
    IteratePolicy,
    update_feedforward,
)
from lfd_deburr.learning.passes import error_profile, pass_weights, write_pass_dataset
from lfd_deburr.metrology import write_scan
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.dataset import write_deflection_dataset
from lfd_deburr.sim.oracle import IdealCompensator
from lfd_deburr.sim.profiles import Profile, make_profile
from lfd_deburr.sim.runner import run_pass
from lfd_deburr.sim.scanner import plane_form_error

__all__ = ["FULL_CALIBRATION", "SHORT_CALIBRATION", "calibrate", "run_series"]

#: calibration runs that cover the production force (straight 450 µm compensated, ≈ 25 N,
#: rising with wear): name -> (profile, parameters, seed)
FULL_CALIBRATION = {
    "ramp-750": ("ramped", {"depth": 0.75, "start_depth": 0.0}, 450),
    "straight-450": ("straight", {"depth": 0.45}, 1),
}
#: calibration runs that stop short of it (Fn up to ≈ 18 N)
SHORT_CALIBRATION = {
    "ramp-300": ("ramped", {"depth": 0.30, "start_depth": 0.0}, 450),
    "straight-300": ("straight", {"depth": 0.30}, 1),
}


def calibrate(cell: SimConfig, runs: dict, folder: Path, length: float) -> list:
    """Machine ``runs`` uncompensated on the fresh tool; their deflection datasets (read)."""
    from lfd_deburr.datasets import read_dataset

    out = []
    for name, (kind, params, seed) in runs.items():
        profile = make_profile(kind, length=length, **params)
        result = run_pass(profile, None, cell, seed=seed)
        out.append(read_dataset(write_deflection_dataset(result, Path(folder) / name, name)))
    return out


def run_series(
    mode: str,
    cell: SimConfig,
    calibration: list,
    passes: int,
    profile: Profile,
    folder: Path,
    train_config: dict | None = None,
    gain: float = DEFAULT_GAIN,
    smooth_mm: float = DEFAULT_SMOOTH_MM,
    beyond_range: str | None = None,
    tilt: bool = True,
    seed: int = 100,
) -> list[dict]:
    """Machine ``profile`` ``passes`` times learning by ``mode``.

    Parameters
    ----------
    mode : {"iterate", "refine", "refine-iterate", "none"}
        What each pass's scan is used for ("none": nothing, the baseline;
        "refine-iterate": pass 1's pairs refit the model — they extend its force range —
        and the passes after it iterate, u(y) from zero on the refitted model).
    cell : SimConfig
        The cell (its ``for_pass(k)`` for pass k, 0-based).
    calibration : list of Dataset
        The first model's training data.
    passes : int
    profile : Profile
    folder : Path
        Scratch for the pass-derived datasets (``refine``).
    train_config : dict, optional
        Training options of every fit.
    gain, smooth_mm : float
        L and Q's length (mm) of the feedforward updates.
    beyond_range : {"hold", "extrapolate", "slope"} or None
        The rule above the model's force range; None: what a session would use — an
        iterate session's default (:data:`ITERATE_BEYOND_RANGE`) for ``iterate``, the
        model's own rule otherwise.
    tilt : bool
        ``iterate``: also learn the tilt feedforward u_v(y) (DMP-AL's dv).
    seed : int
        Pass k (0-based) runs on noise seed ``seed + k``.

    Returns
    -------
    list of dict
        Per pass: ``pass`` (1-based), :func:`plane_form_error`'s metrics (mm, deg),
        ``floor_rms`` (the ideal compensator's RMS on the same cell, seed and wear, mm),
        ``beyond_share`` (share of the cycles on the part flagged ``extrapolating``);
        after a refit (``refine``, ``refine-iterate``) ``refine``: ``"accepted"`` or the
        refusal (``field: message``: the pass cannot teach a force law, or the refined model
        was kept back), the next pass then runs the parent.
    """
    from lfd_deburr.control import CompensationModel
    from lfd_deburr.datasets import read_dataset
    from lfd_deburr.training.fitting import train

    artifact = train(calibration, train_config)
    model = CompensationModel.load(artifact)
    Path(folder).mkdir(parents=True, exist_ok=True)
    if beyond_range is None and mode in ("iterate", "refine-iterate"):
        beyond_range = ITERATE_BEYOND_RANGE
    feedforward = None
    derived = []
    rows = []
    for k in range(passes):
        cfg = cell.for_pass(k)
        pass_seed = seed + k
        policy = make_policy("dmp-al", cfg.dt, model=model, beyond_range=beyond_range)
        if feedforward is not None:
            policy = IteratePolicy(policy, feedforward, tilt=tilt)
        result = run_pass(profile, policy, cfg, seed=pass_seed)
        ideal = run_pass(profile, IdealCompensator(cfg), cfg, seed=pass_seed)
        floor = plane_form_error(ideal.scan)
        on = result.on_material()
        beyond = (result.log.flags[on] & int(Flag.EXTRAPOLATING)) != 0
        rows.append(
            {
                "pass": k + 1,
                **plane_form_error(result.scan),
                "floor_rms": floor["linear_rms"],
                "beyond_share": float(beyond.mean()) if beyond.size else 0.0,
            }
        )
        refit = mode == "refine" or (mode == "refine-iterate" and k == 0)
        if mode == "iterate" or (mode == "refine-iterate" and k > 0):
            y, e, theta = error_profile(result.scan.points)
            feedforward = update_feedforward(
                feedforward,
                y,
                e,
                gain,
                smooth_mm,
                source={"pass": k + 1},
                tilt=theta if tilt else None,
            )
        elif refit and k + 1 < passes:
            log = result.log
            scan_file = write_scan(Path(folder) / f"scan-{k + 1}.csv", result.scan.points)
            columns = {c: getattr(log, c) for c in ("t", "y", "fn", "ft", "dz", "dv", "dx")}
            ds_folder = write_pass_dataset(
                Path(folder) / f"pass-{k + 1}",
                columns,
                scan_file,
                f"pass {k + 1}",
                {"pass": k + 1},
                answered=False,  # the simulator logs the correction in force
            )
            derived.append(read_dataset(ds_folder))
            weights = pass_weights(len(calibration), len(derived))
            try:
                artifact = train(
                    [*calibration, *derived], train_config, weights=weights, parent=artifact
                )
            except InputError as exc:  # refused or kept back: the next pass runs the parent
                rows[-1]["refine"] = f"{exc.field}: {exc.message}"
                derived.pop()
            else:
                model = CompensationModel.load(artifact)
                rows[-1]["refine"] = "accepted"
    return rows
