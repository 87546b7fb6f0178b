"""The force-control family of the source documents, behind the Policy interface.

Citations [1]–[5] are the numbered references of docs/design.md (References).

Each law is restated in docs/design.md §3's frame: z is the *outward* normal, a correction ``dz``
is added to the nominal pose, ``dz < 0`` moves the tool into the material, and the measured
Fn > 0 pushes the tool out. The sources write their laws along the inward normal (the
direction the tool pushes), so a source's position error ``X_d − X`` is ``−dz`` here and
its force error ``f_d − f`` is ``F_ref − Fn``.

Position-offset laws (they send ``dz``; the robot's joint servo is their inner loop):

- :class:`ImpedanceControl` — [2] ch. III / [4] §V-A. Target impedance
  ``M_d ë + B_d ė + K_d e = −F_e`` with e = X − X_d: here ``M dz̈ + B dż + K dz = Fn``
  (no force reference: the force is whatever the stiffness makes it).
- :class:`HybridImpedanceControl` — [2] ch. III: along the force-controlled normal
  the target impedance has no stiffness and tracks F_ref, ``M dz̈ + B dż = Fn − F_ref``
  (an integral on the force error: zero steady-state error); in air it relaxes to the
  nominal path.
- :class:`MPOImpedanceControl` — [3] §III-C: the admittance law of eqs. 15–18
  (:class:`~lfd_deburr.control.baselines.AdmittanceControl`) whose stiffness K_d(k)
  starts at K_max, is held there for a set contact time, then each cycle is the
  minimiser of ``J = Σ_{i=k}^{k+N} E_f(i)²`` (eq. 19) within [K_min, K_max] (eq. 20) and
  a trust region around K_d(k−1), so it falls gradually (Fig. 11a); E_f predicted N
  cycles ahead with the contact model of eq. 21 (``f_e = K_ext (x_c − x_e)``: Fn changes
  by −K_ext per mm the tool is raised).
- :class:`StiffnessControl` — [4] §IV-A: static compensation only, active stiffness
  k_p: at rest ``dz = Fn / k_p`` (the servo's first-order lag ``tau``); no force reference.
- :class:`ForceInnerVelocityControl` — [4] §V-C (eqs. 30–31): a proportional force loop
  around an inner velocity loop, ``dz̈ = −K_V dż − K_F e``, e = F_ref − Fn.
- :class:`ForceInnerPositionControl` — [4] §V-D (eqs. 33–34): a PI force loop sets the
  reference of an inner position loop, ``dz̈ = −K_V dż − K_P (dz + K_C e + K_IC ∫e)``.
- :class:`ParallelControl` — [4] §IV-C: parallel force/position regulator. The
  position action pulls toward the nominal path, the force PI toward F_ref; the integral
  dominates at steady state. As an offset, ``dz = −(K_F e + K_I ∫e) / (1 + k_p K_F)``,
  acting directly (static compensation: no inner motion dynamics).
- :class:`ParallelInnerControl` — [4] §V-E (eqs. 36–39): parallel force/position
  control, a position action on the path plus a force action through ξ,
  ``ξ̈ + K_B ξ̇ = K_F (f_d − f)``, both through the inner position loop.

[4] §V's laws resolve an acceleration (eq. 17, ``p̈ = a``, the dynamic model-based
compensation); on a position-controlled robot the offset's acceleration is integrated
here and the joint servo is the inner loop. Every integrating law releases its integral at
the offset bound (:meth:`~lfd_deburr.control.baselines._ForceBaseline._anti_windup`).

Torque laws of [5] (a torque-driven joint, rad and N·m; :class:`TorqueImpedance`):
``tde-ivf`` (eq. 21), ``nac`` (37), ``ifbic`` (38), ``svf`` (39). Their ``torque`` method
is what :class:`~lfd_deburr.sim.dynamic.FrictionJoint` calls. Through the Policy interface
(pose offsets for a position-controlled robot) all four send the same thing — the target
impedance's compliant offset, ``M_d dz̈ + B_d dż + K_d dz = Fn`` — because on such a robot
the joint servo, not these laws, closes the torque loop. They are therefore not session
or bridge policies: :func:`~lfd_deburr.control.factory.make_policy` refuses them naming
the reason (:func:`~lfd_deburr.control.factory.refused_reason`); use ``impedance``.

Every value a policy sends passes the output clamp of its ``limits``; the torque laws
bound their torque to ±``max_torque`` (N·m).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from typing import Any

from lfd_deburr._validation import nonnegative_float, positive_float, positive_int
from lfd_deburr.control.base import Correction, Flag, Policy
from lfd_deburr.control.baselines import (
    DEFAULT_FORCE_REF,
    AdmittanceControl,
    _ForceBaseline,
    bounded_law,
)
from lfd_deburr.control.gains import (
    CONTACT,
    FORCE_INNER_POSITION,
    FORCE_INNER_VELOCITY,
    HYBRID_IMPEDANCE,
    IMPEDANCE,
    MPO_IMPEDANCE,
    PARALLEL,
    PARALLEL_INNER,
    STIFFNESS,
)
from lfd_deburr.control.limits import DEFAULT_LIMITS, Limits, bound
from lfd_deburr.errors import InputError

__all__ = [
    "ImpedanceControl",
    "HybridImpedanceControl",
    "MPOImpedanceControl",
    "StiffnessControl",
    "ForceInnerVelocityControl",
    "ForceInnerPositionControl",
    "ParallelControl",
    "ParallelInnerControl",
    "TorqueImpedance",
    "TDEIVFControl",
    "NACControl",
    "IFBICControl",
    "SVFControl",
    "FORCE_CONTROL",
    "TORQUE_LAWS",
]

_NONE = Flag.NONE
#: largest horizon × candidates of the MPO law (predicted steps per control cycle)
_MPO_BUDGET = 2000


class _SecondOrder(_ForceBaseline):
    """A second-order offset law ``M dz̈ + B dż + K dz = u(Fn)`` (semi-implicit Euler)."""

    # parameters, checked and set by _set_params (each law's table: its _gains)
    mass: float
    damping: float
    stiffness: float

    def __init__(
        self,
        dt: float,
        force_ref: float,
        mass: float,
        damping: float,
        stiffness: float,
        contact_force: float,
        max_offset: float,
        limits: Limits | None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(mass=mass, damping=damping, stiffness=stiffness)
        self._reset()

    def _reset(self) -> None:
        self._x = 0.0  # dz (mm)
        self._v = 0.0  # dż (mm/s)

    @abstractmethod
    def _target(self, fn: float) -> tuple[float, float]:
        """``(u, K)`` at measured ``fn`` (N): the force term u (N) that drives the target
        impedance and the stiffness K (N/mm) in effect."""

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        u, k = self._target(fn)
        accel = (u - self.damping * self._v - k * self._x) / self.mass
        self._v += accel * elapsed
        x = self._x + self._v * elapsed
        dz, flags = self._clamp(x)
        if flags:  # anti-windup: the state is what the robot got
            self._v = 0.0
        self._x = dz
        return Correction(dz, 0.0, 0.0, flags)


class ImpedanceControl(_SecondOrder):
    """Impedance control ([2] ch. III; [4] §V-A): ``M dz̈ + B dż + K dz = Fn``.

    The source's target impedance ``M_d(Ẍ − Ẍ_d) + B_d(Ẋ − Ẋ_d) + K_d(X − X_d) = −F_e`` along
    the inward normal is this equation along the outward one. At rest dz = Fn / K: the
    tool yields to the force, and the force is not regulated (``force_ref`` only gates
    contact: below ``contact_force`` the offset relaxes to the nominal path).

    Defaults: K = 30 N/mm, M = 0.02 N·s²/mm, B = 2 N·s/mm (ω ≈ 39 rad/s, ζ ≈ 1.3 alone).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        Nominal force (N): for the contact gate and reports only.
    mass, damping, stiffness : float
        M (N·s²/mm) > 0, B (N·s/mm) >= 0, K (N/mm) >= 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "impedance"
    _gains = IMPEDANCE

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        mass: float = IMPEDANCE.mass,
        damping: float = IMPEDANCE.damping,
        stiffness: float = IMPEDANCE.stiffness,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, mass, damping, stiffness, contact_force, max_offset, limits)

    def _target(self, fn: float) -> tuple[float, float]:
        return (fn if fn >= self.contact_force else 0.0), self.stiffness


