"""Force-control baselines behind the :class:`~lfd_deburr.control.base.Policy` interface.

Citations [1]–[5] are the numbered references of docs/design.md (References).

The processes the DMP compensators are compared against (docs/design.md §5): PID normal-force
control and linear ADRC (thesis 7.3, after Donder), switching position/force control
([2], eqs. 3.21–3.25) and position-based impedance, i.e. admittance, control
([3], eqs. 15–18). Each turns the measured normal force into a normal offset
``dz`` (mm); ``dv = dx = 0``.

Conventions shared by all of them (docs/design.md §3): z is the outward normal, so a force above
its reference must *raise* the tool (dz > 0) and a force below it must push the tool into
the material (dz < 0). The sources write their laws along the inward normal (the direction
the tool pushes); every law below is restated in this frame.

Two safeguards every baseline has, because a force loop is blind before contact (a force
reference in air would drive the tool down without end):

- ``contact_force`` (N): below it the tool is taken to be in air; the controller's
  integrators are frozen and it holds its last offset (approach phase);
- ``max_offset`` (mm): |dz| is clamped to it (and to the session's ``limits.max_dz``, so
  the anti-windup acts at the bound the robot really gets) and flagged ``CLAMPED``.

Like every policy, what a baseline sends passes the output clamp of its ``limits``
(:mod:`lfd_deburr.control.limits`). Every parameter has a plausible range
(``_ranges``, units as in each class's doc); a value outside it is refused by name.

Default force reference: **24.75 N** = k_c · h0 for the standard 450 µm profile with the
simulator's default cell (k_c = 55 N/mm): the force at which a force-held pass leaves the
straight 450 µm surface at z = 0, i.e. the force the ideal compensator holds there (thesis
Table 7.2: 24.67 N with DMP). Thesis 7.3 used 7.5 N and 10 N on Donder's cell; against
this plant 7.5 N would remove only 7.5 / 55 = 0.14 mm of the 0.45 mm.

The plant seen by these loops is, to first order, static: Fn ≈ k_eff (h − dz) with
k_eff = k_c K_z / (k_c + K_z) ≈ 46 N/mm by default, acted on one cycle late. Default gains
are chosen against it at dt = 4 ms (see each class).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

from lfd_deburr._validation import finite_float, nonnegative_float, positive_float
from lfd_deburr.control.base import Correction, Flag, Policy
from lfd_deburr.control.gains import (
    ADMITTANCE,
    ADRC,
    CONTACT,
    DEFAULT_PLANT_GAIN,
    PID,
    SWITCHING,
    gain_specs,
)
from lfd_deburr.control.limits import Limits, bound
from lfd_deburr.errors import InputError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

__all__ = [
    "PIDForceControl",
    "ADRCForceControl",
    "SwitchingControl",
    "AdmittanceControl",
    "BASELINES",
    "DEFAULT_FORCE_REF",
    "DEFAULT_PLANT_GAIN",
    "FORCE_HOLDING",
    "depth_force_ref",
]

#: Baselines whose ``force_ref`` is the normal force they hold (the setpoint
#: :func:`depth_force_ref` chooses); switching's ``force_limit`` is a damage limit instead.
FORCE_HOLDING = ("pid", "adrc", "admittance")


def depth_force_ref(k_c: float, depth: float) -> float:
    """The force setpoint that cuts a part's nominal depth: ``F_ref = k_c · h0`` (N).

    The rule a user applies to a force-holding baseline (:data:`FORCE_HOLDING`): a held
    normal force Fn removes Fn / k_c mm (force ∝ engaged depth, docs/design.md §5), so the
    force that leaves the desired surface where the excess material is the part's nominal
    depth h0 is k_c · h0. ``k_c`` is the cutting stiffness the calibration measured
    (:func:`~lfd_deburr.training.fitting.estimate_cutting_stiffness`, a model's
    ``metrics.loop_gain.k_c_n_per_mm``). A constant force removes a constant depth: on a
    profile whose excess varies (ramp, trapezoid, sine) no setpoint leaves it flat.

    Parameters
    ----------
    k_c : float
        Cutting stiffness (N/mm of engaged depth), > 0.
    depth : float
        The part's nominal depth h0 (mm), > 0.

    Returns
    -------
    float
        The setpoint (N).
    """
    return positive_float(k_c, "k_c") * positive_float(depth, "depth")


#: Default normal-force reference (N): the rule of :func:`depth_force_ref` with the
#: simulator's k_c = 55 N/mm and the standard 0.45 mm (see the module doc).
DEFAULT_FORCE_REF = depth_force_ref(55.0, 0.45)

_NONE = Flag.NONE
_CLAMPED = Flag.CLAMPED

#: Largest |force| (N) a baseline's law integrates: a measured force beyond it is no
#: grinding force (an F/T sensor's range is well inside) and is taken at this bound, so one
#: finite but absurd sample (1.7e308 N) cannot overflow an integrator or an observer.
FORCE_RANGE = 1e4
#: The ADRC observer is integrated in sub-steps of at most 1/ω_o (Euler is stable there);
#: a gap needing more than this many is not integrated: the observer restarts at the
#: measured force.
_MAX_OBSERVER_STEPS = 64


def bounded_law(policy: Policy) -> Callable[[float, float, float], Correction]:
    """The law the guard calls for a baseline: ``policy._step`` with the forces taken within
    ±:data:`FORCE_RANGE`, and the law's state restarted (``_reset``) when it raises or
    answers a non-finite value, so one bad cycle (answered ``model_error`` by the guard)
    never leaves the law answering ``model_error`` for ever."""
    step, reset, top = policy._step, policy._reset, FORCE_RANGE

    def law(elapsed: float, fn: float, ft: float) -> Correction:
        if not -top <= fn <= top:
            fn = top if fn > 0.0 else -top
        if not -top <= ft <= top:
            ft = top if ft > 0.0 else -top
        try:
            c = step(elapsed, fn, ft)
        except Exception:
            reset()
            raise
        if (c[0] - c[0]) + (c[1] - c[1]) + (c[2] - c[2]) != 0.0:
            reset()
        return c

    return law


class _ForceBaseline(Policy):
    """Shared parameters and safeguards of the force-control baselines.

    Parameters
    ----------
    dt : float
        Control period (s), > 0.
    force_ref : float
        Normal-force reference (N), > 0.
    contact_force : float
        Below this measured Fn (N) the tool is in air: hold, do not integrate. >= 0.
    max_offset : float
        Limit of |dz| (mm), > 0.
    limits : Limits, optional
        Bounds of the corrections sent (default: the library's defaults).
    """

    #: plausible range (lo, hi) of each parameter, in the unit of the class's doc
    _ranges: dict[str, tuple[float, float]] = {
        "force_ref": (0.0, 500.0),
        **{n: g.range for n, g in gain_specs(CONTACT).items()},
    }

    def __init__(
        self,
        dt: float,
        force_ref: float = DEFAULT_FORCE_REF,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, limits)
        self.force_ref = positive_float(force_ref, "force_ref")
        self.contact_force = nonnegative_float(contact_force, "contact_force")
        self.max_offset = positive_float(max_offset, "max_offset")
        if self.contact_force >= self.force_ref:
            raise InputError(
                "contact_force",
                f"must be below force_ref ({self.force_ref} N), got {contact_force}",
            )
        self._offset_limit = min(self.max_offset, self.limits.max_dz)
        self._rate_step = self.limits.max_rate * self.dt  # mm per answer
        self._step_law = bounded_law(self)

    #: parameters that must be > 0, and those that may be negative (the rest must be >= 0)
    _positive: tuple[str, ...] = ()
    _signed: tuple[str, ...] = ()

    #: the law's table of :mod:`~lfd_deburr.control.gains`; a subclass that names one has
    #: its ``_param_names``, ``_ranges``, ``_positive`` and ``_signed`` read from it
    _gains: ClassVar[DataclassInstance | None] = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        table = cls.__dict__.get("_gains")
        if table is None:
            return
        specs = gain_specs(table)
        cls._param_names = _ForceBaseline._param_names + tuple(specs)
        # the ranges the parent checks stay (MPO keeps admittance's range of its K_d)
        cls._ranges = {**cls._ranges, **{n: g.range for n, g in specs.items()}}
        cls._positive = tuple(n for n, g in specs.items() if g.sign == "positive")
        cls._signed = tuple(n for n, g in specs.items() if g.sign == "signed")

    def _set_params(self, **values: float) -> None:
        """Check and set a subclass's parameters (N, mm, s as in its doc): each finite and
        of its sign (``_positive``, ``_signed``, else >= 0), then all within ``_ranges``."""
        for name, value in values.items():
            check = (
                positive_float
                if name in self._positive
                else finite_float
                if name in self._signed
                else nonnegative_float
            )
            setattr(self, name, check(value, name))
        self._check_ranges()

    def _check_ranges(self) -> None:
        """Refuse a parameter outside its plausible range (InputError naming it)."""
        for name, (lo, hi) in self._ranges.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise InputError(name, f"must be within [{lo:g}, {hi:g}], got {value:g}")

    def _clamp(self, dz: float) -> tuple[float, Flag]:
        """``dz`` (mm) within ±max_offset (and ±limits.max_dz) and within one answer's rate
        step of the offset sent last: the same bounds as the output clamp, applied here so
        the law's anti-windup knows what the robot really got."""
        dz, bits = bound(dz, self._last.dz, self._offset_limit, self._rate_step)
        return dz, (_CLAMPED if bits else _NONE)

    def _anti_windup(self, raw: float, dz: float, new: float, old: float, hold: float) -> float:
        """The integral ∫e dt (N·s) after a cycle whose law asked ``raw`` (mm) and sent ``dz``.

        Every integrating law here moves dz *down* as its integral grows (e = F_ref − Fn,
        outward normal), so the integral's push is against the clamp when the clamp cut
        ``raw`` toward ``dz``. The rule releases for every law:

        - output free: ``new`` (the integrated value);
        - held at the magnitude bound (±max_offset, ±max_dz) with the integral pushing into
          it: ``hold``, the value at which the law's force term sends exactly the bound
          (back-calculation: nothing is stored beyond the bound, so the first cycle whose
          error reverses moves the tool off it);
        - held by the rate limit only: ``old`` when integrating would push further into
          the limit, else ``new`` (conditional integration).

        A freeze alone (the former rule) keeps whatever the integral held when the bound
        was first reached; on a law that integrates onto an acceleration that stored
        push can exceed any later error, and the law never leaves the bound.
        """
        # +1: the clamp cut the law from above (no bool arithmetic: the values may be numpy's)
        side = 1.0 if raw > dz else -1.0 if raw < dz else 0.0
        if side == 0:
            return new
        if abs(dz) >= self._offset_limit and (dz > 0.0) == (side > 0):
            return hold if (new - hold) * side < 0.0 else new
        return old if (new - old) * side < 0.0 else new

    def get_params(self) -> dict[str, Any]:
        """The constructor's parameters (for manifests and the service)."""
        return {k: getattr(self, k) for k in self._param_names}

    _param_names: tuple[str, ...] = ("dt", "force_ref", "contact_force", "max_offset")


class PIDForceControl(_ForceBaseline):
    """PID control of the normal force through the normal offset (thesis 7.3, Donder).

    With the force error ``e = F_ref − Fn`` (N)::

        u(t) = K_p e + K_i ∫ e dt + K_d de_f/dt,        dz = −u

    where ``e_f`` is e through a first-order filter of time constant ``tau_d`` (a raw force
    derivative is mostly sensor noise). The integral is frozen in air (Fn < contact_force)
    and, while the output is clamped, held at the value that sends the bound (anti-windup
    that releases: :meth:`_ForceBaseline._anti_windup`).

    Default gains against the default plant (k_eff ≈ 46 N/mm, one cycle of delay):
    k_eff K_i dt ≈ 0.1 (a closed-loop time constant of ≈ 10 cycles, 40 ms) and
    k_eff K_p ≈ 0.09 (well inside the delay's stability margin); no derivative.

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        F_ref (N).
    kp : float
        K_p (mm/N), >= 0.
    ki : float
        K_i (mm/(N·s)), >= 0.
    kd : float
        K_d (mm·s/N), >= 0.
    tau_d : float
        Derivative filter time constant (s), > 0.
    contact_force, max_offset : float
        See the module doc (N, mm).
    """

    name = "pid"
    _gains = PID

    # parameters, checked and set by _set_params
    kp: float
    ki: float
    kd: float
    tau_d: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        kp: float = PID.kp,
        ki: float = PID.ki,
        kd: float = PID.kd,
        tau_d: float = PID.tau_d,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(kp=kp, ki=ki, kd=kd, tau_d=tau_d)
        self._reset()

    def _reset(self) -> None:
        self._integral = 0.0  # ∫ e dt (N·s)
        self._e_filtered = math.nan  # filtered error (N); NaN until the first contact
        self._dz = 0.0

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        if fn < self.contact_force:
            self._e_filtered = math.nan  # the derivative restarts on the next contact
            return Correction(self._dz, 0.0, 0.0, _NONE)
        e = self.force_ref - fn
        prev = self._e_filtered
        if prev != prev:
            prev = e
        keep = math.exp(-elapsed / self.tau_d)
        e_f = keep * prev + (1.0 - keep) * e
        de = (e_f - prev) / elapsed
        self._e_filtered = e_f
        integral = self._integral + e * elapsed
        raw = -(self.kp * e + self.ki * integral + self.kd * de)
        dz, flags = self._clamp(raw)
        if flags:  # anti-windup that releases (see _anti_windup)
            hold = (-dz - self.kp * e - self.kd * de) / self.ki if self.ki > 0.0 else integral
            integral = self._anti_windup(raw, dz, integral, self._integral, hold)
        self._integral = integral
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)


