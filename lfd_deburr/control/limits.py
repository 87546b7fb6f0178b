"""Safety limits on what a policy sends, and the one clamp that enforces them.

Every value a policy hands to a robot controller passes :class:`OutputClamp` as the last
thing :meth:`Policy.step <lfd_deburr.control.base.Policy.step>` does, whatever the control
law: DMP-L, DMP-AL, the force-control baselines. The human-skill policy's reference passes
:class:`ReferenceClamp` (the same :func:`bound`, on p and D_c) through the same guarded step
(:class:`~lfd_deburr.control.base.GuardedStep`). The bounds are on the *values sent*, after
every kinematic term, and per answer:

- ``|dz| <= max_dz`` and ``|dx| <= max_dz`` (mm);
- ``|dv| <= max_dv`` (deg);
- from one answer to the next, ``|Δdz|, |Δdx| <= max_rate · dt`` (mm) and
  ``|Δdv| <= max_dv_rate · dt`` (deg), with ``dt`` the session's *nominal* period: a
  controller applies one answer per cycle, so the client's clock cannot widen the step.

A clamped value is flagged ``clamped``. A law that returns a non-finite value is answered
with the previous correction and ``model_error``.

Defaults (finite: a session that states no limits is still bounded): 1 mm, 2 mm/s, 2 deg,
5 deg/s. The thesis's corrections are ≈ 0.1 mm and ≈ 0.3 deg, reached in tens of ms at
0.5 mm/s feed; 2 mm/s moves 8 µm per 4 ms cycle, enough to follow the force onto a part
and slow enough that a bad cycle cannot gouge it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lfd_deburr._validation import positive_float
from lfd_deburr.control.base import FLAG_BY_BITS, ZERO_CORRECTION, Correction, Flag
from lfd_deburr.errors import InputError

__all__ = [
    "Limits",
    "SkillLimits",
    "OutputClamp",
    "ReferenceClamp",
    "bound",
    "DEFAULT_LIMITS",
    "LIMIT_CEILINGS",
]

#: Largest value each limit may be set to (a typo must not disable a limit): mm, mm/s,
#: deg, deg/s, cycles. ``inf`` is allowed only through :meth:`Limits.unbounded`.
LIMIT_CEILINGS = {
    "max_dz": 10.0,
    "max_rate": 100.0,
    "max_dv": 10.0,
    "max_dv_rate": 100.0,
    "max_gap_cycles": 1000,
}

_CLAMPED = int(Flag.CLAMPED)
_MODEL_ERROR = int(Flag.MODEL_ERROR)
_new_correction = functools.partial(tuple.__new__, Correction)


def _check_gap_cycles(gap: Any) -> None:
    """``max_gap_cycles`` must be an integer 1 .. its ceiling (InputError naming it)."""
    top = LIMIT_CEILINGS["max_gap_cycles"]
    if isinstance(gap, bool) or not isinstance(gap, int) or not 1 <= gap <= top:
        raise InputError("max_gap_cycles", f"must be an integer 1 .. {top}, got {gap!r}")


@dataclass(frozen=True)
class Limits:
    """Safety limits of the corrections a policy sends.

    Attributes
    ----------
    max_dz : float
        Largest |dz| and |dx| sent (mm), > 0.
    max_rate : float
        Largest change of dz and of dx per second of nominal period (mm/s), > 0.
    max_dv : float
        Largest |dv| sent (deg), > 0.
    max_dv_rate : float
        Largest change of dv per second of nominal period (deg/s), > 0.
    max_gap_cycles : int
        A gap between measurements is integrated over at most this many nominal periods
        (the rest is dropped and the answer flagged ``gap``), >= 1.
    """

    max_dz: float = 1.0
    max_rate: float = 2.0
    max_dv: float = 2.0
    max_dv_rate: float = 5.0
    max_gap_cycles: int = 10

    def __post_init__(self) -> None:
        unbounded = getattr(self, "_unbounded", False)
        for name in ("max_dz", "max_rate", "max_dv", "max_dv_rate"):
            value = getattr(self, name)
            if unbounded and value == math.inf:
                continue
            value = positive_float(value, name)
            if value > LIMIT_CEILINGS[name]:
                raise InputError(name, f"must be <= {LIMIT_CEILINGS[name]}, got {value}")
            object.__setattr__(self, name, value)
        _check_gap_cycles(self.max_gap_cycles)

    @classmethod
    def unbounded(cls) -> Limits:
        """No magnitude or rate limit: for offline replay of recorded runs only, never for
        a policy whose answers reach a robot."""
        obj = cls.__new__(cls)
        object.__setattr__(obj, "_unbounded", True)
        for name in ("max_dz", "max_rate", "max_dv", "max_dv_rate"):
            object.__setattr__(obj, name, math.inf)
        object.__setattr__(obj, "max_gap_cycles", LIMIT_CEILINGS["max_gap_cycles"])
        obj.__post_init__()
        return obj


DEFAULT_LIMITS = Limits()


def bound(value: float, previous: float, max_abs: float, max_step: float) -> tuple[float, int]:
    """``value`` limited to ±max_step from ``previous``, then to ±max_abs.

    With ``|previous| <= max_abs`` both hold afterwards (the second clip moves the value
    toward ``previous``). Returns ``(value, bits)``, ``bits`` the ``clamped`` flag when a
    limit acted, else 0. Units: any one unit for all four arguments.
    """
    bits = 0
    if value - previous > max_step:
        value, bits = previous + max_step, _CLAMPED
    elif previous - value > max_step:
        value, bits = previous - max_step, _CLAMPED
    if value > max_abs:
        value, bits = max_abs, _CLAMPED
    elif value < -max_abs:
        value, bits = -max_abs, _CLAMPED
    return value, bits


class OutputClamp:
    """The last stage of every policy: bounds the corrections it sends (see module doc).

    Parameters
    ----------
    limits : Limits
        The bounds.
    dt : float
        Nominal control period (s): the per-answer steps are ``max_rate · dt`` (mm) and
        ``max_dv_rate · dt`` (deg).

    ``apply(c, extra_bits)`` takes the law's :class:`Correction` and flag bits to add (int)
    and returns the correction to send; the clamp remembers what it sent (``last()``);
    ``reset(start=ZERO_CORRECTION)`` makes ``start`` the correction sent last.
    """

    __slots__ = ("limits", "dt", "apply", "reset", "last")

    def __init__(self, limits: Limits, dt: float):
        self.limits = limits
        self.dt = positive_float(dt, "dt")
        self._compile()

    def bounds(self) -> tuple[float, float, float, float]:
        """``(max_dz, max_dv, step_z, step_v)``: the magnitude bounds (mm, deg) and the
        per-answer steps (mm, deg) this clamp applies, computed once (also what a compiled
        twin of the clamp, :mod:`lfd_deburr.cell.cycle`, is built from)."""
        lim = self.limits
        return lim.max_dz, lim.max_dv, lim.max_rate * self.dt, lim.max_dv_rate * self.dt

    def _compile(self) -> None:
        max_dz, max_dv, step_z, step_v = self.bounds()
        new, flags_by_bits, bound_ = _new_correction, FLAG_BY_BITS, bound
        pz = pv = px = 0.0  # what was sent last (mm, deg, mm)
        sent = Correction()

        def clamp(c: Correction, extra: int) -> Correction:
            nonlocal pz, pv, px, sent
            dz, dv, dx, flags = c
            # x − x is 0.0 for a finite float, NaN for NaN/±inf: one test for all three
            if (dz - dz) + (dv - dv) + (dx - dx) != 0.0:
                return new((pz, pv, px, flags_by_bits[_MODEL_ERROR | extra]))
            bits = extra
            if not (-max_dz <= dz <= max_dz and pz - step_z <= dz <= pz + step_z):
                dz, b = bound_(dz, pz, max_dz, step_z)
                bits |= b
            if not (-max_dv <= dv <= max_dv and pv - step_v <= dv <= pv + step_v):
                dv, b = bound_(dv, pv, max_dv, step_v)
                bits |= b
            if not (-max_dz <= dx <= max_dz and px - step_z <= dx <= px + step_z):
                dx, b = bound_(dx, px, max_dz, step_z)
                bits |= b
            pz, pv, px = dz, dv, dx
            if bits:
                c = new((dz, dv, dx, flags_by_bits[int(flags) | bits]))
            sent = c
            return c

        def reset(start: Correction = ZERO_CORRECTION) -> None:
            nonlocal pz, pv, px, sent
            pz, pv, px = start[0], start[1], start[2]
            sent = start

        def last() -> Correction:
            return sent

        self.apply = clamp
        self.reset = reset
        self.last = last


@dataclass(frozen=True)
class SkillLimits:
    """Bounds of the reference the human-skill policy sends (its p and D_c are positions,
    not offsets: they are bounded in change per answer, D_c also in magnitude).

    Attributes
    ----------
    max_depth : float
        Largest |D_c| (mm), > 0.
    max_depth_rate : float
        Largest change of D_c per second of nominal period, and largest |Ḋ_c| (mm/s), > 0.
    max_feed_rate : float
        Largest change of p per second of nominal period, and largest |ṗ| (mm/s), > 0.
    max_gap_cycles : int
        A gap between measurements is integrated over at most this many nominal periods.
    """

    max_depth: float = 2.0
    max_depth_rate: float = 5.0
    max_feed_rate: float = 50.0
    max_gap_cycles: int = 10

    def __post_init__(self) -> None:
        ceilings = {"max_depth": 10.0, "max_depth_rate": 100.0, "max_feed_rate": 1000.0}
        for name, ceiling in ceilings.items():
            value = positive_float(getattr(self, name), name)
            if value > ceiling:
                raise InputError(name, f"must be <= {ceiling:g}, got {value:g}")
            object.__setattr__(self, name, value)
        _check_gap_cycles(self.max_gap_cycles)


class ReferenceClamp:
    """The last stage of the human-skill policy: bounds the reference it sends.

    Per answer, with ``dt`` the nominal period: ``|Δp| <= max_feed_rate · dt``, ``|ΔD_c| <=
    max_depth_rate · dt`` and ``|D_c| <= max_depth`` (mm); ``|ṗ| <= max_feed_rate`` and
    ``|Ḋ_c| <= max_depth_rate`` (mm/s); each by :func:`bound`, flagged ``clamped`` where it
    acted. A non-finite reference is answered with the one sent last and ``model_error``.

    Parameters
    ----------
    limits : SkillLimits
        The bounds.
    dt : float
        Nominal control period (s).
    new : callable
        Builds the answer from ``(p, dc, p_rate, dc_rate, flags, phase)`` (the skill's
        reference type, which lives above this package).

    ``apply(ref, extra_bits)``, ``reset(start)`` and ``last()`` as for :class:`OutputClamp`;
    the fields of ``ref`` are ``p, dc, p_rate, dc_rate, flags, phase``.
    """

    __slots__ = ("limits", "dt", "apply", "reset", "last")

    def __init__(self, limits: SkillLimits, dt: float, new: Callable[[tuple[Any, ...]], Any]):
        self.limits = limits
        self.dt = positive_float(dt, "dt")
        self._compile(new)

    def _compile(self, new: Callable[[tuple[Any, ...]], Any]) -> None:
        lim = self.limits
        max_dc, max_p_rate, max_dc_rate = lim.max_depth, lim.max_feed_rate, lim.max_depth_rate
        step_p, step_dc = max_p_rate * self.dt, max_dc_rate * self.dt
        flags_by_bits, bound_, inf = FLAG_BY_BITS, bound, math.inf
        sent = new((0.0, 0.0, 0.0, 0.0, Flag.NONE, 0.0))
        lp = ldc = 0.0  # p and D_c sent last (mm)

        def clamp(ref: Any, extra: int) -> Any:
            nonlocal sent, lp, ldc
            p, dc, p_rate, dc_rate, flags, phase = ref
            if (p - p) + (dc - dc) + (p_rate - p_rate) + (dc_rate - dc_rate) != 0.0:
                last = sent
                held = (last[0], last[1], last[2], last[3])
                return new((*held, flags_by_bits[_MODEL_ERROR | extra], last[5]))
            # each test is the condition under which bound() changes the value: the same
            # answers as calling it on every field, without four calls per cycle
            bits = extra
            if p - lp > step_p or lp - p > step_p:
                p, b = bound_(p, lp, inf, step_p)
                bits |= b
            if dc - ldc > step_dc or ldc - dc > step_dc or dc > max_dc or dc < -max_dc:
                dc, b = bound_(dc, ldc, max_dc, step_dc)
                bits |= b
            if p_rate > max_p_rate or p_rate < -max_p_rate:
                p_rate, b = bound_(p_rate, 0.0, max_p_rate, inf)
                bits |= b
            if dc_rate > max_dc_rate or dc_rate < -max_dc_rate:
                dc_rate, b = bound_(dc_rate, 0.0, max_dc_rate, inf)
                bits |= b
            if bits:
                ref = new((p, dc, p_rate, dc_rate, flags_by_bits[int(flags) | bits], phase))
            sent, lp, ldc = ref, p, dc
            return ref

        def reset(start: Any) -> None:
            nonlocal sent, lp, ldc
            sent, lp, ldc = start, start[0], start[1]

        def last() -> Any:
            return sent

        self.apply = clamp
        self.reset = reset
        self.last = last