class HybridImpedanceControl(_SecondOrder):
    """Hybrid impedance control ([2] ch. III): force tracking along the normal.

    ``M dz̈ + B dż = Fn − F_ref`` in contact (K = 0 in the force-controlled direction:
    the impedance integrates the force error, so Fn → F_ref at rest); in air the target
    is the nominal path, ``M dz̈ + B dż + K_air dz = 0``.

    Defaults: M = 0.01 N·s²/mm, B = 2 N·s/mm: with the default plant (≈ 46 N/mm) the loop
    ``B s + k_eff / s`` has a time constant B / k_eff ≈ 43 ms.

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        F_ref (N).
    mass, damping : float
        M (N·s²/mm) > 0, B (N·s/mm) > 0.
    stiffness : float
        K_air (N/mm): return stiffness in air, >= 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "hybrid-impedance"
    _gains = HYBRID_IMPEDANCE

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        mass: float = HYBRID_IMPEDANCE.mass,
        damping: float = HYBRID_IMPEDANCE.damping,
        stiffness: float = HYBRID_IMPEDANCE.stiffness,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, mass, damping, stiffness, contact_force, max_offset, limits)
        if self.damping <= 0.0:
            raise InputError("damping", "must be > 0 (the force loop needs damping)")

    def _target(self, fn: float) -> tuple[float, float]:
        if fn >= self.contact_force:  # K = 0 along the force-controlled normal
            return fn - self.force_ref, 0.0
        return 0.0, self.stiffness


class MPOImpedanceControl(AdmittanceControl):
    """Impedance control via model-prediction optimisation of K_d ([3] §III-C, §IV-B).

    The law is [3]'s admittance (eqs. 15–18, restated in
    :class:`~lfd_deburr.control.baselines.AdmittanceControl`)::

        M_d ẍ_e + B_d ẋ_e + K_d(k) x_e = Fn − f_d,        dz = (1 − η) x_e

    and K_d(k) minimises (eqs. 19–20)::

        J(K_d) = Σ_{i=1}^{N} E_f(k + i)²,   K_min <= K_d <= K_max

    with E_f = f_d − f_e predicted by rolling the law N cycles forward from its present
    state under the contact model of eq. 21 (``f̂_e(i) = Fn(k) − K_ext (dz(i) − dz(k))``).

    The schedule is [3]'s Fig. 11a: K_d starts at K_max and is held there for ``hold_time``
    of contact ("a time when the value of K_d is fixed to K_d^max for a predetermined
    time", which keeps the motor out of saturation at impact); from then on each cycle's
    K_d is the minimiser of J within a trust region ``K_d(k−1) / (1 + max_step) ..
    K_d(k−1) (1 + max_step)`` (``candidates`` stiffnesses spaced geometrically over it),
    so K_d falls gradually, as a solver warm-started at the last solution moves it. The
    trust region is ours: [3] used a QP solver and states no rate; without it the
    minimiser jumps to K_min at the first contact (E_f at rest is K_d x_e, so the softest
    K_d always wins against a wall far stiffer than K_d) and the law is fixed impedance
    at K_min. K_min > −(1 − η) K_ext keeps eq. 24 stable.

    Defaults: [3]'s K_ext = 20 N/mm (20 000 N/m), f_d = 20 N, N = 20, 10 ms;
    K_d ∈ [0.05, 5] N/mm (K_max = 5× [3]'s K_d0 = 1 N/mm), hold 0.2 s, max_step 3 % per
    cycle (K_max → K_min in ≈ 1.6 s). [3]'s M_d = 1 kg, B_d = 20 N·s/m (0.001 N·s²/mm,
    0.02 N·s/mm) give ζ ≈ 0.07 at ω ≈ 145 rad/s against K_ext, which a 10 ms loop cannot
    integrate (it oscillates); the defaults use M_d = 0.005 N·s²/mm, B_d = 0.6 N·s/mm
    (ζ ≈ 0.95 with K_d0 + K_ext).

    Parameters
    ----------
    dt : float
        Control period (s) ([3]: 0.01).
    force_ref : float
        f_d (N).
    mass, damping : float
        M_d (N·s²/mm), B_d (N·s/mm).
    eta : float
        η (eq. 16), < 1.
    horizon : int
        N, prediction cycles (1 .. 200).
    k_env : float
        K_ext (N/mm), the contact model's stiffness, > 0.
    k_min, k_max : float
        Bounds of K_d (N/mm); K_d starts at k_max.
    candidates : int
        Stiffnesses tried per cycle over the trust region (3 .. 200); horizon × candidates
        <= 2000, so one cycle stays well under a millisecond.
    hold_time : float
        Contact time (s) during which K_d stays at K_max, >= 0.
    max_step : float
        Largest relative change of K_d per cycle (the trust region), > 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "mpo-impedance"
    _gains = MPO_IMPEDANCE

    def __init__(
        self,
        dt: float = 0.01,
        force_ref: float = 20.0,
        mass: float = MPO_IMPEDANCE.mass,
        damping: float = MPO_IMPEDANCE.damping,
        eta: float = MPO_IMPEDANCE.eta,
        horizon: int = MPO_IMPEDANCE.horizon,
        k_env: float = MPO_IMPEDANCE.k_env,
        k_min: float = MPO_IMPEDANCE.k_min,
        k_max: float = MPO_IMPEDANCE.k_max,
        candidates: int = MPO_IMPEDANCE.candidates,
        hold_time: float = MPO_IMPEDANCE.hold_time,
        max_step: float = MPO_IMPEDANCE.max_step,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        self.horizon = positive_int(horizon, "horizon")
        self.k_env = positive_float(k_env, "k_env")
        self.k_min = positive_float(k_min, "k_min")
        self.k_max = positive_float(k_max, "k_max")
        self.candidates = positive_int(candidates, "candidates", minimum=3)
        self.hold_time = nonnegative_float(hold_time, "hold_time")
        self.max_step = positive_float(max_step, "max_step")
        super().__init__(
            dt, force_ref, mass, damping, self.k_max, eta, contact_force, max_offset, limits
        )
        if self.horizon * self.candidates > _MPO_BUDGET:
            # the prediction runs every cycle: bound its cost (figure: benchmarks/README.md)
            raise InputError(
                "candidates",
                f"horizon × candidates must be <= {_MPO_BUDGET}, got "
                f"{self.horizon} × {self.candidates}",
            )
        if self.k_min >= self.k_max:
            raise InputError("k_min", f"must be below k_max ({self.k_max}), got {k_min}")
        # the trust region's candidates, as factors of the last K_d
        c = self.candidates
        self._factors = [(1.0 + self.max_step) ** (2.0 * i / (c - 1) - 1.0) for i in range(c)]

    def _reset(self) -> None:
        super()._reset()
        self._contact_time = 0.0  # s of contact since the reset
        if hasattr(self, "k_max"):
            self.stiffness = self.k_max

    @property
    def current_stiffness(self) -> float:
        """K_d in effect after the last cycle (N/mm)."""
        return self.stiffness

    def _predict_cost(self, k: float, fn: float, h: float) -> float:
        m, b, fd, scale = self.mass, self.damping, self.force_ref, 1.0 - self.eta
        x, v = self._x, self._v
        dz0 = scale * x
        cost = 0.0
        for _ in range(self.horizon):
            f = fn - self.k_env * (scale * x - dz0)
            v += h * ((f - fd) - b * v - k * x) / m
            x += h * v
            e = fd - (fn - self.k_env * (scale * x - dz0))
            cost += e * e
        return cost

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        if fn >= self.contact_force:
            self._contact_time += elapsed
            if self._contact_time > self.hold_time:
                h = min(elapsed, self.dt)
                k0, lo, hi = self.stiffness, self.k_min, self.k_max
                best, best_cost = k0, self._predict_cost(k0, fn, h)
                for factor in self._factors:
                    k = min(hi, max(lo, k0 * factor))
                    c = self._predict_cost(k, fn, h)
                    if c < best_cost:
                        best, best_cost = k, c
                self.stiffness = best
        return super()._step(elapsed, fn, ft)


class StiffnessControl(_ForceBaseline):
    """Stiffness control ([4] §IV-A, impedance with static model compensation).

    ``u = K_P (x_d − x) − K_D ẋ`` gives at rest ``f = K_P (x_d − x)`` (002 eq. 6–7): the
    robot is a spring of stiffness k_p. As an offset: ``τ ḋz + dz = Fn / k_p`` in contact
    (τ the lag of the position loop the law acts through), relaxing to 0 in air. No force
    reference: the steady force depends on where the surface is.

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        Nominal force (N): contact gate and reports only.
    k_p : float
        Active stiffness (N/mm), > 0.
    tau : float
        Lag (s), > 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "stiffness"
    _gains = STIFFNESS

    # parameters, checked and set by _set_params
    k_p: float
    tau: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        k_p: float = STIFFNESS.k_p,
        tau: float = STIFFNESS.tau,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(k_p=k_p, tau=tau)
        self._reset()

    def _reset(self) -> None:
        self._dz = 0.0

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        target = fn / self.k_p if fn >= self.contact_force else 0.0
        keep = math.exp(-elapsed / self.tau)
        dz, flags = self._clamp(keep * self._dz + (1.0 - keep) * target)
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)


class _InnerLoop(_ForceBaseline):
    """Shared state of [4] §V's laws on the offset: the inner loop's position ``dz`` (mm)
    and velocity ``dż`` (mm/s), integrated semi-implicitly (velocity first). Frozen in air
    (the offset held, its velocity zeroed); on a clamped cycle the velocity is zeroed (the
    state is what the robot got) and the law's integral released (see each law)."""

    def _reset(self) -> None:
        self._dz = 0.0
        self._vz = 0.0
        self._integral = 0.0

    def _move(self, accel: float, elapsed: float) -> tuple[float, float, Flag]:
        """``(raw, dz, flags)``: the offset the acceleration ``accel`` (mm/s²) asks for and
        the one sent (after the clamp)."""
        self._vz += accel * elapsed
        raw = self._dz + self._vz * elapsed
        dz, flags = self._clamp(raw)
        if flags:
            self._vz = 0.0
        return raw, dz, flags


class ForceInnerVelocityControl(_InnerLoop):
    """Force control with inner velocity loop ([4] §V-C, eqs. 30–31).

    ``a = −(k_v/k_a) ṗ + (k_p/k_a) p_f`` with ``p_f = k_c (f_d − f)``: a *proportional*
    force loop closed around a velocity loop, the acceleration resolved by the dynamic
    model-based compensation (eq. 17, ``p̈ = a``). Along the outward normal, with
    K_V = k_v/k_a and K_F = k_p k_c / k_a, e = F_ref − Fn::

        dz̈ = −K_V dż − K_F e

    The survey's steady state (eq. 32) is ``f∞ = f_d − k_a η∞ / (k_p k_c)``: exact but for
    the model-compensation residue η (unmodelled joint friction). On a position-servoed
    axis the offset's acceleration is what the law integrates, so at rest e = 0 whatever
    K_F; the η of eq. 32 is the force a friction or servo bias adds
    (docs/design.md §5). No integral: nothing winds up; on the clamp the velocity is zeroed.

    Defaults K_V = 60 s⁻¹ ([4]: k_v = 60 N·s/m, k_a = 1 kg), K_F = 27 mm/(N·s²): [4]'s
    k_p k_c / k_a = 0.125 m/(N·s²) against its ≈ 10 N/mm box is a loop gain K_F k ≈ 1250
    s⁻² (ω ≈ 35 rad/s, ζ ≈ 0.85); 27 mm/(N·s²) keeps it on the default plant (46 N/mm).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        f_d (N).
    kv : float
        K_V (1/s), >= 0.
    kf : float
        K_F (mm/(N·s²)), >= 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "force-inner-velocity"
    _gains = FORCE_INNER_VELOCITY

    # parameters, checked and set by _set_params
    kv: float
    kf: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        kv: float = FORCE_INNER_VELOCITY.kv,
        kf: float = FORCE_INNER_VELOCITY.kf,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(kv=kv, kf=kf)
        self._reset()

    def _accel(self, z: float, vz: float, e: float) -> float:
        """Eq. 30–31's a (mm/s²) at offset ``z`` (mm), velocity ``vz`` (mm/s), error e (N)."""
        return -self.kv * vz - self.kf * e

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        if fn < self.contact_force:
            self._vz = 0.0
            return Correction(self._dz, 0.0, 0.0, _NONE)
        e = self.force_ref - fn
        _, dz, flags = self._move(self._accel(self._dz, self._vz, e), elapsed)
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)

    def resolved_acceleration(self, z: float, vz: float, fn: float, elapsed: float) -> float:
        """[4] eq. 17's input ``a`` (mm/s², outward) on a torque-driven axis: this law on the
        *measured* offset ``z`` (mm) and velocity ``vz`` (mm/s) at force ``fn`` (N), for
        :class:`~lfd_deburr.sim.dynamic.TorqueAxis` (its inverse dynamics makes
        z̈ = a − η). In air: ``−K_V vz`` (the law holds, as :meth:`step` does)."""
        if fn < self.contact_force:
            return -self.kv * vz
        return self._accel(z, vz, self.force_ref - fn)


class ForceInnerPositionControl(_InnerLoop):
    """Force control with inner position loop ([4] §V-D, eqs. 33–34).

    ``a = −(k_v/k_a) ṗ + (k_p/k_a)(p_f − p)`` with
    ``p_f = k_c (f_d − f) + k_ic ∫(f_d − f) dt``: a PI force loop sets the reference of an
    inner position loop (eq. 35: f∞ = f_d). Along the outward normal (p = −dz, p_f inward),
    K_V = k_v/k_a, K_P = k_p/k_a, e = F_ref − Fn::

        dz̈ = −K_V dż − K_P (dz + K_C e + K_IC ∫ e dt)

    Anti-windup that releases (:meth:`~lfd_deburr.control.baselines._ForceBaseline._anti_windup`):
    held at the offset bound, the integral is the value at which ``dz + p_f`` is zero, so
    nothing is stored beyond the bound and the first cycle whose error reverses leaves it.

    Defaults [4]'s inner loop K_V = 90 s⁻¹, K_P = 2500 s⁻² (k_v = 90 N·s/m, k_p = 2500 N/m,
    k_a = 1 kg); its force gains (k_c = 0.05 mm/N, k_ic = 15 mm/(N·s)) fail Routh
    (K_V (1 + K_C k) > K_IC k) on our 46 N/mm plant, so K_C = 0.01 mm/N and
    K_IC = 1 mm/(N·s): K_C k ≈ 0.5, K_IC k ≈ 46 s⁻¹ (the integral's time constant
    ≈ 30 ms on the default plant, ≈ 60 ms on a 20 N/mm surface).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        f_d (N).
    kv : float
        K_V (1/s), >= 0.
    kp : float
        K_P (1/s²), >= 0.
    kc : float
        K_C (mm/N), >= 0.
    kic : float
        K_IC (mm/(N·s)), >= 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "force-inner-position"
    _gains = FORCE_INNER_POSITION

    # parameters, checked and set by _set_params
    kv: float
    kp: float
    kc: float
    kic: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        kv: float = FORCE_INNER_POSITION.kv,
        kp: float = FORCE_INNER_POSITION.kp,
        kc: float = FORCE_INNER_POSITION.kc,
        kic: float = FORCE_INNER_POSITION.kic,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(kv=kv, kp=kp, kc=kc, kic=kic)
        self._reset()

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        if fn < self.contact_force:
            self._vz = 0.0
            return Correction(self._dz, 0.0, 0.0, _NONE)
        e = self.force_ref - fn
        integral = self._integral + e * elapsed
        raw, dz, flags = self._move(self._accel(self._dz, self._vz, e, integral), elapsed)
        if flags:
            hold = -(dz + self.kc * e) / self.kic if self.kic > 0.0 else integral
            integral = self._anti_windup(raw, dz, integral, self._integral, hold)
        self._integral = integral
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)

    def _accel(self, z: float, vz: float, e: float, integral: float) -> float:
        """Eq. 33–34's a (mm/s²) at offset ``z`` (mm), velocity ``vz`` (mm/s), error ``e``
        (N) and ∫e dt (N·s)."""
        p_f = self.kc * e + self.kic * integral  # the force loop's reference, inward (mm)
        return -self.kv * vz - self.kp * (z + p_f)

    def resolved_acceleration(self, z: float, vz: float, fn: float, elapsed: float) -> float:
        """[4] eq. 17's input ``a`` (mm/s², outward) on a torque-driven axis: this law on the
        *measured* offset ``z`` (mm) and velocity ``vz`` (mm/s) at force ``fn`` (N), its
        integral advanced by ``elapsed`` (s) (see
        :meth:`ForceInnerVelocityControl.resolved_acceleration`). In air: ``−K_V vz``."""
        if fn < self.contact_force:
            return -self.kv * vz
        e = self.force_ref - fn
        self._integral += e * elapsed
        return self._accel(z, vz, e, self._integral)


class ParallelControl(_ForceBaseline):
    """Parallel force/position regulator ([4] §IV-C, static compensation).

    ``u = K_P (x_d − x) + K_F (f_d − f) + K_I ∫(f_d − f)`` (002 eq. 12): the position
    action (a spring of stiffness k_p toward the nominal path) and the force PI act in
    parallel; at steady state the integral wins, so Fn → F_ref (002 eq. 13–14). As an
    offset (outward normal, position held by the servo, e = F_ref − Fn)::

        dz = −(K_F e + K_I ∫ e dt) / (1 + k_p K_F)

    with the spring term folding into the proportional gain. Frozen in air; anti-windup
    that releases (:meth:`~lfd_deburr.control.baselines._ForceBaseline._anti_windup`).
    Defaults K_F = 0.004 mm/N, K_I = 0.4 mm/(N·s), k_p = 0 (N/mm).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        F_ref (N).
    kf : float
        K_F (mm/N), >= 0.
    ki : float
        K_I (mm/(N·s)), >= 0.
    k_p : float
        Position stiffness (N/mm), >= 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "parallel"
    _gains = PARALLEL

    # parameters, checked and set by _set_params
    kf: float
    ki: float
    k_p: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        kf: float = PARALLEL.kf,
        ki: float = PARALLEL.ki,
        k_p: float = PARALLEL.k_p,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(kf=kf, ki=ki, k_p=k_p)
        self._reset()

    def _reset(self) -> None:
        self._dz = 0.0
        self._integral = 0.0

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        if fn < self.contact_force:
            return Correction(self._dz, 0.0, 0.0, _NONE)
        e = self.force_ref - fn
        integral = self._integral + e * elapsed
        gain = 1.0 + self.k_p * self.kf
        raw = -(self.kf * e + self.ki * integral) / gain
        dz, flags = self._clamp(raw)
        if flags:
            hold = (-dz * gain - self.kf * e) / self.ki if self.ki > 0.0 else integral
            integral = self._anti_windup(raw, dz, integral, self._integral, hold)
        self._integral = integral
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)


