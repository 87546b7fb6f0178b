"""DMP-L and DMP-AL: first-order force-driven deflection compensators (thesis 3.19, 6.4–6.9).

Per control cycle, with the measured normal force Fn (N):

    τ_z ż0 = α_z (g_z − z0) + f_grind,z(Fn)          (deflection state z0, mm)
    τ_v v̇  = α_v (g_v − v)  + f_grind,v(Fn)          (deviation state v, deg; DMP-AL only)

integrated *exactly* with the force held over the cycle (zero-order hold):
``s ← s_ss + (s − s_ss) · exp(−α dt / τ)``, ``s_ss = g + f / α``, stable for any dt. With
``α = 1, g = 0`` the steady state is the predicted deflection δ̂ (deviation θ̂) and the tool-tip
correction is ``dz_tip = −z0``, ``dv = −v`` (docs/design.md §3–4.4).

Forces outside the training range follow the rule in the force tables
(:mod:`lfd_deburr.force_models.table`: hold or extrapolate up to the force limit, flagged
``extrapolating``). At or above the force limit the law asks for zero correction — the
states are set to 0, not decayed with τ — and is flagged ``force_limit``; the output clamp
then brings the values sent back to zero at the session's rate limit.

Tilting the robot by ``dv`` about its own origin moves the tool tip, which sits at
``p = (d_x, d_z)`` (mm) from that origin. With ``R(a)`` the rotation by ``a`` in the x–z
plane positive from +x toward +z (docs/design.md §3; about +y by the right-hand rule this is −a),
``R(a) p = (d_x cos a − d_z sin a, d_x sin a + d_z cos a)``, and the translation that keeps
the tip in place is ``p − R(a) p``:

    Δx = d_x (1 − cos a) + d_z sin a         Δz = −d_x sin a + d_z (1 − cos a)

(:func:`tip_compensation`; the test ``test_pure_rotation_keeps_tool_tip`` proves it). The
correction sent is ``dz = dz_tip + Δz``, ``dx = Δx``, ``dv = a``. The session's limits bound
the values *sent* (:mod:`lfd_deburr.control.limits`, applied by :meth:`Policy.step`); the
tilt is limited here first, by the same rule, so that the kinematic term is computed for the
tilt the robot actually receives.

The exact first-order step is :func:`first_order_step`; the per-cycle law of
:class:`DeflectionCompensator` is that same step specialised once per policy into a closure
over local constants, because every attribute look-up and call counts when the whole cycle
has a budget of a few microseconds. ``test_compensator_matches_first_order_step`` holds the
two together.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

from lfd_deburr._validation import finite_float, positive_float
from lfd_deburr.control.base import FLAG_BY_BITS, Correction, Flag, Policy
from lfd_deburr.control.limits import Limits, bound
from lfd_deburr.errors import InputError
from lfd_deburr.force_models.table import ForceTable

__all__ = ["Limits", "DeflectionCompensator", "first_order_step", "tip_compensation"]

#: Largest plausible tool-tip offset from the robot's rotation origin (mm): a spindle on a
#: flange sits well inside a metre; 2 m catches a unit mistake (m for mm) and typos.
MAX_TOOL_OFFSET = 2000.0

_INF = float("inf")
# Plain ints: IntFlag arithmetic is too slow for the per-cycle path (benchmarks/README.md).
_FORCE_LIMIT = int(Flag.FORCE_LIMIT)
_EXTRAPOLATING = int(Flag.EXTRAPOLATING)
_UNCERTAIN = int(Flag.UNCERTAIN)
# tuple.__new__ builds the same object as NamedTuple's slower __new__ (benchmarks/README.md).
_new_correction = functools.partial(tuple.__new__, Correction)


def tip_compensation(
    dv: float,
    d_x: float,
    d_z: float,
    _rad: float = math.pi / 180.0,
    _cos: Callable[[float], float] = math.cos,
    _sin: Callable[[float], float] = math.sin,
) -> tuple[float, float]:
    """Translation (Δx, Δz) in mm that keeps the tool tip fixed when the robot tilts by dv.

    Parameters
    ----------
    dv : float
        Tilt (deg), positive from +x toward +z.
    d_x, d_z : float
        Tool-tip offset from the robot's rotation origin (mm), process frame.
    """
    a = dv * _rad
    c, s = _cos(a), _sin(a)
    return d_x * (1.0 - c) + d_z * s, -d_x * s + d_z * (1.0 - c)


def first_order_step(
    state: float, f: float, elapsed: float, tau: float, alpha: float = 1.0, goal: float = 0.0
) -> float:
    """One exact step of ``τ ṡ = α (g − s) + f`` with ``f`` held over ``elapsed`` (s).

    ``s ← s_ss + (s − s_ss) exp(−α elapsed / τ)`` with ``s_ss = g + f / α``; stable for any
    step length. Units: ``s``, ``g`` and ``f / α`` share one unit (mm or deg), τ in s.
    """
    target = goal + f / alpha
    return target + (state - target) * math.exp(-alpha * elapsed / tau)


class DeflectionCompensator(Policy):
    """DMP-L (``angular=False``) or DMP-AL (``angular=True``) as a :class:`Policy`.

    Parameters
    ----------
    deflection : ForceTable
        f_grind,z: predicted deflection δ̂ (mm) from force (N).
    dt : float
        Nominal control period (s).
    tau_z, alpha_z : float
        Time constant (s) and gain of the deflection system; steady state ``f / α_z``.
    deviation : ForceTable, optional
        f_grind,v: predicted deviation θ̂ (deg) from force (N); required for DMP-AL.
    tau_v, alpha_v : float
        Time constant (s, ``tau_z`` by default) and gain of the deviation system.
    tool_offset : (float, float)
        Tool-tip offset (d_x, d_z) from the robot's rotation origin (mm).
    limits : Limits, optional
        Bounds of the corrections sent (:mod:`lfd_deburr.control.limits`).
    angular : bool
        Compensate the angular deviation too (DMP-AL).

    Attributes
    ----------
    state : tuple[float, float]
        The deflection state z0 (mm) and deviation state v (deg) now.
    """

    def __init__(
        self,
        deflection: ForceTable,
        dt: float,
        tau_z: float,
        alpha_z: float = 1.0,
        deviation: ForceTable | None = None,
        tau_v: float | None = None,
        alpha_v: float = 1.0,
        tool_offset: tuple[float, float] = (0.0, 0.0),
        limits: Limits | None = None,
        angular: bool = True,
    ) -> None:
        super().__init__(dt, limits)
        if angular and deviation is None:
            raise InputError("deviation", "DMP-AL needs a deviation model (f_grind,v)")
        self.name = "dmp-al" if angular else "dmp-l"
        self.deflection = deflection
        self.deviation = deviation if angular else None
        self.tau_z = positive_float(tau_z, "tau_z")
        self.alpha_z = positive_float(alpha_z, "alpha_z")
        self.tau_v = positive_float(tau_z if tau_v is None else tau_v, "tau_v")
        self.alpha_v = positive_float(alpha_v, "alpha_v")
        d_x, d_z = tool_offset
        self.d_x = _tool_offset(d_x, "tool_offset.dx")
        self.d_z = _tool_offset(d_z, "tool_offset.dz")
        self._reset()

    @property
    def state(self) -> tuple[float, float]:
        return self._read_state()

    def _reset(self) -> None:
        # a fresh closure is fresh state (z0 = v = 0); the guard calls it directly
        self._compiled, self._read_state = self._compile()
        self._step_law = self._compiled

    def law_constants(self) -> dict[str, float]:
        """The numbers the per-cycle law uses, computed once from the parameters (s⁻¹, mm,
        deg, N): what :meth:`_compile` closes over, and what a compiled twin of the law
        (:mod:`lfd_deburr.cell.cycle`) is built from, so both use the same values.

        Keys: ``dt``; ``rate_z``, ``rate_v`` (α/τ, s⁻¹); ``inv_alpha_z``, ``inv_alpha_v``;
        ``decay_z``, ``decay_v`` (exp(−α dt/τ)); ``d_x``, ``d_z`` (mm); ``max_dv`` and
        ``step_v`` (deg, the tilt's bounds per answer); ``fn_lo``, ``fn_hi``,
        ``force_limit``, ``ft_hi`` (N; ``ft_hi`` inf for a one-input model);
        ``std_threshold`` (inf without a predictive std); ``angular`` (1.0 or 0.0)."""
        table_z = self.deflection
        rate_z, rate_v = self.alpha_z / self.tau_z, self.alpha_v / self.tau_v
        fn_lo, fn_hi = table_z.valid_fn_range
        lim = self.limits
        return {
            "dt": self.dt,
            "rate_z": rate_z,
            "rate_v": rate_v,
            "inv_alpha_z": 1.0 / self.alpha_z,
            "inv_alpha_v": 1.0 / self.alpha_v,
            "decay_z": math.exp(-rate_z * self.dt),
            "decay_v": math.exp(-rate_v * self.dt),
            "d_x": self.d_x,
            "d_z": self.d_z,
            "max_dv": lim.max_dv,
            "step_v": lim.max_dv_rate * self.dt,
            "fn_lo": float(fn_lo),
            "fn_hi": float(fn_hi),
            "force_limit": table_z.force_limit,
            "ft_hi": table_z.valid_ft_hi if table_z.two_inputs else _INF,
            "std_threshold": table_z.std_threshold,
            "angular": 1.0 if self.deviation is not None else 0.0,
        }

    def _compile(
        self,
    ) -> tuple[Callable[[float, float, float], Correction], Callable[[], tuple[float, float]]]:
        """Build the per-cycle law as a closure over local constants and state cells."""
        table_z, table_v = self.deflection, self.deviation
        f_z = table_z.evaluate
        f_v = table_v.evaluate if table_v is not None else None
        angular = table_v is not None
        k = self.law_constants()
        dt = k["dt"]
        rate_z, rate_v = k["rate_z"], k["rate_v"]
        inv_alpha_z, inv_alpha_v = k["inv_alpha_z"], k["inv_alpha_v"]
        decay_z, decay_v = k["decay_z"], k["decay_v"]
        d_x, d_z = k["d_x"], k["d_z"]
        has_offset = d_x != 0.0 or d_z != 0.0
        max_dv, step_v = k["max_dv"], k["step_v"]  # the tilt's bounds per answer
        fn_lo, fn_hi = k["fn_lo"], k["fn_hi"]
        force_limit, ft_hi = k["force_limit"], k["ft_hi"]
        std_threshold, std_z = k["std_threshold"], table_z.std
        has_std = std_threshold != _INF
        exp, flags_by_bits, new, tip = math.exp, FLAG_BY_BITS, _new_correction, tip_compensation
        z0 = v = 0.0  # deflection (mm) and deviation (deg) states, g = 0
        dv_prev = 0.0  # the tilt sent last (deg), for its rate bound

        def step(elapsed: float, fn: float, ft: float) -> Correction:
            nonlocal z0, v, dv_prev
            if fn >= force_limit:
                # The law asks for no correction at all (the state restarts from 0): the
                # output clamp brings what is sent back to 0 at the session's rate limit,
                # within max_dz / max_rate (max_dv / max_dv_rate for the tilt).
                z0 = v = 0.0
                if not angular:
                    return new((0.0, 0.0, 0.0, flags_by_bits[_FORCE_LIMIT]))
                flags = _FORCE_LIMIT
            else:
                if fn < fn_lo or fn > fn_hi or ft > ft_hi:
                    flags = _EXTRAPOLATING
                else:
                    flags = 0
                if has_std and std_z(fn, ft) > std_threshold:
                    flags |= _UNCERTAIN
                nominal = elapsed == dt
                # first_order_step, specialised: target = f/α, decay = exp(−α elapsed / τ).
                target = f_z(fn, ft) * inv_alpha_z
                z0 = target + (z0 - target) * (decay_z if nominal else exp(-rate_z * elapsed))
                if not angular:
                    return new((-z0, 0.0, 0.0, flags_by_bits[flags]))
                target = f_v(fn, ft) * inv_alpha_v  # type: ignore[misc]  # angular: f_v set
                v = target + (v - target) * (decay_v if nominal else exp(-rate_v * elapsed))
            dz = -z0
            dv, bits_v = bound(-v, dv_prev, max_dv, step_v)
            dv_prev = dv
            flags |= bits_v
            if not has_offset:
                return new((dz, dv, 0.0, flags_by_bits[flags]))
            shift_x, shift_z = tip(dv, d_x, d_z)
            return new((dz + shift_z, dv, shift_x, flags_by_bits[flags]))

        def read_state() -> tuple[float, float]:
            return z0, v

        return step, read_state

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        """The law: the closure :meth:`_compile` built in ``__init__`` / :meth:`reset`.
        :meth:`step` calls that closure directly (``self._step_law``); this method is the same
        law for callers of the :class:`Policy` interface and never calls itself."""
        return self._compiled(elapsed, fn, ft)


def _tool_offset(value: Any, field: str) -> float:
    """A tool-tip offset coordinate (mm), finite and within ±:data:`MAX_TOOL_OFFSET`."""
    out = finite_float(value, field)
    if abs(out) > MAX_TOOL_OFFSET:
        raise InputError(field, f"must be within ±{MAX_TOOL_OFFSET:g} mm, got {out:g}")
    return out
