"""F/T sensor bias and tool gravity: identification, compensation, process-frame forces.

Model (sensor frame, the force and torque *acting on the tool side* of the sensor):

    f = b_f + m g u + f_c
    t = b_t + c × (m g u) + t_c

b_f (N), b_t (N·m) the bias; m (kg) the mass beyond the sensor; c (mm in files, converted
to m here) its centre of mass; g = 9.80665 m/s²; u the unit gravity direction in the sensor
frame (pointing down); (f_c, t_c) the contact wrench we want.

Identification from static, contact-free readings at several orientations is linear:
force gives ``[I₃ | g u_i] · (b_f, m) = f_i``; torque, with q = m c and
c × (m g u) = −g [u]ₓ q, gives ``[I₃ | −g [u_i]ₓ] · (b_t, q) = t_i``. Observability:
force needs two different gravity directions; torque needs gravity directions that differ
in two independent ways (three orientations, e.g. tool down, tilted about x, tilted about
y), because ``[u]ₓ q`` cannot see the part of q along u. Both are checked before fitting.

Orientation inputs are either a rotation matrix R (3, 3) taking sensor-frame vectors into a
world frame whose +z points up (so u = Rᵀ · (0, 0, −1)), or directly the gravity direction
(3,) in the sensor frame (any length, normalised here).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfd_deburr._validation import finite_array, finite_float
from lfd_deburr.errors import InputError

__all__ = [
    "STANDARD_GRAVITY",
    "MIN_ORIENTATION_SPREAD_DEG",
    "FTParams",
    "FTCalibration",
    "gravity_directions",
    "identify_ft",
    "compensate",
    "to_process_forces",
    "process_forces_from_raw",
]

#: Standard gravity (m/s²).
STANDARD_GRAVITY = 9.80665

#: How far (deg, RMS about their mean) the readings' gravity directions must spread in each
#: direction the fit needs. Below it bias and gravity cannot be told apart reliably.
MIN_ORIENTATION_SPREAD_DEG = 5.0

# Backstop on the (column-scaled) design matrices; the spread check normally fires first.
_MAX_CONDITION = 1e8


@dataclass(frozen=True)
class FTParams:
    """Sensor bias and tool gravity parameters (sensor frame).

    Attributes
    ----------
    bias : ndarray, shape (6,)
        fx, fy, fz (N), tx, ty, tz (N·m) with no load and no gravity.
    mass : float
        Tool mass beyond the sensor (kg).
    com : ndarray, shape (3,)
        Its centre of mass (mm).
    """

    bias: np.ndarray
    mass: float
    com: np.ndarray

    @classmethod
    def from_profile(cls, profile) -> FTParams:
        """Parameters from a :class:`calibration.profile.CalibrationProfile`."""
        sensor = profile.ft_sensor
        return cls(
            bias=np.array(sensor.bias, dtype=float),
            mass=float(sensor.tool_mass),
            com=np.array(sensor.tool_com, dtype=float),
        )

    def profile_section(self) -> dict:
        """The ``ft_sensor`` keys these parameters set, for ``profile.updated(ft_sensor=...)``."""
        return {
            "bias": [float(b) for b in self.bias],
            "tool_mass": float(self.mass),
            "tool_com": [float(c) for c in self.com],
        }


@dataclass(frozen=True)
class FTCalibration:
    """Result of :func:`identify_ft`.

    Attributes
    ----------
    params : FTParams
    force_residuals : ndarray, shape (N, 3)
        Measured − fitted force per reading (N).
    torque_residuals : ndarray, shape (N, 3)
        Measured − fitted torque per reading (N·m).
    force_rms, torque_rms : float
        RMS over all components (N, N·m).
    mass_std_error : float
        Standard error of the mass (kg) from the residuals (0 when the fit is exact).
    com_std_error : ndarray, shape (3,)
        Standard error of the centre of mass (mm).
    orientation_spread_deg : ndarray, shape (3,)
        RMS spread of the gravity directions along their principal axes (deg).
    force_condition, torque_condition : float
        Condition numbers of the (column-scaled) design matrices.
    """

    params: FTParams
    force_residuals: np.ndarray
    torque_residuals: np.ndarray
    force_rms: float
    torque_rms: float
    mass_std_error: float
    com_std_error: np.ndarray
    orientation_spread_deg: np.ndarray
    force_condition: float
    torque_condition: float


def _skew(u: np.ndarray) -> np.ndarray:
    """Cross-product matrices [u]ₓ, shape (..., 3, 3): [u]ₓ q = u × q."""
    zero = np.zeros(u.shape[:-1])
    x, y, z = u[..., 0], u[..., 1], u[..., 2]
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def gravity_directions(
    orientation, field: str = "orientation", per_reading: bool = False
) -> np.ndarray:
    """Unit gravity direction(s) in the sensor frame from rotations or directions.

    Parameters
    ----------
    orientation : array_like, shape (3, 3), (N, 3, 3), (3,) or (N, 3)
        Either sensor-to-world rotation matrices (world +z up; checked orthonormal to 1e-6)
        or gravity directions in the sensor frame (any non-zero length). A 3-D array is
        rotations, a 1-D array one direction; a 2-D array is one rotation, unless
        ``per_reading`` is set, when it is one direction per row.
    field : str
        Name used in errors.
    per_reading : bool
        Read a 2-D array as directions (N, 3), one per reading (so N = 3 is not ambiguous).

    Returns
    -------
    ndarray, shape (3,) or (N, 3)
        Unit vectors pointing down, sensor frame.

    Raises
    ------
    InputError
        Wrong shape, NaN/inf, a zero direction or a non-rotation matrix.
    """
    arr = finite_array(orientation, field)
    if arr.shape[-2:] == (3, 3) and (arr.ndim == 3 or (arr.ndim == 2 and not per_reading)):
        rotations = arr.reshape(-1, 3, 3)
        error = np.abs(np.einsum("nji,njk->nik", rotations, rotations) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(rotations)
        bad = (error > 1e-6) | (np.abs(det - 1.0) > 1e-6)
        if bad.any():
            i = int(np.argmax(bad))
            where = f"{field}[{i}]" if arr.ndim == 3 else field
            raise InputError(
                where,
                f"is not a rotation matrix (max |RᵀR − I| = {error[i]:.3g}, det = {det[i]:.6g})",
            )
        # u = Rᵀ (0, 0, −1): minus the third row of R.
        down = -rotations[:, 2, :]
        return down.reshape(arr.shape[:-1]) if arr.ndim == 3 else down[0]
    if arr.shape[-1:] == (3,) and arr.ndim in (1, 2):
        norms = np.linalg.norm(arr, axis=-1)
        if np.any(norms < 1e-12):
            i = int(np.argmax(np.atleast_1d(norms) < 1e-12))
            where = f"{field}[{i}]" if arr.ndim == 2 else field
            raise InputError(where, "gravity direction is the zero vector")
        return arr / norms[..., None]
    raise InputError(
        field,
        f"must be a rotation (3, 3) / (N, 3, 3) or a gravity direction (3,) / (N, 3); "
        f"got shape {arr.shape}",
    )


def _spread_deg(directions: np.ndarray) -> np.ndarray:
    """RMS spread (deg) of unit vectors about their mean, along principal axes, shape (3,)."""
    centred = directions - directions.mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    rms = np.zeros(3)
    rms[: singular.size] = singular / np.sqrt(directions.shape[0])
    # Chord length on the unit sphere → angle.
    return np.rad2deg(2.0 * np.arcsin(np.clip(rms / 2.0, 0.0, 1.0)))


def _condition(design: np.ndarray) -> float:
    scaled = design / np.linalg.norm(design, axis=0)
    singular = np.linalg.svd(scaled, compute_uv=False)
    return float(singular[0] / singular[-1]) if singular[-1] > 0 else float("inf")


def identify_ft(
    wrenches,
    orientations,
    gravity: float = STANDARD_GRAVITY,
    min_spread_deg: float = MIN_ORIENTATION_SPREAD_DEG,
) -> FTCalibration:
    """Identify sensor bias, tool mass and centre of mass from static readings.

    Parameters
    ----------
    wrenches : array_like, shape (N, 6)
        Contact-free static readings, sensor frame: fx, fy, fz (N), tx, ty, tz (N·m).
    orientations : array_like, shape (N, 3, 3) or (N, 3)
        Per reading, the sensor-to-world rotation (world +z up) or the gravity direction in
        the sensor frame (see :func:`gravity_directions`).
    gravity : float
        Gravitational acceleration (m/s²).
    min_spread_deg : float
        Required RMS spread (deg) of the gravity directions: along one axis for the force
        fit, along two for the torque fit.

    Returns
    -------
    FTCalibration
        Parameters (bias N / N·m, mass kg, centre of mass mm) and residuals.

    Raises
    ------
    InputError
        Fewer than 3 readings, NaN/inf, mismatched shapes, orientations that do not make
        every unknown observable (all the same, or only on one line such as up/down), an
        ill-conditioned fit, or a fitted mass <= 0 (a flipped sign convention).
    """
    wrench, down = _check_readings(wrenches, orientations)
    n = wrench.shape[0]
    g = finite_float(gravity, "gravity")
    spread = _check_spread(down, finite_float(min_spread_deg, "min_spread_deg"))
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    force_design = np.concatenate([eye, g * down[:, :, None]], axis=2).reshape(3 * n, 4)
    # Torque in N·m with q = m·c in kg·m: t = b_t − g [u]ₓ q.
    torque_design = np.concatenate([eye, -g * _skew(down)], axis=2).reshape(3 * n, 6)
    force_condition = _check_condition("force", force_design)
    torque_condition = _check_condition("torque", torque_design)
    force_solution, force_residual, force_cov = _solve(force_design, wrench[:, :3])
    torque_solution, torque_residual, torque_cov = _solve(torque_design, wrench[:, 3:])
    mass = float(force_solution[3])
    if not mass > 0.0:
        raise InputError(
            "wrench",
            f"the fitted tool mass is {mass:.4g} kg (<= 0): the readings must be the force on "
            f"the tool and the orientation's gravity must point down; check the signs",
        )
    q = torque_solution[3:]  # kg·m
    mass_se, com_se = _std_errors(mass, q, force_cov, torque_cov)
    params = FTParams(
        bias=np.concatenate([force_solution[:3], torque_solution[:3]]),
        mass=mass,
        com=q / mass * 1000.0,
    )
    return FTCalibration(
        params=params,
        force_residuals=force_residual.reshape(n, 3),
        torque_residuals=torque_residual.reshape(n, 3),
        force_rms=float(np.sqrt(np.mean(force_residual**2))),
        torque_rms=float(np.sqrt(np.mean(torque_residual**2))),
        mass_std_error=mass_se,
        com_std_error=com_se,
        orientation_spread_deg=spread,
        force_condition=force_condition,
        torque_condition=torque_condition,
    )


def _std_errors(mass: float, q: np.ndarray, force_cov, torque_cov) -> tuple[float, np.ndarray]:
    """Standard errors of the mass (kg) and of the centre of mass c = q / m (mm, shape
    (3,)) by first-order error propagation, from the two fits' covariances."""
    mass_se = float(np.sqrt(force_cov[3, 3]))
    q_se = np.sqrt(np.diag(torque_cov)[3:])
    return mass_se, 1000.0 * np.sqrt((q_se / mass) ** 2 + (q * mass_se / mass**2) ** 2)