class ParallelInnerControl(_InnerLoop):
    """Parallel force/position control ([4] §V-E, eqs. 36–39; the survey's best scheme).

    ``a = a_p + a_f`` with a position action on the path and a force action on ξ::

        a_p = p̈_d + K_V (ṗ_d − ṗ) + K_P (p_d − p)
        a_f = ξ̈ + K_V ξ̇ + K_P ξ,        ξ̈ + K_B ξ̇ = K_F (f_d − f)

    (K_V = k_v/k_a, K_P = k_p/k_a, K_B = k_b/k_a, K_F = k_f/k_a). The force loop (39) is
    an integral action on the force error, so it prevails over the position loop at rest
    (eq. 41: f∞ = f_d) and the position loop makes the offset follow ξ. Along the outward
    normal (dz = p_d − p, ζ = −ξ: both outward), e = F_ref − Fn::

        ζ̈ = −K_B ζ̇ − K_F e
        dz̈ = ζ̈ − K_V (dż − ζ̇) − K_P (dz − ζ)

    In air ζ is held (the force trajectory starts at contact, [4] §V-E) and the offset
    follows it. Anti-windup that releases: held at the offset bound with ζ beyond it, ζ is
    set to the bound and ζ̇ to 0 (nothing stored beyond the bound); held by the rate
    limit, ζ does not move further in the clamp's direction.

    Defaults [4]'s K_P = 2500 s⁻², K_V = 90 s⁻¹, K_B = 60 s⁻¹ (k_p = 2500 N/m,
    k_v = 90 N·s/m, k_b = 60 N·s/m, k_a = 1 kg); [4]'s k_f = 0.125 against its
    ≈ 10 N/mm box is a loop gain K_F k ≈ 1250 s⁻² (ζ ≈ 0.85); K_F = 27 mm/(N·s²) keeps it
    on the default plant (46 N/mm).

    Parameters
    ----------
    dt : float
        Control period (s).
    force_ref : float
        f_d (N).
    kp : float
        K_P (1/s²), >= 0.
    kv : float
        K_V (1/s), >= 0.
    kf : float
        K_F (mm/(N·s²)), >= 0.
    kb : float
        K_B (1/s), >= 0.
    contact_force, max_offset : float
        As for every baseline (N, mm).
    """

    name = "parallel-inner"
    _gains = PARALLEL_INNER

    # parameters, checked and set by _set_params
    kp: float
    kv: float
    kf: float
    kb: float

    def __init__(
        self,
        dt: float = 0.004,
        force_ref: float = DEFAULT_FORCE_REF,
        kp: float = PARALLEL_INNER.kp,
        kv: float = PARALLEL_INNER.kv,
        kf: float = PARALLEL_INNER.kf,
        kb: float = PARALLEL_INNER.kb,
        contact_force: float = CONTACT.contact_force,
        max_offset: float = CONTACT.max_offset,
        limits: Limits | None = None,
    ) -> None:
        super().__init__(dt, force_ref, contact_force, max_offset, limits)
        self._set_params(kp=kp, kv=kv, kf=kf, kb=kb)
        self._reset()

    def _reset(self) -> None:
        super()._reset()
        self._zeta = 0.0  # ζ, the force loop's offset (mm)
        self._wzeta = 0.0  # ζ̇ (mm/s)

    def _force_action(self, fn: float, elapsed: float) -> float:
        """Advance eq. 39's ζ by ``elapsed`` (s) at force ``fn`` (N); ζ̈ (mm/s²). In air ζ
        is held."""
        if fn < self.contact_force:
            self._wzeta = 0.0
            return 0.0
        azeta = -self.kb * self._wzeta - self.kf * (self.force_ref - fn)
        self._wzeta += azeta * elapsed
        self._zeta += self._wzeta * elapsed
        return azeta

    def _accel(self, z: float, vz: float, azeta: float) -> float:
        """Eqs. 36–38's a = a_p + a_f (mm/s²) at offset ``z`` (mm), velocity ``vz`` (mm/s)."""
        return azeta - self.kv * (vz - self._wzeta) - self.kp * (z - self._zeta)

    def resolved_acceleration(self, z: float, vz: float, fn: float, elapsed: float) -> float:
        """[4] eq. 17's input ``a`` (mm/s², outward) on a torque-driven axis: this law on the
        *measured* offset ``z`` (mm) and velocity ``vz`` (mm/s) at force ``fn`` (N) (see
        :meth:`ForceInnerVelocityControl.resolved_acceleration`)."""
        return self._accel(z, vz, self._force_action(fn, elapsed))

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        zeta_old = self._zeta
        azeta = self._force_action(fn, elapsed)
        raw, dz, flags = self._move(self._accel(self._dz, self._vz, azeta), elapsed)
        if flags:
            side = 1.0 if raw > dz else -1.0 if raw < dz else 0.0
            if abs(dz) >= self._offset_limit and (dz > 0.0) == (side > 0):
                if (self._zeta - dz) * side > 0.0:  # ζ beyond the bound: store nothing there
                    self._zeta, self._wzeta = dz, 0.0
            elif (self._zeta - zeta_old) * side > 0.0:  # rate limit: ζ no further that way
                self._zeta, self._wzeta = zeta_old, 0.0
        self._dz = dz
        return Correction(dz, 0.0, 0.0, flags)