class ADRCForceControl(_ForceBaseline):
    """Linear active disturbance rejection control of the normal force (thesis 7.3).

    Gao's first-order linear ADRC. The controller commands the *rate* of the offset,
    ``u = d(dz)/dt`` (mm/s), so the force obeys ``dFn/dt = b0 u + f`` with b0 ≈ −k_eff
    (N/mm) and f the total disturbance (the surface's slope times the feed, model error).
    A linear extended state observer (ESO) estimates z1 ≈ Fn and z2 ≈ f::

        ż1 = z2 + b0 u + 2 ω_o (Fn − z1)
        ż2 = ω_o² (Fn − z1)
        u  = (ω_c (F_ref − z1) − z2) / b0,          d(dz)/dt = u

    (observer gains β1 = 2ω_o, β2 = ω_o²: both observer poles at −ω_o; the closed loop is
    then ``dFn/dt = ω_c (F_ref − Fn)``). Integrated with the elapsed time each cycle.
    In air the offset is held and the observer only tracks.

    Defaults: ω_c = 15 rad/s, ω_o = 4 ω_c = 60 rad/s (ω_o dt = 0.24 at 4 ms, stable with
    the one-cycle delay), b0 = −46.2 N/mm (the default plant's k_eff).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        F_ref (N).
    omega_c : float
        Controller bandwidth ω_c (rad/s), > 0.
    omega_o : float
        Observer bandwidth ω_o (rad/s), > 0.
    b0 : float
        Estimated input gain b0 (N/mm), non-zero; negative in this frame (raising the tool
        lowers the force).
    contact_force, max_offset : float
        See the module doc (N, mm).
    """

    name = "adrc"
    _gains = ADRC

    # parameters, checked and set by _set_params
    omega_c: float
    omega_o: float
    b0: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        omega_c: float = ADRC.omega_c,
        omega_o: float = ADRC.omega_o,
        b0: float = ADRC.b0,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(omega_c=omega_c, omega_o=omega_o, b0=b0)
        if abs(self.b0) < 1e-3:
            raise InputError("b0", f"must be non-zero (|b0| >= 0.001 N/mm), got {b0}")
        self._reset()

    def _reset(self) -> None:
        self._z1 = 0.0  # force estimate (N)
        self._z2 = 0.0  # total disturbance estimate (N/s)
        self._u = 0.0  # last commanded rate (mm/s)
        self._dz = 0.0

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        wo = self.omega_o
        # observer over the elapsed interval, driven by the input that was applied: in
        # sub-steps of at most 1/ω_o (one on a nominal cycle with the defaults), where the
        # Euler step of its double pole at −ω_o is stable; a gap that needs more restarts it
        n = math.ceil(wo * elapsed)
        if n <= 1:
            err = fn - self._z1
            self._z1 += elapsed * (self._z2 + self.b0 * self._u + 2.0 * wo * err)
            self._z2 += elapsed * (wo * wo * err)
        elif n <= _MAX_OBSERVER_STEPS:
            h = elapsed / n
            for _ in range(n):
                err = fn - self._z1
                self._z1 += h * (self._z2 + self.b0 * self._u + 2.0 * wo * err)
                self._z2 += h * (wo * wo * err)
        else:
            self._z1, self._z2 = fn, 0.0
        if fn < self.contact_force:
            self._u = 0.0
            return Correction(self._dz, 0.0, 0.0, _NONE)
        u = (self.omega_c * (self.force_ref - self._z1) - self._z2) / self.b0
        dz, flags = self._clamp(self._dz + u * elapsed)
        self._u = (dz - self._dz) / elapsed  # the rate actually applied (after clamping)
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)


