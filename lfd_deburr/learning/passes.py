"""A production pass as training data (docs/design.md §10).

The surface a pass leaves at y is e(y) = dz(y) + δ(y), so its log plus the scan of the part
is a ``deflection`` dataset: :func:`write_pass_dataset` writes the log's forces with the
correction *in force* (``dz``, ``dv``, ``dx`` columns) next to the scan, and training's
alignment (:func:`lfd_deburr.training.alignment.align_dataset`) takes the correction back
out — δ(y) = e(y) − dz(y), θ(y) = θ_e(y) − dv(y) — over the forces the pass visited. One
subtraction, in one place.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from lfd_deburr.errors import InputError

__all__ = ["forces_in_force", "write_pass_dataset", "error_profile", "pass_weights"]

#: columns of the derived dataset's ``forces.csv``
PASS_FORCE_COLUMNS = ("t", "y", "fn", "ft", "dz", "dv", "dx")


def forces_in_force(log: dict, answered: bool = True) -> dict[str, np.ndarray]:
    """The force log of a pass log, each row with the correction in force when it was
    measured.

    A log row pairs a measurement with the answer *to* it, which the controller applies in
    the next cycle; the correction in force during row i is row i−1's answer (zero before
    the first).

    Parameters
    ----------
    log : dict of numpy.ndarray
        Columns ``t``, ``y``, ``fn``, ``ft``, ``dz``, ``dv``, ``dx`` (s, mm, N, N, mm, deg,
        mm), shape (n,) each.
    answered : bool
        The corrections are the answers to each row (a pass log); False: they are the
        ones in force already (the simulator's force log).

    Returns
    -------
    dict of numpy.ndarray
        :data:`PASS_FORCE_COLUMNS`, shape (n,) each.

    Raises
    ------
    InputError
        ``y`` missing (the steps did not send it: the log cannot be matched to a scan).
    """
    if "y" not in log:
        raise InputError(
            "y", "the pass log has no path coordinate y: send y in every step to learn from it"
        )
    out = {c: np.asarray(log[c], dtype=np.float64) for c in ("t", "y", "fn", "ft")}
    for c in ("dz", "dv", "dx"):
        values = np.asarray(log[c], dtype=np.float64)
        out[c] = np.concatenate([[0.0], values[:-1]]) if answered else values
    return out


def write_pass_dataset(
    folder: str | os.PathLike,
    log: dict,
    scan: str | os.PathLike,
    name: str,
    provenance: dict,
    scan_direction=(0, 1, 0),
    reference: dict | None = None,
    answered: bool = True,
) -> Path:
    """Write a pass as a ``deflection`` dataset folder (manifest, ``forces.csv``, the scan).

    Parameters
    ----------
    folder : path-like
        Destination (created).
    log : dict of numpy.ndarray
        The pass log's columns (:func:`forces_in_force`).
    scan : path-like
        The post-pass scan file (PLY, PCD, XYZ, CSV, ...), copied in under its own suffix.
    name : str
        Dataset name.
    provenance : dict
        Recorded as ``meta.derived_from`` (session id, model id, scan sha256, ...).
    scan_direction : sequence of 3 numbers
        Process y in scan coordinates.
    reference : dict, optional
        The desired surface (default the plane z = 0).
    answered : bool
        See :func:`forces_in_force`.

    Returns
    -------
    Path
        ``folder``; read it with :func:`lfd_deburr.datasets.read_dataset`.
    """
    forces = forces_in_force(log, answered)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    scan = Path(scan)
    suffix = scan.suffix.lower() or ".ply"
    scan_name = "scan" + suffix
    if scan.resolve() != (folder / scan_name).resolve():
        shutil.copyfile(scan, folder / scan_name)
    table = np.column_stack([forces[c] for c in PASS_FORCE_COLUMNS])
    np.savetxt(
        folder / "forces.csv",
        table,
        delimiter=",",
        header=",".join(PASS_FORCE_COLUMNS),
        comments="",
        fmt="%.9g",
    )
    manifest = {
        "format": "lfd-deburr/dataset@1",
        "kind": "deflection",
        "name": name,
        "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
        "forces": "forces.csv",
        "scan": scan_name,
        "scan_direction": [float(v) for v in scan_direction],
        "reference": reference or {"type": "plane", "z": 0.0},
        "meta": {"derived_from": dict(provenance)},
    }
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return folder


def error_profile(
    points,
    reference=None,
    scan_direction=(0.0, 1.0, 0.0),
    normal=(0.0, 0.0, 1.0),
    bin_width: float = 0.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """e(y) and θ_e(y) of a scan: the metrology pipeline's profile (docs/design.md §4.7).

    Returns
    -------
    (y, e, theta)
        Bin centres (mm), mean error per bin (mm), line angle per bin (deg); shape (B,).
    """
    from lfd_deburr.metrology import form_error

    fe = form_error(
        np.asarray(points, dtype=np.float64),
        reference,
        scan_direction=scan_direction,
        normal=normal,
        bin_width=bin_width,
        bin_origin=0.0,
        minimum_zone=False,
    )
    prof = fe.profile
    return prof.y, prof.delta, prof.theta


def pass_weights(n_calibration: int, n_passes: int, forgetting: float | None = None) -> list[int]:
    """How many times each dataset's pairs count in a refit (newest weighted highest).

    Datasets are ordered calibration runs first, then passes oldest → newest. Without a
    forgetting factor pass j (1-based) counts j + 1 times and each calibration run once;
    with a forgetting factor λ (0 < λ <= 1) a dataset k passes older than the newest weighs
    λ^k (calibration runs are n_passes old), as whole repeats relative to the oldest, at
    most :data:`MAX_REPEAT`.

    Returns
    -------
    list of int
        One repeat count (>= 1) per dataset.
    """
    if n_passes < 0 or n_calibration < 0:
        raise InputError("session_ids", "counts must be >= 0")
    if forgetting is None:
        return [1] * n_calibration + [j + 1 for j in range(1, n_passes + 1)]
    lam = float(forgetting)
    if not (0.0 < lam <= 1.0):
        raise InputError("forgetting", f"must be in (0, 1], got {forgetting!r}")
    ages = [n_passes] * n_calibration + [n_passes - j for j in range(1, n_passes + 1)]
    weights = [lam**a for a in ages]
    low = min(weights) if weights else 1.0
    return [max(1, min(MAX_REPEAT, int(round(w / low)))) for w in weights]


#: most repeats of one dataset's pairs in a refit
MAX_REPEAT = 8