def _check_readings(wrenches, orientations) -> tuple[np.ndarray, np.ndarray]:
    """The readings as ``(wrench (N, 6), gravity direction per reading (N, 3))``; at least
    3 readings, finite, one orientation per reading (InputError naming the field)."""
    wrench = finite_array(wrenches, "wrench")
    if wrench.ndim != 2 or wrench.shape[1] != 6:
        raise InputError(
            "wrench", f"must have shape (N, 6) (fx, fy, fz, tx, ty, tz); got {wrench.shape}"
        )
    n = wrench.shape[0]
    if n < 3:
        raise InputError(
            "readings",
            f"needs readings at >= 3 orientations (the torque fit has 6 unknowns: bias 3 + "
            f"mass·centre 3); got {n}",
        )
    down = gravity_directions(orientations, "orientation", per_reading=True)
    if down.ndim != 2 or down.shape[0] != n:
        raise InputError(
            "orientation",
            f"needs one orientation per reading ({n}); got shape {np.shape(orientations)}",
        )
    return wrench, down


def _check_spread(down: np.ndarray, min_spread: float) -> np.ndarray:
    """The RMS spread (deg) of the gravity directions, shape (3,); InputError unless it is
    >= ``min_spread`` along two independent directions (every unknown observable)."""
    spread = _spread_deg(down)
    spans = int(np.sum(spread >= min_spread))
    if spans < 2:
        described = {
            0: "(nearly) the same direction",
            1: "(nearly) a single line (e.g. only up and down)",
        }[spans]
        raise InputError(
            "orientation",
            f"needs readings at >= 3 orientations whose gravity directions differ by >= "
            f"{min_spread:g} deg in two independent directions (e.g. tool down, tilted about "
            f"x, tilted about y); got {down.shape[0]} readings with gravity directions along "
            f"{described} (RMS spread {spread[0]:.2g}, {spread[1]:.2g} deg)",
        )
    return spread