class SwitchingControl(_ForceBaseline):
    """Switching position/force control ([2], eqs. 3.21–3.25).

    Position control follows the nominal path while the force is below its limit;
    once Fn reaches the limit F_lim, PI force control holds it there ([2] ch. III).
    Restated for a normal offset dz from the nominal path (so X_d − X = −dz):

    - position mode, PD (3.21, 3.22 with 3.22a): ``dz̈ = −K_d ḋz − K_p dz``;
    - force mode, PI without acceleration feedback (3.25), e_f = F_lim − Fn (3.24)::

          dz̈ = −K_v ḋz − (K_f e_f + K_fi ∫ e_f dt)

      The source's force axis points into the workpiece, hence the minus; K_v ḋz is the
      inner loop's velocity damping (the source's computed-torque inner loop, 3.4, which
      a position offset has no other way to express). Routh: stable with the plant's
      k_eff when K_v K_f > K_fi.

    Switching: position → force when Fn >= F_lim; force → position once the force loop
    has brought the tool back to the nominal path (dz <= 0) with Fn below the limit, so the
    modes do not chatter around F_lim. In force mode e_f may be positive (3.24 writes
    e_f <= 0, true at the switch); the PI needs both signs to hold the limit. Integrated
    semi-implicitly (velocity first) with the elapsed time. Anti-windup that releases
    (:meth:`_ForceBaseline._anti_windup`): at the offset bound the integral is held where
    the PI's push is zero, so a long force spike stores nothing and the law leaves the
    bound on the first cycle the error reverses.

    Default F_lim = 20 N: just below the 20.8 N the standard process reaches on the 450 µm
    profiles, so the baseline actually switches on them (the thesis cell's 40 N limit would
    never trigger). Gains: position ω = 20 rad/s critically damped (K_p = 400 s⁻²,
    K_d = 40 s⁻¹); force K_v = 40 s⁻¹, K_f = 8 mm/(N·s²), K_fi = 40 mm/(N·s³)
    (k_eff K_f ≈ 370 s⁻², k_eff K_fi ≈ 1850 s⁻³).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_limit : float
        F_lim (N), > contact_force.
    kp, kd : float
        Position gains K_p (1/s²), K_d (1/s), >= 0.
    kf, kfi : float
        Force gains K_f (mm/(N·s²)), K_fi (mm/(N·s³)), >= 0.
    kv : float
        Force-mode velocity damping K_v (1/s), >= 0.
    contact_force, max_offset : float
        See the module doc (N, mm).
    """

    name = "switching"
    _gains = SWITCHING

    # parameters, checked and set by _set_params
    kp: float
    kd: float
    kf: float
    kfi: float
    kv: float

    def __init__(
        self,
        dt: float = 0.004,
        force_limit: float = 20.0,
        kp: float = SWITCHING.kp,
        kd: float = SWITCHING.kd,
        kf: float = SWITCHING.kf,
        kfi: float = SWITCHING.kfi,
        kv: float = SWITCHING.kv,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_limit, contact_force, max_offset, limits)
        self._set_params(kp=kp, kd=kd, kf=kf, kfi=kfi, kv=kv)
        self._reset()

    @property
    def force_limit(self) -> float:
        """F_lim (N) (stored as the shared ``force_ref``)."""
        return self.force_ref

    @property
    def in_force_mode(self) -> bool:
        """True while the PI force law is active."""
        return self._force_mode

    def _reset(self) -> None:
        self._dz = 0.0  # offset (mm)
        self._vz = 0.0  # its rate (mm/s)
        self._integral = 0.0  # ∫ e_f dt (N·s)
        self._force_mode = False

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        if not self._force_mode and fn >= self.force_ref:
            self._force_mode = True
            self._integral = 0.0
        elif self._force_mode and fn < self.force_ref and self._dz <= 0.0:
            self._force_mode = False
        integral = self._integral
        e_f = self.force_ref - fn
        if self._force_mode:
            integral += e_f * elapsed
            accel = -self.kv * self._vz - (self.kf * e_f + self.kfi * integral)
        else:
            accel = -self.kd * self._vz - self.kp * self._dz
        self._vz += accel * elapsed
        raw = self._dz + self._vz * elapsed
        dz, flags = self._clamp(raw)
        if flags:
            self._vz = 0.0
            if self._force_mode:  # anti-windup that releases (see _anti_windup)
                hold = -self.kf * e_f / self.kfi if self.kfi > 0.0 else integral
                integral = self._anti_windup(raw, dz, integral, self._integral, hold)
        self._integral = integral
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)