# ---------------------------------------------------------------------------- [5]


class TorqueImpedance(Policy):
    """Base of [5]'s torque laws (1-DOF joint: θ rad, τ N·m, τ_s the torque the
    environment applies to the robot, negative when a wall at larger θ pushes back).

    Target impedance (004 eq. 1): ``M_d(θ̈_d − θ̈) + B_d(θ̇_d − θ̇) + K_d(θ_d − θ) + τ_s = 0``;
    ideal velocity (eq. 20): ``θ̇_ideal = ∫ [θ̈_d + M_d⁻¹(τ_s + K_d(θ_d − θ) + B_d(θ̇_d − θ̇))] dt``.
    ``damping_contact`` replaces B_d while |τ_s| > ``contact_torque`` (004: 20 → 120).

    :meth:`torque` returns the actuator torque, within ±``max_torque`` and within
    ``max_torque_rate · dt`` of the last one. :meth:`step` (the pose-offset interface)
    sends the target impedance's compliant offset (see the module doc).

    Parameters
    ----------
    dt : float
        Control period (s) (004: 0.001).
    mass, damping, stiffness : float
        M_d (kg·m²) > 0, B_d (N·m·s/rad) >= 0, K_d (N·m/rad) >= 0 (004: 1, 20, 100).
    damping_contact : float
        B_d in contact (004: 120).
    contact_torque : float
        |τ_s| (N·m) above which the joint is in contact.
    max_torque : float
        Torque bound (N·m), > 0.
    max_torque_rate : float
        Torque-rate bound (N·m/s), > 0.
    limits : Limits, optional
        Bounds of the pose offsets :meth:`step` sends.
    """

    name = "torque-impedance"
    _param_names: tuple[str, ...] = (
        "dt",
        "mass",
        "damping",
        "stiffness",
        "damping_contact",
        "contact_torque",
        "max_torque",
        "max_torque_rate",
    )
    _ranges = {
        "mass": (1e-4, 1e3),
        "damping": (0.0, 1e5),
        "stiffness": (0.0, 1e6),
        "damping_contact": (0.0, 1e5),
        "contact_torque": (0.0, 1e3),
        "max_torque": (1e-3, 1e4),
        "max_torque_rate": (1e-3, 1e8),
    }

    def __init__(
        self,
        dt: float = 0.001,
        mass: float = 1.0,
        damping: float = 20.0,
        stiffness: float = 100.0,
        damping_contact: float = 120.0,
        contact_torque: float = 0.5,
        max_torque: float = 239.0,
        max_torque_rate: float = 1e6,
        limits: Limits | None = None,
    ):
        super().__init__(dt, limits if limits is not None else DEFAULT_LIMITS)
        self.mass = positive_float(mass, "mass")
        self.damping = nonnegative_float(damping, "damping")
        self.stiffness = nonnegative_float(stiffness, "stiffness")
        self.damping_contact = nonnegative_float(damping_contact, "damping_contact")
        self.contact_torque = nonnegative_float(contact_torque, "contact_torque")
        self.max_torque = positive_float(max_torque, "max_torque")
        self.max_torque_rate = positive_float(max_torque_rate, "max_torque_rate")
        self._check_gains()
        for name, (lo, hi) in self._ranges.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise InputError(name, f"must be within [{lo:g}, {hi:g}], got {value:g}")
        self._reset()
        self._step_law = bounded_law(self)  # forces within ±FORCE_RANGE, restart on error

    def _check_gains(self) -> None:
        """Subclasses validate their own gains here."""

    def get_params(self) -> dict[str, Any]:
        """The constructor's parameters."""
        return {k: getattr(self, k) for k in self._param_names}

    def _reset(self) -> None:
        self._w_ideal = 0.0  # θ̇_ideal (rad/s)
        self._w_cmd = 0.0  # NAC's θ̇_cmd (rad/s)
        self._tau = 0.0
        self._x = 0.0  # pose-offset interface: dz (mm)
        self._v = 0.0

    # -- pose-offset interface -----------------------------------------------------------
    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        # target impedance on the offset (mm, N): M_d in N·s²/mm, B_d N·s/mm, K_d N/mm
        m, b, k = self.mass / 1000.0, self.damping / 1000.0, self.stiffness / 1000.0
        accel = (fn - b * self._v - k * self._x) / m
        self._v += accel * elapsed
        x, bits = bound(
            self._x + self._v * elapsed,
            self._last.dz,
            self.limits.max_dz,
            self.limits.max_rate * self.dt,
        )
        if bits:
            self._v = 0.0
        self._x = x
        return Correction(x, 0.0, 0.0, Flag.CLAMPED if bits else _NONE)

    # -- torque interface ----------------------------------------------------------------
    def _impedance_accel(
        self, q: float, qd: float, tau_s: float, q_d: float, qd_d: float, qdd_d: float
    ) -> float:
        """θ̈_d + M_d⁻¹(τ_s + K_d(θ_d − θ) + B_d(θ̇_d − θ̇)) (rad/s²)."""
        b = self.damping_contact if abs(tau_s) > self.contact_torque else self.damping
        return float(qdd_d + (tau_s + self.stiffness * (q_d - q) + b * (qd_d - qd)) / self.mass)

    def torque(
        self,
        t: float,
        q: float,
        qd: float,
        qdd: float,
        tau_s: float,
        tau_prev: float,
        q_d: float,
        qd_d: float,
        qdd_d: float,
        dt: float,
    ) -> float:
        """Actuator torque (N·m) for one cycle.

        Parameters
        ----------
        t : float
            Time (s).
        q, qd, qdd : float
            Measured angle (rad), velocity (rad/s), acceleration (rad/s²).
        tau_s : float
            Sensed environment torque (N·m).
        tau_prev : float
            Torque applied in the previous cycle (N·m) (TDE's τ_{t−L}).
        q_d, qd_d, qdd_d : float
            Desired angle, velocity, acceleration.
        dt : float
            Period (s).
        """
        vals = (q, qd, qdd, tau_s, tau_prev, q_d, qd_d, qdd_d, dt)
        if not all(math.isfinite(v) for v in vals) or dt <= 0.0:
            return self._tau  # hold: a non-finite sample never reaches the law
        u = self._impedance_accel(q, qd, tau_s, q_d, qd_d, qdd_d)
        self._w_ideal += u * dt
        try:
            raw = float(self._law(u, q, qd, qdd, tau_s, tau_prev, q_d, qd_d, dt))
        except (ArithmeticError, ValueError):
            raw = math.nan
        if not math.isfinite(raw):
            raw = self._tau
        tau, _ = bound(raw, self._tau, self.max_torque, self.max_torque_rate * dt)
        self._tau = tau
        return tau

    @abstractmethod
    def _law(
        self,
        u: float,
        q: float,
        qd: float,
        qdd: float,
        tau_s: float,
        tau_prev: float,
        q_d: float,
        qd_d: float,
        dt: float,
    ) -> float:
        """The joint torque (N·m) of this control law for the ideal impedance acceleration
        ``u`` (rad/s²) and the measured joint state, torque and target of this sample."""