def _check_condition(name: str, design: np.ndarray) -> float:
    """The condition number of the ``name`` fit's design; InputError when ill-conditioned."""
    condition = _condition(design)
    if not condition < _MAX_CONDITION:
        raise InputError(
            "orientation",
            f"the {name} fit is ill-conditioned (condition number {condition:.3g}); use "
            f"orientations further apart",
        )
    return condition


def _solve(design: np.ndarray, readings: np.ndarray):
    """Least squares of ``design x = readings`` (readings (N, 3), flattened row by row):
    ``(x, residual (3N,), covariance of x)``, the covariance scaled by the residual
    variance (zero when the fit has no degrees of freedom left)."""
    rhs = readings.reshape(-1)
    solution, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    residual = rhs - design @ solution
    dof = design.shape[0] - design.shape[1]
    cov = np.linalg.inv(design.T @ design) * (residual @ residual / dof if dof else 0.0)
    return solution, residual, cov


def _params(params) -> FTParams:
    if isinstance(params, FTParams):
        return params
    if hasattr(params, "ft_sensor"):
        return FTParams.from_profile(params)
    raise InputError(
        "params", f"must be FTParams or a CalibrationProfile, got {type(params).__name__}"
    )


def compensate(wrench, orientation, params, gravity: float = STANDARD_GRAVITY) -> np.ndarray:
    """Remove bias and tool gravity from raw sensor readings: the contact wrench.

    Parameters
    ----------
    wrench : array_like, shape (6,) or (N, 6)
        Raw readings, sensor frame: fx, fy, fz (N), tx, ty, tz (N·m).
    orientation : array_like, shape (3, 3), (3,), (N, 3, 3), (1, 3, 3) or (N, 3)
        Sensor-to-world rotation (world +z up) or gravity direction in the sensor frame,
        one per reading or one for all. With a single wrench (6,), (3, 3) is a rotation;
        with wrenches (N, 6), a 2-D array is one direction per reading and one rotation for
        all is given as (1, 3, 3).
    params : FTParams or CalibrationProfile
        Bias, mass and centre of mass.
    gravity : float
        Gravitational acceleration (m/s²).

    Returns
    -------
    ndarray, shape (6,) or (N, 6)
        Contact wrench on the tool, sensor frame: force (N), torque about the sensor
        origin (N·m).

    Raises
    ------
    InputError
        Wrong shapes or NaN/inf.
    """
    p = _params(params)
    raw = finite_array(wrench, "wrench")
    if raw.shape[-1:] != (6,) or raw.ndim not in (1, 2):
        raise InputError("wrench", f"must have shape (6,) or (N, 6); got {raw.shape}")
    down = gravity_directions(orientation, "orientation", per_reading=raw.ndim == 2)
    if down.ndim == 2 and (raw.ndim == 1 or down.shape[0] not in (1, raw.shape[0])):
        raise InputError(
            "orientation",
            f"has {down.shape[0]} orientations for {raw.shape[0] if raw.ndim == 2 else 1} reading(s)",
        )
    weight = p.mass * finite_float(gravity, "gravity") * down  # N, sensor frame
    gravity_torque = np.cross(p.com / 1000.0, weight)  # N·m
    load = np.concatenate([weight, gravity_torque], axis=-1)
    return raw - p.bias - load


