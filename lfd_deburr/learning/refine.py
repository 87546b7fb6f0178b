"""Safe refine (docs/design.md §10): pass data that cannot teach a force law is refused,
and a refined model is kept back when it would machine the next pass worse than its parent.

A production pass cuts one part at one commanded depth, so its force varies along y only
as much as the cell does: where the robot is softer it cuts less and sees less force, yet
deflects more per newton. Within such a pass deflection and force move in opposite
directions, or the deflection follows the position y and not the force; a force model
refitted on it reads the pose dependence as a (negative or steep) force law.
:func:`pass_teachability` detects both; :func:`held_out_blocks` and
:func:`next_pass_rms` are the acceptance test (the refined model, fitted without every
other block of the newest pass, against the parent on those blocks).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "ANTICORRELATION",
    "POSE_R2",
    "FORCE_R2",
    "HOLDOUT_BLOCK_MM",
    "pass_teachability",
    "held_out_blocks",
    "next_pass_rms",
]

#: Pearson r(Fn, δ) below which a pass's force and deflection are anticorrelated
ANTICORRELATION = -0.3
#: R² of δ on a smooth function of y from which the deflection "follows the position" ...
POSE_R2 = 0.5
#: ... while the force explains less than this
FORCE_R2 = 0.25
#: length (mm) of the alternating blocks of the newest pass held out of the check fit
HOLDOUT_BLOCK_MM = 4.0
#: fewest bins for the statistics to mean anything
MIN_BINS = 8


def _r2(design: np.ndarray, target: np.ndarray) -> float:
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    resid = target - design @ coef
    var = float(target.var())
    return 0.0 if var <= 0.0 else max(0.0, 1.0 - float(resid.var()) / var)


def pass_teachability(fn, delta, y) -> dict:
    """Whether one pass's pairs can teach a force law δ(Fn).

    Parameters
    ----------
    fn, delta, y : array_like, shape (B,)
        Per y bin: mean normal force (N), deflection (mm), bin centre (mm).

    Returns
    -------
    dict
        ``r`` (Pearson r of Fn and δ), ``r2_force`` (R² of δ on a line in Fn), ``r2_pose``
        (R² of δ on a line plus two harmonics in y over the pass), ``reason``: None when
        the pass can teach, else why not (anticorrelated, or the position explains δ and
        the force does not). Fewer than 8 bins, or a force or deflection that does not
        vary: no reason (nothing to mislead a fit).
    """
    fn, delta, y = (np.asarray(v, dtype=np.float64) for v in (fn, delta, y))
    out: dict[str, Any] = {"r": None, "r2_force": None, "r2_pose": None, "reason": None}
    if fn.size < MIN_BINS or fn.std() <= 0.0 or delta.std() <= 0.0 or np.ptp(y) <= 0.0:
        return out
    r = float(np.corrcoef(fn, delta)[0, 1])
    ones = np.ones_like(fn)
    w = 2.0 * np.pi * (y - y.min()) / np.ptp(y)
    pose = np.c_[ones, y, np.sin(w), np.cos(w), np.sin(2 * w), np.cos(2 * w)]
    r2_force, r2_pose = _r2(np.c_[ones, fn], delta), _r2(pose, delta)
    out.update(r=r, r2_force=r2_force, r2_pose=r2_pose)
    if r < ANTICORRELATION:
        out["reason"] = (
            f"force and deflection are anticorrelated along the pass (r = {r:.2f}): the "
            "cell's stiffness varies along the path (where it is softer it cuts less and "
            "deflects more), so the pass would teach a negative force law"
        )
    elif r2_pose >= POSE_R2 and r2_force < FORCE_R2:
        out["reason"] = (
            f"the deflection follows the position y (R² {r2_pose:.2f}) and not the force "
            f"(R² {r2_force:.2f}): it is a pose dependence, not a force law"
        )
    return out


def held_out_blocks(y, block_mm: float = HOLDOUT_BLOCK_MM) -> np.ndarray:
    """Boolean mask, shape (B,): the bins of every other ``block_mm`` block of y (the odd
    ones, counted from the first bin) — held out of the check fit."""
    y = np.asarray(y, dtype=np.float64)
    if y.size == 0:
        return np.zeros(0, dtype=bool)
    return (np.floor((y - y.min()) / block_mm).astype(int) % 2) == 1


def next_pass_rms(delta, predicted) -> float:
    """RMS (mm) of δ − δ̂: the error a compensator with that δ̂ leaves in a pass at those
    forces, at its steady state (docs/design.md §4.4)."""
    d = np.asarray(delta, dtype=np.float64) - np.asarray(predicted, dtype=np.float64)
    return float(np.sqrt(np.mean(d * d))) if d.size else 0.0
