"""Process-frame corrections ↔ the controller's correction frame; raw wrench → (fn, ft).

A policy's correction (docs/design.md §3, §4.4) is ``dz``, ``dx`` (mm) and ``dv`` (deg): the robot's
rotation origin O moves by (dx, 0, dz) in the process frame and the tool tilts by dv in the
x–z plane, positive from +x toward +z — a right-hand rotation about +y by −dv. The
controller applies a correction as a translation of *its* TCP and a rotation about it:

- ``tcp="origin"``: the controller's TCP is O; the translation is (dx, 0, dz);
- ``tcp="tip"``: the controller's TCP is the tool tip, at the tool offset (d_x, d_z) from O;
  the translation is the tip's displacement, (dx, dz) − tip_compensation(dv, d_x, d_z).

Both are expressed in the correction frame (the robot base or the tool frame) through the
rotation ``process_to_frame`` (``v_frame = R · v_process``): for the base frame this is
the calibration profile's workpiece rotation inverted (``scanner.to_workpiece`` maps
base-frame points into the process frame when the corners were touched by the robot); for
the tool frame it is the tool's orientation relative to the process frame. The rotation is
written as KUKA A, B, C (deg; R = Rz(A)·Ry(B)·Rx(C)), or for EGM as Euler x, y, z (deg,
the same matrix).

The library does not read calibration files: the numbers come in as plain values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lfd_deburr.control.compensator import tip_compensation
from lfd_deburr.errors import InputError

__all__ = ["CorrectionFrame", "euler_zyx", "rotation_zyx", "WrenchToForces"]

_DEG = math.pi / 180.0


def rotation_zyx(a: float, b: float, c: float) -> np.ndarray:
    """R = Rz(a)·Ry(b)·Rx(c), angles in deg (KUKA A, B, C)."""
    ca, sa = math.cos(a * _DEG), math.sin(a * _DEG)
    cb, sb = math.cos(b * _DEG), math.sin(b * _DEG)
    cc, sc = math.cos(c * _DEG), math.sin(c * _DEG)
    return np.array(
        [
            [ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc],
            [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc],
            [-sb, cb * sc, cb * cc],
        ]
    )


def euler_zyx(r: np.ndarray) -> tuple[float, float, float]:
    """(A, B, C) in deg with R = Rz(A)·Ry(B)·Rx(C)."""
    b = math.asin(max(-1.0, min(1.0, -float(r[2, 0]))))
    a = math.atan2(float(r[1, 0]), float(r[0, 0]))
    c = math.atan2(float(r[2, 1]), float(r[2, 2]))
    return a / _DEG, b / _DEG, c / _DEG


def _tilt(dv: float) -> np.ndarray:
    """Process-frame rotation of a tilt dv (deg): +x toward +z, i.e. Ry(−dv)."""
    c, s = math.cos(dv * _DEG), math.sin(dv * _DEG)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def _rotation(value, field: str) -> np.ndarray:
    r = np.asarray(value, dtype=float)
    if r.shape != (3, 3) or not np.isfinite(r).all():
        raise InputError(field, f"must be a finite 3×3 matrix, got shape {r.shape}")
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(r) - 1.0) > 1e-6:
        raise InputError(field, "must be a rotation (orthonormal, det +1)")
    return r


@dataclass(frozen=True)
class CorrectionFrame:
    """How a process-frame correction reads in the controller's correction frame.

    Parameters
    ----------
    process_to_frame : array_like (3, 3)
        ``v_frame = R · v_process``.
    tcp : {"origin", "tip"}
        Where the controller's TCP is (see the module doc).
    tool_offset : (float, float)
        (d_x, d_z) of the tool tip from the rotation origin (mm), process frame.
    """

    process_to_frame: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    tcp: str = "origin"
    tool_offset: tuple = (0.0, 0.0)

    def __post_init__(self):
        r = _rotation(self.process_to_frame, "process_to_frame")
        object.__setattr__(self, "process_to_frame", tuple(map(tuple, r.tolist())))
        object.__setattr__(self, "_r", r)
        if self.tcp not in ("origin", "tip"):
            raise InputError("tcp", f"must be 'origin' or 'tip', got {self.tcp!r}")
        off = tuple(float(v) for v in self.tool_offset)
        if len(off) != 2 or not all(math.isfinite(v) for v in off):
            raise InputError("tool_offset", "must be two finite numbers (mm)")
        object.__setattr__(self, "tool_offset", off)

    @classmethod
    def base_from_workpiece(cls, to_workpiece, tcp: str = "origin", tool_offset=(0.0, 0.0)):
        """The base frame from a 4×4 base→process transform (the profile's
        ``scanner.to_workpiece`` when the robot measured the corners)."""
        t = np.asarray(to_workpiece, dtype=float)
        if t.shape != (4, 4):
            raise InputError("to_workpiece", f"must be 4×4, got {t.shape}")
        return cls(_rotation(t[:3, :3], "to_workpiece").T, tcp, tool_offset)

    def pose(self, dz: float, dv: float, dx: float):
        """``(R (3, 3), t (3,))`` of the correction in the frame (t in mm)."""
        r = self._r
        if self.tcp == "tip":
            kx, kz = tip_compensation(dv, *self.tool_offset)
            tx, tz = dx - kx, dz - kz
        else:
            tx, tz = dx, dz
        t = r @ np.array([tx, 0.0, tz])
        rot = r @ _tilt(dv) @ r.T
        return rot, t

    def to_frame(
        self,
        dz: float,
        dv: float,
        dx: float,
        _sin=math.sin,
        _cos=math.cos,
        _atan2=math.atan2,
        _asin=math.asin,
    ) -> tuple:
        """(X, Y, Z, A, B, C): mm and deg, R = Rz(A)·Ry(B)·Rx(C).

        The per-cycle path: plain floats (a 3×3 numpy product costs more than the whole
        answer); :meth:`pose` is the same in numpy, and a test keeps them equal."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.process_to_frame
        a = dv * _DEG
        c, s = _cos(a), _sin(a)
        if self.tcp == "tip":
            d_x, d_z = self.tool_offset
            tx = dx - (d_x * (1.0 - c) + d_z * s)
            tz = dz - (-d_x * s + d_z * (1.0 - c))
        else:
            tx, tz = dx, dz
        # M = R · T(dv) with T = [[c, 0, -s], [0, 1, 0], [s, 0, c]]; rot = M · Rᵀ
        m00, m01, m02 = r00 * c + r02 * s, r01, r02 * c - r00 * s
        m10, m11, m12 = r10 * c + r12 * s, r11, r12 * c - r10 * s
        m20, m21, m22 = r20 * c + r22 * s, r21, r22 * c - r20 * s
        q00 = m00 * r00 + m01 * r01 + m02 * r02
        q10 = m10 * r00 + m11 * r01 + m12 * r02
        q20 = m20 * r00 + m21 * r01 + m22 * r02
        q21 = m20 * r10 + m21 * r11 + m22 * r12
        q22 = m20 * r20 + m21 * r21 + m22 * r22
        b = -q20
        b = 1.0 if b > 1.0 else (-1.0 if b < -1.0 else b)
        return (
            r00 * tx + r02 * tz,
            r10 * tx + r12 * tz,
            r20 * tx + r22 * tz,
            _atan2(q10, q00) / _DEG,
            _asin(b) / _DEG,
            _atan2(q21, q22) / _DEG,
        )

    def from_frame(self, x: float, y: float, z: float, a: float, b: float, c: float) -> tuple:
        """The process-frame (dz, dv, dx) of a correction given in the frame (inverse of
        :meth:`to_frame` for corrections that are a tilt in the x–z plane)."""
        r = self._r
        rot_p = r.T @ rotation_zyx(a, b, c) @ r
        dv = math.atan2(float(rot_p[2, 0]), float(rot_p[0, 0])) / _DEG
        tp = r.T @ np.array([x, y, z])
        tx, tz = float(tp[0]), float(tp[2])
        if self.tcp == "tip":
            kx, kz = tip_compensation(dv, *self.tool_offset)
            tx, tz = tx + kx, tz + kz
        return tz, dv, tx

    def needed_axes(self) -> tuple:
        """The components (of X Y Z A B C) a unit dz, dv or dx moves in this frame."""
        moved = np.zeros(6, dtype=bool)
        for probe in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)):
            moved |= np.abs(np.array(self.to_frame(*probe))) > 1e-9
        return tuple(n for n, m in zip("XYZABC", moved) if m)