class AdmittanceControl(_ForceBaseline):
    """Position-based impedance (admittance) control ([3], eqs. 15–18).

    The target impedance (15) ``M_d ẍ_e + B_d ẋ_e + K_d x_e = −E_f`` with
    ``E_f = f_d − f_e`` turns the force error into a compliant correction x_e; (16)
    ``x_d = x_d⁰ + η x_e`` feeds a fraction η of it back into the reference, so the
    commanded (compliant) position is ``x_c = x_d − x_e = x_d⁰ + (η − 1) x_e`` and (17)
    ``ẋ_e = ẋ_c / (η − 1)``. Restated along the outward normal, the offset from the nominal
    path is::

        M_d ẍ_e + B_d ẋ_e + K_d x_e = Fn − f_d,        dz = (1 − η) x_e

    so a force above f_d raises the tool. At rest ``dz = (1 − η)(Fn − f_d) / K_d``: a
    stiffness, so the force settles between f_d and the uncompensated force; η < 1 (η < 0
    lowers the effective stiffness K_d / (1 − η)). In air (Fn < contact_force) the
    reference force is zero, so the correction relaxes to the nominal path instead of
    diving. Integrated semi-implicitly with the elapsed time.

    Defaults: f_d = 24.75 N, K_d = 10 N/mm (about a fifth of the plant's k_eff, so ≈ 80 %
    of the force error is removed), B_d = 2 N·s/mm, M_d = 0.02 N·s²/mm (with the plant:
    ω ≈ 53 rad/s, ζ ≈ 0.94), η = 0.

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        f_d (N).
    mass, damping, stiffness : float
        M_d (N·s²/mm) > 0, B_d (N·s/mm) >= 0, K_d (N/mm) >= 0.
    eta : float
        Compensation coefficient η (eq. 16), < 1.
    contact_force, max_offset : float
        See the module doc (N, mm).
    """

    name = "admittance"
    _gains: ClassVar[DataclassInstance | None] = ADMITTANCE  # MPO, a subclass, has its own

    # parameters, checked and set by _set_params
    mass: float
    damping: float
    stiffness: float
    eta: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        mass: float = ADMITTANCE.mass,
        damping: float = ADMITTANCE.damping,
        stiffness: float = ADMITTANCE.stiffness,
        eta: float = ADMITTANCE.eta,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(mass=mass, damping=damping, stiffness=stiffness, eta=eta)
        if self.eta >= 1.0:
            raise InputError("eta", f"must be < 1 (η = 1 freezes the correction), got {eta}")
        self._reset()

    def _reset(self) -> None:
        self._x = 0.0  # x_e (mm)
        self._v = 0.0  # ẋ_e (mm/s)

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        force_error = fn - self.force_ref if fn >= self.contact_force else 0.0
        accel = (force_error - self.damping * self._v - self.stiffness * self._x) / self.mass
        self._v += accel * elapsed
        self._x += self._v * elapsed
        scale = 1.0 - self.eta
        dz, flags = self._clamp(scale * self._x)
        if flags:
            self._x = dz / scale
            self._v = 0.0
        return Correction(dz, 0.0, 0.0, flags)


#: The baselines by wire name (the factory and the service look them up here).
BASELINES: dict[str, type[Policy]] = {
    cls.name: cls
    for cls in (PIDForceControl, ADRCForceControl, SwitchingControl, AdmittanceControl)
}