class TDEIVFControl(TorqueImpedance):
    """TDE + ideal velocity feedback ([5] eq. 21, the proposed control)::

        τ = τ_{t−L} − M̄ θ̈_{t−L} + M̄ [u + Γ (θ̇_ideal − θ̇)]

    with u the target-impedance acceleration (eq. 14). TDE (first two terms) cancels the
    soft nonlinearities; Γ(θ̇_ideal − θ̇) the hard ones (Coulomb, stiction).
    004: M̄ = 0.15 kg·m², Γ = 20 /s.

    Parameters
    ----------
    m_bar : float
        M̄ (kg·m²), > 0.
    gamma : float
        Γ (1/s), >= 0.
    (others as :class:`TorqueImpedance`)
    """

    name = "tde-ivf"
    _param_names = TorqueImpedance._param_names + ("m_bar", "gamma")
    _ranges = {**TorqueImpedance._ranges, "m_bar": (1e-4, 1e3), "gamma": (0.0, 1e4)}

    def __init__(
        self, dt: float = 0.001, m_bar: float = 0.15, gamma: float = 20.0, **kw: Any
    ) -> None:
        self.m_bar = positive_float(m_bar, "m_bar")
        self.gamma = nonnegative_float(gamma, "gamma")
        super().__init__(dt, **kw)

    def _law(
        self,
        u: float,
        q: float,
        qd: float,
        qdd: float,
        tau_s: float,
        tau_prev: float,
        q_d: float,
        qd_d: float,
        dt: float,
    ) -> float:
        return tau_prev - self.m_bar * qdd + self.m_bar * (u + self.gamma * (self._w_ideal - qd))