class WrenchToForces:
    """Raw sensor wrench (N, N·m) → (fn, ft) (N): bias and tool gravity removed, rotated into
    the process frame (the same model as :mod:`calibration.ft`, with plain values).

    Parameters
    ----------
    rotation_to_process : (3, 3)
        Sensor → process rotation.
    bias : 6 numbers
        fx fy fz (N), tx ty tz (N·m).
    tool_mass : float
        kg.
    tool_com : 3 numbers
        mm, sensor frame.
    gravity_in_sensor : 3 numbers
        The gravity direction (down) in the sensor frame during the pass (normalised).
    gravity : float
        m/s².
    """

    def __init__(
        self,
        rotation_to_process=np.eye(3),
        bias=(0.0,) * 6,
        tool_mass=0.0,
        tool_com=(0.0, 0.0, 0.0),
        gravity_in_sensor=(0.0, 0.0, -1.0),
        gravity=9.80665,
    ):
        r = _rotation(rotation_to_process, "rotation_to_process")
        down = np.asarray(gravity_in_sensor, dtype=float)
        if down.shape != (3,) or not np.isfinite(down).all() or np.linalg.norm(down) == 0.0:
            raise InputError("gravity_in_sensor", "must be a non-zero 3-vector")
        down = down / np.linalg.norm(down)
        weight = float(tool_mass) * float(gravity) * down
        torque = np.cross(np.asarray(tool_com, dtype=float) / 1000.0, weight)
        offset = np.asarray(bias, dtype=float) + np.concatenate([weight, torque])
        self._f0 = offset[:3].tolist()
        # only the process z and y rows are needed: fn = (R f)_z, ft = −(R f)_y
        self._rz = r[2].tolist()
        self._ry = r[1].tolist()
        self._of_force = self.of_counts(1.0)

    def of_counts(self, counts_per_force: float) -> Callable[[float, float, float], tuple]:
        """The same map specialised for raw sensor counts: ``f(cx, cy, cz) → (fn, ft)`` with
        the force ``c / counts_per_force`` (N) — the bridge's per-record path (one closure,
        no wrench tuple)."""
        scale, (f0x, f0y, f0z), (rz0, rz1, rz2), (ry0, ry1, ry2) = self.count_coefficients(
            counts_per_force
        )

        def forces(cx: float, cy: float, cz: float) -> tuple[float, float]:
            fx = cx * scale - f0x
            fy = cy * scale - f0y
            fz = cz * scale - f0z
            return rz0 * fx + rz1 * fy + rz2 * fz, -(ry0 * fx + ry1 * fy + ry2 * fz)

        return forces

    def count_coefficients(self, counts_per_force: float) -> tuple:
        """``(scale, f0, rz, ry)`` of :meth:`of_counts`: N per count, the force offset (bias
        and tool weight, 3 values, N) and the process z and y rows of the rotation, with
        ``fn = rz · (c · scale − f0)`` and ``ft = −(ry · (c · scale − f0))`` — what a
        compiled twin of the map (:mod:`lfd_deburr.cell.cycle`) is built from."""
        return 1.0 / float(counts_per_force), tuple(self._f0), tuple(self._rz), tuple(self._ry)

    def __call__(self, wrench) -> tuple[float, float]:
        """``(fn, ft)`` (N) of a raw wrench (fx fy fz in N, then torques, unused)."""
        return self._of_force(wrench[0], wrench[1], wrench[2])
