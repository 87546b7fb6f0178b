"""Write a simulated pass as a deflection dataset folder (docs/design.md §7).

A folder holds ``manifest.json`` (kind ``"deflection"``, plus a ``"simulator"`` block with
every parameter and the seed, so the folder can be regenerated), ``forces.csv`` (header
``t,y,fn,ft,dz,dv,dx``) and ``scan.ply`` (the machined surface, process frame, mm);
optionally ``pre_scan.ply``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from lfd_deburr.errors import InputError
from lfd_deburr.metrology.io import write_scan
from lfd_deburr.sim.runner import PassResult

__all__ = ["DATASET_FORMAT", "manifest_for", "write_deflection_dataset", "STANDARD_SET"]

DATASET_FORMAT = "lfd-deburr/dataset@1"

#: The standard sample set (``lfd-deburr simulate --calibration-set``): name -> (profile,
#: profile parameters, seed). ``ramp-450`` is the calibration ramp of the 450 µm set: it
#: climbs to 0.60 mm so its forces (0–27.7 N uncompensated) cover the ≈ 24.75 N a
#: compensated 450 µm pass runs at, and a model trained on it does not extrapolate there.
STANDARD_SET: dict[str, tuple[str, dict, int]] = {
    "ramp-450": ("ramped", {"depth": 0.60, "start_depth": 0.0}, 450),
    "straight-450": ("straight", {"depth": 0.45}, 1),
    "ramped-450": ("ramped", {"depth": 0.45}, 2),
    "trapezoidal-450": ("trapezoidal", {"depth": 0.45}, 3),
    "sinusoidal-400": ("sinusoidal", {"depth": 0.40}, 4),
}


def manifest_for(
    result: PassResult,
    name: str,
    policy_params: dict | None = None,
    log_every: int = 1,
    pre_scan: bool = False,
) -> dict:
    """The ``manifest.json`` content of a pass (a JSON-serialisable dict).

    Parameters
    ----------
    result : PassResult
        The pass.
    name : str
        Dataset name.
    policy_params : dict, optional
        The policy's parameters, recorded in the simulator block.
    log_every : int
        One cycle in ``log_every`` was written to ``forces.csv``.
    pre_scan : bool
        Whether ``pre_scan.ply`` is part of the dataset.
    """
    from lfd_deburr import __version__

    cfg = result.config
    manifest = {
        "format": DATASET_FORMAT,
        "kind": "deflection",
        "name": name,
        "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
        "process": {
            "feed_mm_s": cfg.feed,
            "set_depth_mm": result.profile.depth,
            "spindle_rpm": 30000,
            "tool": f"simulated grinding wheel, {result.profile.width:g} mm width of cut",
            "material": f"simulated, k_c = {cfg.cutting_stiffness(result.profile.width):g} N/mm",
        },
        "forces": "forces.csv",
        "scan": "scan.ply",
        "scan_direction": [0, 1, 0],
        "reference": {"type": "plane", "z": 0.0},
        "simulator": {
            "version": __version__,
            "seed": result.seed,
            "profile": {"name": result.profile.name, **result.profile.params},
            "policy": {"name": result.policy_name, **(policy_params or {})},
            "config": cfg.to_dict(),
            "log_every": log_every,
            "cycles": len(result.log),
        },
    }
    if pre_scan:
        manifest["pre_scan"] = "pre_scan.ply"
    return manifest


def write_deflection_dataset(
    result: PassResult,
    folder: str | os.PathLike,
    name: str,
    policy_params: dict | None = None,
    log_every: int = 1,
) -> Path:
    """Write ``result`` as a deflection dataset in ``folder`` (created); return the folder.

    Parameters
    ----------
    result : PassResult
        A pass run with ``scan=True`` (and ``pre_scan=True`` to include the pre-scan).
    folder : path-like
        Destination folder; created if missing, files in it are overwritten.
    name : str
        Dataset name (the manifest's ``name``).
    policy_params : dict, optional
        Policy parameters for the manifest.
    log_every : int
        Write one cycle in ``log_every`` (>= 1) to ``forces.csv``.

    Raises
    ------
    InputError
        The pass has no scan, or ``name`` is empty.
    """
    if result.scan is None:
        raise InputError("scan", "the pass was run without a scan; run_pass(..., scan=True)")
    if not str(name).strip():
        raise InputError("name", "must not be empty")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    result.log.to_csv(folder / "forces.csv", every=log_every)
    write_scan(folder / "scan.ply", result.scan.points)
    has_pre = result.pre_scan is not None
    if has_pre:
        write_scan(folder / "pre_scan.ply", result.pre_scan.points)
    manifest = manifest_for(result, name, policy_params, log_every, has_pre)
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return folder