class IFBICControl(TDEIVFControl):
    """Internal-force-based impedance control ([5] eq. 38): TDE without the ideal
    velocity feedback, ``τ = τ_{t−L} − M̄ θ̈_{t−L} + M̄ u``. 004: M̄ = 0.15 kg·m²."""

    name = "ifbic"

    def __init__(self, dt: float = 0.001, m_bar: float = 0.15, **kw: Any) -> None:
        super().__init__(dt, m_bar=m_bar, gamma=0.0, **kw)


class NACControl(TorqueImpedance):
    """Natural admittance control ([5] eq. 37)::

        τ = K_d(θ_d − θ) + B_d(θ̇_d − θ̇) + G_v(θ̇_cmd − θ̇),
        θ̇_cmd = ∫ M_d⁻¹ [τ_s + K_d(θ_d − θ) + B_d(θ̇_d − θ̇)] dt

    004: G_v = 98 N·m·s/rad.

    Parameters
    ----------
    gv : float
        G_v (N·m·s/rad), >= 0.
    """

    name = "nac"
    _param_names = TorqueImpedance._param_names + ("gv",)
    _ranges = {**TorqueImpedance._ranges, "gv": (0.0, 1e5)}

    def __init__(self, dt: float = 0.001, gv: float = 98.0, **kw: Any) -> None:
        self.gv = nonnegative_float(gv, "gv")
        super().__init__(dt, **kw)

    def _law(
        self,
        u: float,
        q: float,
        qd: float,
        qdd: float,
        tau_s: float,
        tau_prev: float,
        q_d: float,
        qd_d: float,
        dt: float,
    ) -> float:
        b = self.damping_contact if abs(tau_s) > self.contact_torque else self.damping
        spring_damper = self.stiffness * (q_d - q) + b * (qd_d - qd)
        self._w_cmd += dt * (tau_s + spring_damper) / self.mass
        return spring_damper + self.gv * (self._w_cmd - qd)