def to_process_forces(
    contact_wrench, rotation
) -> tuple[np.ndarray, np.ndarray] | tuple[float, float]:
    """Resolve a contact wrench into the normal and tangential grinding forces (docs/design.md §3).

    The contact force F acting on the tool is rotated into the process frame,
    ``F_p = R · F`` (y = feed, z = outward normal). Both outputs are components of the
    force the **tool exerts on the workpiece**, −F_p:

    * ``fn = F_p · z``: pressing the tool into the material pushes the material down
      (−z), so the material pushes the tool up (+z); fn > 0 while grinding.
    * ``ft = −F_p · y``: the force the tool exerts on the workpiece along the feed +y.
      With the simulator's Ft = μ·Fn this is positive in ordinary cutting, where the
      material resists the tool's feed (force on the tool along −y).

    The rotation is the fixed sensor-to-process calibration (the tilts v of compensation are
    fractions of a degree, so the sensor's extra tilt is neglected).

    Parameters
    ----------
    contact_wrench : array_like, shape (6,) or (N, 6), or (3,) / (N, 3) forces only
        Contact wrench on the tool in the sensor frame (N, N·m), e.g. from :func:`compensate`.
    rotation : array_like, shape (3, 3)
        Sensor-to-process rotation (``ft_sensor.rotation_to_process`` of the profile).

    Returns
    -------
    fn, ft : float or ndarray, shape (N,)
        Normal and tangential force (N).

    Raises
    ------
    InputError
        Wrong shapes, NaN/inf or a non-rotation matrix.
    """
    w = finite_array(contact_wrench, "contact_wrench")
    if w.shape[-1] not in (3, 6) or w.ndim not in (1, 2):
        raise InputError(
            "contact_wrench", f"must have shape (6,), (N, 6), (3,) or (N, 3); got {w.shape}"
        )
    r = finite_array(rotation, "rotation")
    if r.shape != (3, 3):
        raise InputError("rotation", f"must be 3×3, got {r.shape}")
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1.0) > 1e-6:
        raise InputError("rotation", "must be orthonormal with det +1")
    force_process = w[..., :3] @ r.T
    fn = force_process[..., 2]
    ft = -force_process[..., 1]
    if w.ndim == 1:
        return float(fn), float(ft)
    return fn, ft


def process_forces_from_raw(wrench, orientation, profile, gravity: float = STANDARD_GRAVITY):
    """Raw sensor wrench + orientation → (fn, ft) (N) with a profile's calibration.

    :func:`compensate` then :func:`to_process_forces`; what a session needs when the robot
    sends raw ``wrench`` instead of Fn/Ft.

    Parameters
    ----------
    wrench : array_like, shape (6,) or (N, 6)
        Raw readings, sensor frame (N, N·m).
    orientation : array_like, shape (3, 3), (3,), (N, 3, 3) or (N, 3)
        Sensor-to-world rotation (world +z up) or gravity direction in the sensor frame.
    profile : CalibrationProfile
    gravity : float
        m/s².

    Returns
    -------
    fn, ft : float or ndarray, shape (N,)
        Normal and tangential force (N), as in :func:`to_process_forces`.
    """
    contact = compensate(wrench, orientation, profile, gravity)
    return to_process_forces(contact, profile.sensor_rotation())
