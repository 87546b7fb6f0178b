"""Tool-tip offset (d_x, d_z) by pivot calibration in the process x–z plane (docs/design.md §4.4).

Kinematics (docs/design.md §3). The robot's origin is at O = (x, z) (mm) and it is tilted by v
(deg, positive from +x toward +z). The tool tip sits at the fixed offset d = (d_x, d_z) from
O in the robot's own frame, so in the process frame

    p = O + R(v) · d,      R(v) = [[cos v, −sin v],
                                  [sin v,  cos v]]

i.e. R(v) maps (x, z) → (x cos v − z sin v, x sin v + z cos v): it turns +x toward +z by v.
As a right-hand rotation about +y (which turns +z toward +x) this is a rotation by **−v**.

Pivot calibration: several poses (O_i, v_i) touch the same point p (or several points p_k,
one per group of poses). Each pose gives two linear equations in the unknowns
(d_x, d_z, p_x, p_z, ...):

    R(v_i) · d − p_k(i) = −O_i

solved by linear least squares. d is observable only from poses of one group at different
tilts: R(v_1)d − R(v_2)d = O_2 − O_1, and R(v_1) − R(v_2) has both singular values
2 sin(|v_1 − v_2|/2), so the offset's error grows like noise / Δv (rad).

The same R(v) (:func:`tilt_rotation`) is the one the control package's compensator uses;
:func:`origin_shift_keeping_tip` is the translation that keeps the tool tip in place while
the robot tilts about its origin.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lfd_deburr._validation import finite_array, finite_float
from lfd_deburr.errors import InputError

__all__ = [
    "tilt_rotation",
    "tool_tip_position",
    "origin_shift_keeping_tip",
    "ToolOffsetFit",
    "fit_tool_offset",
    "MIN_TILT_SPREAD_DEG",
]

#: Smallest tilt difference (deg) between two poses of one touch point that makes the
#: offset observable. Below it the offset's error would be > ~60 × the position noise.
MIN_TILT_SPREAD_DEG = 1.0


def tilt_rotation(v_deg: float | np.ndarray) -> np.ndarray:
    """The x–z rotation R(v) of a tilt v, positive from +x toward +z (docs/design.md §3).

    ``R(v) @ (x, z) = (x cos v − z sin v, x sin v + z cos v)``. As a right-hand rotation
    about +y this is a rotation by −v.

    Parameters
    ----------
    v_deg : float or ndarray, shape (N,)
        Tilt (deg).

    Returns
    -------
    ndarray, shape (2, 2) or (N, 2, 2)
        Acts on column vectors (x, z) in mm.
    """
    v = np.deg2rad(np.asarray(v_deg, dtype=float))
    c, s = np.cos(v), np.sin(v)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def tool_tip_position(
    origin_xz: Sequence[float] | np.ndarray, v_deg: float | np.ndarray, d_x: float, d_z: float
) -> np.ndarray:
    """Tool-tip position ``p = O + R(v)·(d_x, d_z)`` in the process x–z plane.

    Parameters
    ----------
    origin_xz : array_like, shape (2,) or (N, 2)
        Robot origin (x, z) (mm).
    v_deg : float or array_like, shape (N,)
        Tilt (deg), positive from +x toward +z.
    d_x, d_z : float
        Tool-tip offset (mm) at v = 0.

    Returns
    -------
    ndarray, shape (2,) or (N, 2)
        Tip (x, z) (mm).
    """
    rotation = tilt_rotation(v_deg)
    offset = np.array([d_x, d_z], dtype=float)
    return np.asarray(origin_xz, dtype=float) + rotation @ offset


def origin_shift_keeping_tip(v_deg: float | np.ndarray, d_x: float, d_z: float) -> np.ndarray:
    """Origin translation (Δx, Δz) that keeps the tip fixed when the robot tilts from 0 to v.

    From p = O + R(v)·d held equal to O₀ + d: ``O − O₀ = (I − R(v))·d``, i.e.

        Δx =  d_x (1 − cos v) + d_z sin v
        Δz = −d_x sin v + d_z (1 − cos v)

    Δz is thesis eq. 6.9; Δx has the opposite sign to 6.7 as printed, which follows from
    docs/design.md §3's tilt sign (the signs are derived from §3, not from the source).

    Parameters
    ----------
    v_deg : float or array_like, shape (N,)
        Tilt (deg).
    d_x, d_z : float
        Tool-tip offset (mm).

    Returns
    -------
    ndarray, shape (2,) or (N, 2)
        (Δx, Δz) (mm).
    """
    v = np.deg2rad(np.asarray(v_deg, dtype=float))
    c, s = np.cos(v), np.sin(v)
    return np.stack([d_x * (1.0 - c) + d_z * s, -d_x * s + d_z * (1.0 - c)], axis=-1)


@dataclass(frozen=True)
class ToolOffsetFit:
    """Result of :func:`fit_tool_offset`.

    Attributes
    ----------
    d_x, d_z : float
        Tool-tip offset (mm).
    points : ndarray, shape (K, 2)
        The touched points (x, z) (mm), one per group, in the order of ``group_names``.
    group_names : tuple of str
        Labels of the touch points.
    residuals : ndarray, shape (N, 2)
        Per pose: predicted tip − touched point, (x, z) (mm).
    residual_rms : float
        RMS over all 2N residual components (mm).
    dof : int
        Degrees of freedom of the fit, 2N − (2 + 2K); 0 means an exact fit (no check).
    std_error : tuple of float or None
        Standard errors of (d_x, d_z) (mm) from the residuals; None when dof = 0.
    tilt_spread_deg : float
        Largest tilt range (deg) within one group.
    condition_number : float
        Of the least-squares design matrix.
    """

    d_x: float
    d_z: float
    points: np.ndarray
    group_names: tuple[str, ...]
    residuals: np.ndarray
    residual_rms: float
    dof: int
    std_error: tuple[float, float] | None
    tilt_spread_deg: float
    condition_number: float


def fit_tool_offset(
    x,
    z,
    v_deg,
    groups: Sequence[str] | None = None,
    min_tilt_spread_deg: float = MIN_TILT_SPREAD_DEG,
) -> ToolOffsetFit:
    """Pivot calibration: the tool-tip offset from poses touching the same point(s).

    Parameters
    ----------
    x, z : array_like, shape (N,)
        Robot origin position in the process x–z plane (mm), one per pose.
    v_deg : array_like, shape (N,)
        Robot tilt (deg), positive from +x toward +z.
    groups : sequence of str, length N, optional
        Which touch point each pose touches (any labels). Default: all poses touch one point.
    min_tilt_spread_deg : float
        Tilt range (deg) at least one group must span; below it the offset is unobservable.

    Returns
    -------
    ToolOffsetFit

    Raises
    ------
    InputError
        Fewer than 2 poses, NaN/inf, mismatched lengths, or no group with poses at tilts
        at least ``min_tilt_spread_deg`` apart (e.g. all v equal).
    """
    x = finite_array(x, "x", ndim=1)
    z = finite_array(z, "z", ndim=1)
    v = finite_array(v_deg, "v", ndim=1)
    min_spread = finite_float(min_tilt_spread_deg, "min_tilt_spread_deg")
    n = x.size
    if z.size != n or v.size != n:
        raise InputError(
            "z" if z.size != n else "v",
            f"has {z.size if z.size != n else v.size} values, x has {n}",
        )
    if n < 2:
        raise InputError(
            "poses", f"needs at least 2 poses touching the same point at different tilts v; got {n}"
        )
    if groups is None:
        labels = ["p"] * n
    else:
        labels = [str(g) for g in groups]
        if len(labels) != n:
            raise InputError("point", f"has {len(labels)} labels, there are {n} poses")
    names = tuple(dict.fromkeys(labels))  # first-seen order
    index = np.array([names.index(label) for label in labels])
    k = len(names)

    spreads = [float(np.ptp(v[index == j])) for j in range(k)]
    best = max(spreads)
    if best < min_spread:
        if k == 1:
            got = (
                f"all {n} poses are at v = {v[0]:g} deg"
                if best == 0.0
                else f"the tilts span only {best:.3g} deg"
            )
        else:
            got = f"no touch point's poses span more than {best:.3g} deg of tilt"
        raise InputError(
            "v",
            f"needs >= 2 poses touching the same point at tilts >= {min_spread:g} deg apart "
            f"(the offset is unobservable otherwise); {got}",
        )
    if 2 * n < 2 + 2 * k:
        raise InputError("poses", f"{n} poses give {2 * n} equations for {2 + 2 * k} unknowns")

    # Unknowns: [d_x, d_z, p_1x, p_1z, ..., p_Kx, p_Kz]; rows: R(v_i)·d − p_k = −O_i.
    rotations = tilt_rotation(v)
    design = np.zeros((2 * n, 2 + 2 * k))
    design[:, :2] = rotations.reshape(2 * n, 2)
    for i, j in enumerate(index):
        design[2 * i : 2 * i + 2, 2 + 2 * j : 4 + 2 * j] = -np.eye(2)
    rhs = -np.column_stack([x, z]).reshape(2 * n)

    singular = np.linalg.svd(design, compute_uv=False)
    condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else float("inf")
    # A group whose own tilts do not vary adds a point but no information about d; the
    # spread check above guarantees one informative group, so the design has full rank.
    solution, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    residual_vector = design @ solution - rhs
    dof = 2 * n - design.shape[1]
    rms = float(np.sqrt(np.mean(residual_vector**2)))
    std_error = None
    if dof > 0:
        sigma2 = float(residual_vector @ residual_vector) / dof
        covariance = sigma2 * np.linalg.inv(design.T @ design)
        std_error = (float(np.sqrt(covariance[0, 0])), float(np.sqrt(covariance[1, 1])))
    return ToolOffsetFit(
        d_x=float(solution[0]),
        d_z=float(solution[1]),
        points=solution[2:].reshape(k, 2),
        group_names=names,
        residuals=residual_vector.reshape(n, 2),
        residual_rms=rms,
        dof=dof,
        std_error=std_error,
        tilt_spread_deg=best,
        condition_number=condition,
    )