class SVFControl(TorqueImpedance):
    """Simplified velocity feedback ([5] eq. 39): ``τ = K_s (θ̇_ideal − θ̇)``.
    004: K_s = 85 N·m·s/rad.

    Parameters
    ----------
    ks : float
        K_s (N·m·s/rad), >= 0.
    """

    name = "svf"
    _param_names = TorqueImpedance._param_names + ("ks",)
    _ranges = {**TorqueImpedance._ranges, "ks": (0.0, 1e5)}

    def __init__(self, dt: float = 0.001, ks: float = 85.0, **kw: Any) -> None:
        self.ks = nonnegative_float(ks, "ks")
        super().__init__(dt, **kw)

    def _law(
        self,
        u: float,
        q: float,
        qd: float,
        qdd: float,
        tau_s: float,
        tau_prev: float,
        q_d: float,
        qd_d: float,
        dt: float,
    ) -> float:
        return self.ks * (self._w_ideal - qd)


#: Position-offset laws registered as product policies (the factory adds them).
FORCE_CONTROL: dict[str, type[Policy]] = {
    cls.name: cls
    for cls in (
        ImpedanceControl,
        HybridImpedanceControl,
        MPOImpedanceControl,
        StiffnessControl,
        ForceInnerVelocityControl,
        ForceInnerPositionControl,
        ParallelControl,
        ParallelInnerControl,
    )
}
#: Source 004's torque laws (for :class:`~lfd_deburr.sim.dynamic.FrictionJoint`).
TORQUE_LAWS: dict[str, type[TorqueImpedance]] = {
    cls.name: cls for cls in (TDEIVFControl, NACControl, IFBICControl, SVFControl)
}
