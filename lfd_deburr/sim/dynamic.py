"""A dynamic cell: the tool axis along the surface normal as mass–damper–actuator in contact.

Citations [1]–[5] are the numbered references of docs/design.md (References).

The static plant (:mod:`lfd_deburr.sim.plant`) solves the force/deflection fixed point each
cycle, right for the form error DMP-L/DMP-AL leave. The force-control papers the baselines
come from judge *transients* — settling time, overshoot, impact force — so they need a cell
with inertia. This module has two:

:class:`DynamicCell` (sources 000, 001, 002)
    One axis along the outward normal z (docs/design.md §3: z out of the material, mm). A position
    servo (the robot's joint loop, stiffness ``servo_stiffness`` = 290 N/mm: the linear
    robot the static plant modelled before its thesis fit, which the force-control
    experiments were tuned on (docs/design.md §5)) drives the tool mass::

        m z̈ = K_s (z_cmd − z) − C_s ż − c ż − F_c sgn ż + Fn,       z_cmd = z_nom(t) + dz

    (F_c the optional dry friction of the axis, ``coulomb``; it sticks within ±F_c).

    ``dz`` is the correction the :class:`~lfd_deburr.control.base.Policy` sends (through the
    one output clamp of :mod:`lfd_deburr.control.limits`, like every policy). Contact:

    - ``mode="grind"``: [2] eq. 2.21 with the tool moving at feed v_t along y and at
      v_n = −ż into the material: ``Fn = [v_t + (0.285 D/d + 1) v_n⁺] d b / Λ_m`` with
      d = max(0, s(y) − z) the engaged depth, s(y) the profile (the burr models of 000
      ch. IV are :func:`~lfd_deburr.sim.profiles.random_burrs`, ``large_upsets``,
      ``scallops``). The tool cuts the surface down to z as it passes (form error).
    - ``mode="wall"``: an elastic environment ``Fn = K_env d`` ([3]'s virtual
      grinding object, K_ext = 20 000 N/m = 20 N/mm; no material removal).

    Fn is measured with white noise (``noise_std``) and handed to the policy once per
    control period ``dt``; the mechanics are integrated with ``substeps`` per period
    (semi-implicit Euler; the plunge term implicitly, it is stiff). The machined surface
    goes to the same scanner as the static plant's (:meth:`DynamicTrace.scan`).

:class:`FrictionJoint` ([5])
    One revolute joint (rad, N·m) driven by *torque*, with viscous + Coulomb friction and
    stiction (Karnopp model; optionally a Stribeck curve between them), against a stiff wall, sampled at 1 kHz with a resolver of the
    paper's resolution. The source's controllers are torque laws
    (:class:`~lfd_deburr.control.force_control.TorqueImpedance`); the joint calls their
    ``torque`` method.

Parameters each paper used, and where ours differ (our cell is not theirs):

- 001 (floating-base grinding robot): M_d = 1 kg, B_d = 20 N·s/m, K_d0 = 1000 N/m,
  K_ext = 20 000 N/m, 10 ms sampling, 20 N target. Here in mm: M_d = 0.001 N·s²/mm,
  B_d = 0.02 N·s/mm, K_d0 = 1 N/mm, K_env = 20 N/mm, dt = 0.01 s.
- 004 (SCARA joint 1): 1 kHz, aluminium plate ≈ 150 000 N/m (≈ 13 500 N·m/rad at the
  0.3 m lever), I ≈ 1 kg·m², target M_d = 1 kg·m², B_d = 20 (free space) → 120 N·m·s/rad
  (contact), K_d = 100 N·m/rad; resolver 4096 pulses/rev behind a 100:1 harmonic drive.
  Friction values are ours (the paper does not identify them; it says Coulomb friction and
  stiction reach ≈ 30 % of the motor torque).
- 000 (SCARA deburring, ETG steel): D = 50.8 mm, b = 10 mm, v_t = 12 mm/s,
  Λ_m = 5.3484e-10 m³/(s·N) = 0.535 mm³/(s·N) (k_c = v_t b/Λ_m ≈ 224 N/mm),
  h_c = 0.5 mm; random-height sinusoidal burrs h_a = 0.05 mm at 2 /mm, large upsets
  0.6 mm × 20 mm, scallops 0.21 mm at 0.2 /mm.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from lfd_deburr._validation import nonnegative_float, positive_float, positive_int
from lfd_deburr.control.base import Measurement, Policy
from lfd_deburr.errors import InputError

__all__ = [
    "DynamicCellConfig",
    "DynamicCell",
    "DynamicTrace",
    "FrictionJointConfig",
    "FrictionJoint",
    "TorqueAxisConfig",
    "TorqueAxis",
    "AxisTrace",
    "JointTrace",
    "force_metrics",
    "quintic_segments",
    "PAPER_001",
    "PAPER_002",
    "PAPER_000",
]


#: Below this |ż| (mm/s) an axis with dry friction can stick (Karnopp band).
STICK_VELOCITY = 0.01


@dataclass(frozen=True)
class DynamicCellConfig:
    """Parameters of :class:`DynamicCell` (units mm, N, s, kg).

    Attributes
    ----------
    dt : float
        Control period (s), > 0 (001: 10 ms; the project's cell: 4 ms).
    substeps : int
        Integration steps per control period, >= 1.
    mass : float
        Moving mass of the tool axis (kg), > 0.
    damping : float
        Structural damping c (N·s/mm), >= 0.
    coulomb : float
        Dry (Coulomb) friction of the axis (N), >= 0; 0 (default) leaves viscous friction
        only. Karnopp: below ``STICK_VELOCITY`` the axis sticks while the servo's and the
        contact's force together are within ±coulomb (a deadband of ±coulomb / K_s).
    servo_stiffness : float
        Position-servo stiffness K_s (N/mm), > 0; 290 N/mm: the linear robot of docs/design.md §5.
    servo_damping : float
        Position-servo damping C_s (N·s/mm), >= 0. With the defaults the servo alone has
        ω ≈ 240 rad/s and ζ ≈ 0.7 (5 kg, 290 N/mm, 1.6 + 0.1 N·s/mm).
    mode : {"grind", "wall"}
        Contact law (see the module doc).
    env_stiffness : float
        K_env (N/mm) of the wall mode, > 0.
    feed : float
        Tangential speed v_t (mm/s), > 0.
    width : float
        Width of cut b (mm), > 0.
    wheel_diameter : float
        D (mm), > 0.
    removal_parameter : float
        Λ_m (mm³/(s·N)), > 0. Default 0.0727: k_c = 0.5 · 8 / Λ_m = 55 N/mm, the static
        plant's default.
    noise_std : float
        Force-sensor noise (N, standard deviation), >= 0.
    plunge_coefficient : float
        The 0.285 of eq. 2.21's ``0.285 D/d · v_n`` term, >= 0 (0 drops it). At the thesis's
        0.5 mm/s feed the term is large: 0.285 D b / Λ_m ≈ 1600 N·s/mm with the defaults,
        so plunging into the material against K_s = 290 N/mm has a time constant of
        ≈ 5.5 s (at [2]'s 12 mm/s, ≈ 0.9 s).
    """

    dt: float = 0.004
    substeps: int = 8
    mass: float = 5.0
    damping: float = 0.1
    coulomb: float = 0.0
    servo_stiffness: float = 290.0
    servo_damping: float = 1.6
    mode: str = "grind"
    env_stiffness: float = 20.0
    feed: float = 0.5
    width: float = 8.0
    wheel_diameter: float = 50.8
    removal_parameter: float = 0.5 * 8.0 / 55.0
    noise_std: float = 0.2
    plunge_coefficient: float = 0.285

    def __post_init__(self):
        for name in (
            "dt",
            "mass",
            "servo_stiffness",
            "env_stiffness",
            "feed",
            "width",
            "wheel_diameter",
            "removal_parameter",
        ):
            object.__setattr__(self, name, positive_float(getattr(self, name), name))
        for name in ("damping", "coulomb", "servo_damping", "noise_std", "plunge_coefficient"):
            object.__setattr__(self, name, nonnegative_float(getattr(self, name), name))
        object.__setattr__(self, "substeps", positive_int(self.substeps, "substeps"))
        if self.mode not in ("grind", "wall"):
            raise InputError("mode", f"must be 'grind' or 'wall', got {self.mode!r}")

    @property
    def k_c(self) -> float:
        """Cutting stiffness v_t b / Λ_m (N/mm) of eq. 2.21 at v_n = 0."""
        return self.feed * self.width / self.removal_parameter


#: Source 001's experiment: wall K_ext = 20 N/mm, 10 ms sampling.
PAPER_001 = DynamicCellConfig(dt=0.01, substeps=20, mode="wall", env_stiffness=20.0, noise_std=0.2)
#: Source 002's case study in our units: a compliant surface (wall mode) of 20 N/mm, 4 ms.
PAPER_002 = DynamicCellConfig(dt=0.004, substeps=8, mode="wall", env_stiffness=20.0, noise_std=0.2)
#: Source 000's ETG grinding (v_t = 12 mm/s, b = 10 mm, Λ_m = 0.535 mm³/(s·N)).
PAPER_000 = DynamicCellConfig(
    dt=0.004,
    substeps=8,
    mode="grind",
    feed=12.0,
    width=10.0,
    removal_parameter=0.53484,
    noise_std=0.5,
)


@dataclass
class DynamicTrace:
    """One run of :class:`DynamicCell`, one entry per control cycle.

    Attributes
    ----------
    t : numpy.ndarray
        Time (s).
    fn : numpy.ndarray
        True normal force (N).
    fn_measured : numpy.ndarray
        Measured normal force handed to the policy (N).
    z : numpy.ndarray
        Tool position along the outward normal (mm).
    dz : numpy.ndarray
        Correction sent by the policy (mm).
    y : numpy.ndarray
        Feed position (mm).
    left : numpy.ndarray
        Material left above the desired surface z = 0 at ``y`` after the pass (mm), grind
        mode only (NaN in wall mode or outside the part).
    """

    t: np.ndarray
    fn: np.ndarray
    fn_measured: np.ndarray
    z: np.ndarray
    dz: np.ndarray
    y: np.ndarray
    left: np.ndarray
    cut_y: np.ndarray | None = field(default=None, repr=False)
    cut_z: np.ndarray | None = field(default=None, repr=False)
    width: float = 8.0

    def surface(self, x, y) -> np.ndarray:
        """The machined surface z (mm) at ``(x, y)`` (grind mode; uniform across x, this
        cell has no tilt axis), ``-inf`` off the part: what the scanner samples."""
        if self.cut_y is None:
            raise InputError("mode", "a wall-mode run machines no surface")
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        z = np.interp(y, self.cut_y, self.cut_z)
        off = (y < self.cut_y[0]) | (y > self.cut_y[-1]) | (np.abs(x) > self.width / 2.0)
        return np.where(off, -np.inf, z)

    def scan(self, rng=None, **scanner):
        """Scan the machined surface with :func:`~lfd_deburr.sim.scanner.scan_surface`
        (same scanner as the static plant; ``scanner`` are its keyword arguments)."""
        from lfd_deburr.sim.scanner import scan_surface

        return scan_surface(self.surface, float(self.cut_y[-1]), self.width, rng=rng, **scanner)

    def form_error(self) -> float:
        """Mean |material left| over the machined span (mm); NaN in wall mode."""
        ok = np.isfinite(self.left)
        return float(np.mean(np.abs(self.left[ok]))) if ok.any() else math.nan


class DynamicCell:
    """The dynamic normal-axis cell (see the module doc).

    Parameters
    ----------
    config : DynamicCellConfig
    """

    def __init__(self, config: DynamicCellConfig | None = None):
        self.config = config if config is not None else DynamicCellConfig()

    def run(
        self,
        policy: Policy | None,
        duration: float,
        *,
        surface: Callable[[float, float], float] | None = None,
        profile=None,
        z_nominal: Callable[[float], float] | float = 0.0,
        z0: float = 1.0,
        y0: float = 0.0,
        seed: int = 0,
    ) -> DynamicTrace:
        """Run ``policy`` for ``duration`` seconds.

        Parameters
        ----------
        policy : Policy or None
            The control law (None: the standard process, no correction). It is reset first.
        duration : float
            Simulated time (s), > 0.
        surface : callable (t, y) -> float, optional
            Height of the environment under the tool (mm) in wall mode (may move in time:
            [3]'s step disturbance). Default 0.
        profile : Profile, optional
            Excess material in grind mode (its ``height(y)``); required there.
        z_nominal : callable t -> float, or float
            The nominal path of the tool (mm): the robot program before correction.
        z0 : float
            Start position of the tool (mm), at rest.
        y0 : float
            Feed position at t = 0 (mm).
        seed : int
            Seed of the force noise.
        """
        cfg = self.config
        duration = positive_float(duration, "duration")
        if cfg.mode == "grind" and profile is None:
            raise InputError("profile", "grind mode needs a profile")
        znom = z_nominal if callable(z_nominal) else (lambda t, _z=float(z_nominal): _z)
        wall = surface if surface is not None else (lambda t, y: 0.0)
        rng = np.random.default_rng(seed)
        n = int(round(duration / cfg.dt))
        h = cfg.dt / cfg.substeps
        m = cfg.mass / 1000.0  # kg → N·s²/mm
        ks, cs, c, dry = cfg.servo_stiffness, cfg.servo_damping, cfg.damping, cfg.coulomb
        grind = cfg.mode == "grind"
        b_over_lam = cfg.width / cfg.removal_parameter
        plunge = cfg.plunge_coefficient * cfg.wheel_diameter
        if grind:
            # the profile's own samples may be coarse (a straight part has two): resample
            dy = min(0.01, max(cfg.feed * h, 1e-4))  # mm, finer than one cycle's feed
            ys = np.arange(0.0, profile.length + dy, dy)
            top = np.asarray(profile.height(ys), dtype=float)  # current (partly cut) surface
            top[~np.isfinite(top)] = -np.inf
            n_top = len(top)
        out = {k: np.empty(n) for k in ("t", "fn", "fm", "z", "dz", "y")}
        if policy is not None:
            policy.reset()
        z, v, dz, fn = float(z0), 0.0, 0.0, 0.0
        t = 0.0
        for k in range(n):
            y = y0 + cfg.feed * t
            fm = fn + (cfg.noise_std * rng.standard_normal() if cfg.noise_std else 0.0)
            if policy is not None:
                dz = policy.step(Measurement(t + cfg.dt, fm, 0.0)).dz
            zc = znom(t) + dz
            for _ in range(cfg.substeps):
                y = y0 + cfg.feed * t
                c_plunge = 0.0  # N·s/mm of eq. 2.21's v_n term, integrated implicitly
                fn = 0.0
                if grind:
                    i = int(y / dy)
                    if 0 <= i < n_top - 1:
                        if top[i] > z:
                            top[i] = z  # the wheel has passed sample i: cut down to it
                        depth = top[i + 1] - z  # uncut material just ahead of the wheel
                        if depth > 0.0:
                            fn = cfg.feed * depth * b_over_lam
                            c_plunge = (plunge + depth) * b_over_lam
                else:
                    depth = wall(t, y) - z
                    if depth > 0.0:
                        fn = cfg.env_stiffness * depth
                drive = ks * (zc - z) + fn
                if dry and abs(v) < STICK_VELOCITY and abs(drive) <= dry:
                    v = 0.0  # stuck: the dry friction holds the servo and the contact
                    t += h
                    continue
                if dry:  # sliding (or breaking away): the friction opposes the motion
                    drive -= dry * math.copysign(1.0, v if v != 0.0 else drive)
                # semi-implicit: the plunge term only acts on inward motion (v < 0)
                v_free = (v + h * drive / m) / (1.0 + h * (cs + c) / m)
                if dry and v != 0.0 and v_free * v < 0.0:
                    v_free = 0.0  # friction stops the axis, it does not reverse it
                if c_plunge and v_free < 0.0:
                    v = v_free / (1.0 + h * c_plunge / (m + h * (cs + c)))
                    fn += c_plunge * (-v)
                else:
                    v = v_free
                z += v * h
                t += h
            out["t"][k], out["fn"][k], out["fm"][k] = t, fn, fm
            out["z"][k], out["dz"][k], out["y"][k] = z, dz, y
        cut_y = cut_z = None
        if grind:
            left = np.interp(out["y"], ys, top, left=np.nan, right=np.nan)
            left[(out["y"] < 0) | (out["y"] > profile.length)] = np.nan
            keep = np.isfinite(top) & (ys <= profile.length)
            cut_y, cut_z = ys[keep], top[keep]
        else:
            left = np.full(n, np.nan)
        return DynamicTrace(
            out["t"],
            out["fn"],
            out["fm"],
            out["z"],
            out["dz"],
            out["y"],
            left,
            cut_y,
            cut_z,
            float(profile.width) if grind else cfg.width,
        )


def force_metrics(
    t, f, target: float, t_start: float | None = None, band: float = 0.05, tail: float = 0.2
) -> dict:
    """The papers' force metrics of one response.

    Parameters
    ----------
    t, f : array_like
        Time (s) and force (N).
    target : float
        Target force (N), > 0.
    t_start : float, optional
        Start of the response (s); default the first contact (f > 0).
    band : float
        Settling band, a fraction of ``target`` (the papers: 5 %).
    tail : float
        Fraction of the record at its end averaged for the steady state.

    Returns
    -------
    dict
        ``settling`` (s from t_start to the last exit from the band; inf if it never
        settles), ``overshoot`` (N above target, >= 0), ``steady_error`` (N, mean of the
        tail minus target), ``rms_error`` (N, after t_start), ``impact`` (N, peak force).
    """
    t = np.asarray(t, float)
    f = np.asarray(f, float)
    if t_start is None:
        hit = np.flatnonzero(f > 0.0)
        t_start = float(t[hit[0]]) if hit.size else float(t[0])
    sel = t >= t_start
    ts, fs = t[sel], f[sel]
    outside = np.abs(fs - target) > band * target
    if not outside.any():
        settling = 0.0
    elif outside[-1]:
        settling = math.inf
    else:
        last = np.flatnonzero(outside)[-1]
        settling = float(ts[last + 1] - t_start)
    n_tail = max(1, int(len(fs) * tail))
    return {
        "settling": settling,
        "overshoot": float(max(0.0, fs.max() - target)),
        "steady_error": float(np.mean(fs[-n_tail:]) - target),
        "rms_error": float(np.sqrt(np.mean((fs - target) ** 2))),
        "impact": float(fs.max()),
    }


# ---------------------------------------------------------------------------- [5]


@dataclass(frozen=True)
class FrictionJointConfig:
    """Parameters of :class:`FrictionJoint` (rad, N·m, s).

    Attributes
    ----------
    dt : float
        Control period (s); 004: 1 ms.
    substeps : int
        Integration steps per period.
    inertia : float
        Joint inertia I (kg·m²); 004 link 1: 1.0.
    viscous : float
        Viscous friction (N·m·s/rad), >= 0.
    coulomb : float
        Coulomb friction (N·m), >= 0.
    stiction : float
        Breakaway torque (N·m), >= coulomb.
    stick_velocity : float
        Below this |θ̇| (rad/s) the joint can stick (Karnopp band).
    stribeck_velocity : float
        v_s (rad/s) of the Stribeck curve: sliding friction
        ``F_c + (F_s − F_c) exp(−(θ̇ / v_s)²)``, falling from the breakaway torque to the
        Coulomb level as the joint speeds up; 0 (default) gives Coulomb friction alone.
    wall_angle : float
        Angle of the wall (rad); 004: 0.15. The joint is free below it.
    wall_stiffness : float
        Environment stiffness (N·m/rad): 150 000 N/m at a 0.3 m lever ≈ 13 500.
    resolution : float
        Encoder step (rad): 2π / (4096 · 100).
    torque_noise : float
        Torque-sensor noise (N·m, standard deviation).
    max_torque : float
        Actuator saturation (N·m): 2.39 N·m × 100 ≈ 239.
    """

    dt: float = 0.001
    substeps: int = 10
    inertia: float = 1.0
    viscous: float = 5.0
    coulomb: float = 10.0
    stiction: float = 14.0
    stick_velocity: float = 1e-3
    stribeck_velocity: float = 0.0
    wall_angle: float = 0.15
    wall_stiffness: float = 13500.0
    resolution: float = 2.0 * math.pi / (4096 * 100)
    torque_noise: float = 0.05
    max_torque: float = 239.0

    def __post_init__(self):
        for name in ("dt", "inertia", "stick_velocity", "wall_stiffness", "max_torque"):
            object.__setattr__(self, name, positive_float(getattr(self, name), name))
        for name in (
            "viscous",
            "coulomb",
            "stiction",
            "stribeck_velocity",
            "resolution",
            "torque_noise",
        ):
            object.__setattr__(self, name, nonnegative_float(getattr(self, name), name))
        object.__setattr__(self, "substeps", positive_int(self.substeps, "substeps"))
        if self.stiction < self.coulomb:
            raise InputError("stiction", "must be >= coulomb")

    def without_friction(self) -> FrictionJointConfig:
        """The same joint with only viscous friction."""
        return replace(self, coulomb=0.0, stiction=0.0, stribeck_velocity=0.0)

    def sliding_friction(self, v: float) -> float:
        """Magnitude (N·m) of the dry friction while sliding at ``v`` rad/s: Coulomb, plus
        the Stribeck excess ``(F_s − F_c) exp(−(v / v_s)²)`` when ``stribeck_velocity`` > 0."""
        if self.stribeck_velocity > 0.0:
            dip = math.exp(-((v / self.stribeck_velocity) ** 2))
            return self.coulomb + (self.stiction - self.coulomb) * dip
        return self.coulomb


@dataclass
class JointTrace:
    """One run of :class:`FrictionJoint`, per control cycle: time (s), desired and actual
    angle (rad), sensed environment torque τ_s (N·m, negative when the wall pushes back),
    commanded torque (N·m)."""

    t: np.ndarray
    q_desired: np.ndarray
    q: np.ndarray
    tau_s: np.ndarray
    tau: np.ndarray
    contact: np.ndarray = field(repr=False)


def quintic_segments(points) -> Callable[[float], tuple[float, float, float]]:
    """A trajectory through ``points`` = [(t0, q0), (t1, q1), ...] with fifth-order
    polynomial segments at rest at every point (004 Table I's construction).

    Returns a function t -> (q, q̇, q̈).
    """
    pts = [(float(a), float(b)) for a, b in points]
    if len(pts) < 2 or any(pts[i + 1][0] <= pts[i][0] for i in range(len(pts) - 1)):
        raise InputError("points", "need >= 2 points with increasing times")

    def f(t: float):
        if t <= pts[0][0]:
            return pts[0][1], 0.0, 0.0
        for (ta, qa), (tb, qb) in zip(pts, pts[1:]):
            if t <= tb:
                T = tb - ta
                s = (t - ta) / T
                d = qb - qa
                p = 10 * s**3 - 15 * s**4 + 6 * s**5
                dp = (30 * s**2 - 60 * s**3 + 30 * s**4) / T
                ddp = (60 * s - 180 * s**2 + 120 * s**3) / T**2
                return qa + d * p, d * dp, d * ddp
        return pts[-1][1], 0.0, 0.0

    return f


class FrictionJoint:
    """Source 004's 1-DOF experiment: a torque-driven joint with nonlinear friction.

    ``I θ̈ = τ − b θ̇ − F(θ̇) sgn θ̇ + τ_s`` while sliding (F = F_c, or the Stribeck curve
    of :meth:`FrictionJointConfig.sliding_friction`); while |θ̇| < stick_velocity and
    the net applied torque is below the breakaway torque F_s the joint sticks (Karnopp);
    ``τ_s = −K_w (θ − θ_wall)`` beyond the wall, 0 before it. The controller sees the
    encoder angle (quantised), its finite-difference velocity and acceleration, the sensed
    τ_s with noise, and the torque it applied last cycle (TDE needs it).
    """

    def __init__(self, config: FrictionJointConfig | None = None):
        self.config = config if config is not None else FrictionJointConfig()

    def run(
        self,
        law,
        trajectory: Callable[[float], tuple[float, float, float]],
        duration: float,
        q0: float = 0.0,
        seed: int = 0,
    ) -> JointTrace:
        """Run the torque law ``law`` (an object with ``reset()`` and
        ``torque(t, q, qd, qdd, tau_s, tau_prev, q_d, qd_d, qdd_d, dt)``) along
        ``trajectory`` (t -> desired θ, θ̇, θ̈) for ``duration`` s."""
        cfg = self.config
        rng = np.random.default_rng(seed)
        n = int(round(positive_float(duration, "duration") / cfg.dt))
        h = cfg.dt / cfg.substeps
        res = cfg.resolution
        law.reset()
        q, v, t = float(q0), 0.0, 0.0
        qm_prev = qm_prev2 = round(q / res) * res if res else q
        tau = 0.0
        tr = {k: np.empty(n) for k in ("t", "qd", "q", "ts", "tau", "c")}
        for k in range(n):
            qm = round(q / res) * res if res else q
            vm = (qm - qm_prev) / cfg.dt
            am = (qm - 2 * qm_prev + qm_prev2) / cfg.dt**2
            qm_prev2, qm_prev = qm_prev, qm
            tau_s_true = -cfg.wall_stiffness * (q - cfg.wall_angle) if q > cfg.wall_angle else 0.0
            tau_s = tau_s_true + cfg.torque_noise * rng.standard_normal()
            qd_, vd_, ad_ = trajectory(t)
            tau = float(law.torque(t, qm, vm, am, tau_s, tau, qd_, vd_, ad_, cfg.dt))
            tau = max(-cfg.max_torque, min(cfg.max_torque, tau))
            tr["t"][k], tr["qd"][k], tr["q"][k] = t, qd_, q
            tr["ts"][k], tr["tau"][k], tr["c"][k] = tau_s_true, tau, q > cfg.wall_angle
            for _ in range(cfg.substeps):
                env = -cfg.wall_stiffness * (q - cfg.wall_angle) if q > cfg.wall_angle else 0.0
                drive = tau + env - cfg.viscous * v
                if abs(v) < cfg.stick_velocity and abs(drive) <= cfg.stiction:
                    v = 0.0  # stuck: friction balances the applied torque
                else:
                    sgn = math.copysign(1.0, v if v != 0.0 else drive)
                    a = (drive - cfg.sliding_friction(v) * sgn) / cfg.inertia
                    v_new = v + a * h
                    if v != 0.0 and v_new * v < 0.0:
                        v_new = 0.0  # friction stops the joint, it does not reverse it
                    v = v_new
                q += v * h
                t += h
        return JointTrace(tr["t"], tr["qd"], tr["q"], tr["ts"], tr["tau"], tr["c"].astype(bool))


# ---------------------------------------------------------------------------- [4] §V


@dataclass(frozen=True)
class TorqueAxisConfig:
    """Parameters of :class:`TorqueAxis` (mm, N, s, kg).

    Attributes
    ----------
    dt : float
        Control period (s).
    substeps : int
        Integration steps per period.
    mass : float
        Moving mass m (kg), known to the inverse dynamics.
    viscous : float
        Viscous friction D (N·s/mm), known to it (eq. 16: the model's only friction).
    coulomb : float
        Dry friction F_c (N), *not* in the model (the survey's η), >= 0; Karnopp stick
        below ``STICK_VELOCITY``.
    env_stiffness : float
        Surface stiffness (N/mm), > 0.
    noise_std : float
        Force-sensor noise (N, std), >= 0; the inverse dynamics feeds the measured force
        back, so the noise acts on the axis too.
    max_force : float
        Actuator bound |u| (N), > 0.
    """

    dt: float = 0.004
    substeps: int = 8
    mass: float = 5.0
    viscous: float = 0.1
    coulomb: float = 2.0
    env_stiffness: float = 20.0
    noise_std: float = 0.2
    max_force: float = 500.0

    def __post_init__(self):
        for name in ("dt", "mass", "env_stiffness", "max_force"):
            object.__setattr__(self, name, positive_float(getattr(self, name), name))
        for name in ("viscous", "coulomb", "noise_std"):
            object.__setattr__(self, name, nonnegative_float(getattr(self, name), name))
        object.__setattr__(self, "substeps", positive_int(self.substeps, "substeps"))


@dataclass
class AxisTrace:
    """One run of :class:`TorqueAxis`, per control cycle: time (s), position z (mm,
    outward), true normal force (N), actuator force u (N)."""

    t: np.ndarray
    z: np.ndarray
    fn: np.ndarray
    u: np.ndarray


class TorqueAxis:
    """[4]'s setting on one axis: a *force*-driven axis with inverse dynamics (eq. 15).

    The survey's §V laws resolve an acceleration ``a``; the inverse dynamics with the
    viscous friction model (eq. 16) and the measured contact force is::

        u = m a + D ż − Fn_measured,        m z̈ = u + Fn − D ż − F_c sgn ż

    so ``z̈ = a − η`` with η = F_c sgn ż / m (plus the sensor noise): the unmodelled
    friction of eq. 18. The law is any object with ``reset()`` and
    ``resolved_acceleration(z, vz, fn, elapsed)`` (the §V laws of
    :mod:`lfd_deburr.control.force_control`); z is measured from the surface's nominal
    height (outward), so the law's offset is the position. :meth:`run_static` runs an
    offset law with the survey's *static* model-based compensation instead (§IV: a PD
    position loop around the offset and the desired force fed forward).
    """

    def __init__(self, config: TorqueAxisConfig | None = None):
        self.config = config if config is not None else TorqueAxisConfig()

    def run(self, law, duration: float, z0: float = 0.0, seed: int = 0) -> AxisTrace:
        """Run ``law`` for ``duration`` s from rest at ``z0`` (mm; below 0 the tool
        presses the surface, Fn = K_env (−z)), through the inverse dynamics (eq. 15)."""
        cfg = self.config
        m = cfg.mass / 1000.0  # kg → N·s²/mm
        law.reset()

        def drive(t: float, z: float, v: float, fm: float) -> float:
            a = float(law.resolved_acceleration(z, v, fm, cfg.dt))
            return m * a + cfg.viscous * v - fm  # eq. 15 with eq. 16's friction model

        return self._run(drive, duration, z0, seed)

    def run_static(
        self,
        policy: Policy,
        duration: float,
        stiffness: float,
        damping: float,
        feedforward: float = 0.0,
        z0: float = 0.0,
        seed: int = 0,
    ) -> AxisTrace:
        """Run an offset law with *static* model-based compensation ([4] §IV, eqs. 5, 9,
        12 on one axis without gravity): a PD position loop around the offset the policy
        sends, and the desired force fed forward, no inertia and no measured force::

            u = K_s (dz − z) − K_v ż − f_ff

        ``dz`` is what ``policy.step`` answers this cycle (its output clamp included), so
        the law is the one the offsets come from. With ``dz`` a force PI's offset and
        ``f_ff = f_d`` this is eq. 9 (§IV-B: k_p = K_s, k_c, k_ic = the PI's gains) and
        eq. 12 (§IV-C); with ``dz = 0`` and ``f_ff = 0``, eq. 5 (stiffness control).

        Parameters
        ----------
        policy : Policy
            The offset law (``dz`` in mm, outward).
        duration : float
            Run time (s).
        stiffness, damping : float
            K_s (N/mm) > 0 and K_v (N·s/mm) >= 0 of the position loop.
        feedforward : float
            f_ff (N), pressing into the surface, >= 0.
        z0 : float
            Start, at rest (mm).
        seed : int
            Noise seed.
        """
        k_s = positive_float(stiffness, "stiffness")
        k_v = nonnegative_float(damping, "damping")
        f_ff = nonnegative_float(feedforward, "feedforward")
        policy.reset()
        step = policy.step_values

        def drive(t: float, z: float, v: float, fm: float) -> float:
            dz = step(t + self.config.dt, fm, 0.0)[0]
            return k_s * (dz - z) - k_v * v - f_ff

        return self._run(drive, duration, z0, seed)

    def _run(
        self,
        drive: Callable[[float, float, float, float], float],
        duration: float,
        z0: float,
        seed: int,
    ) -> AxisTrace:
        """Integrate the axis under ``drive(t s, z mm, ż mm/s, measured Fn N) -> u N``,
        evaluated once per control period and held over its sub-steps."""
        cfg = self.config
        rng = np.random.default_rng(seed)
        n = int(round(positive_float(duration, "duration") / cfg.dt))
        h = cfg.dt / cfg.substeps
        m = cfg.mass / 1000.0  # kg → N·s²/mm
        z, v, t = float(z0), 0.0, 0.0
        out = {k: np.empty(n) for k in ("t", "z", "fn", "u")}
        for k in range(n):
            fn = cfg.env_stiffness * max(0.0, -z)
            fm = fn + (cfg.noise_std * rng.standard_normal() if cfg.noise_std else 0.0)
            u = drive(t, z, v, fm)
            u = max(-cfg.max_force, min(cfg.max_force, u))
            out["t"][k], out["z"][k], out["fn"][k], out["u"][k] = t, z, fn, u
            for _ in range(cfg.substeps):
                drive_f = u + cfg.env_stiffness * max(0.0, -z) - cfg.viscous * v
                if abs(v) < STICK_VELOCITY and abs(drive_f) <= cfg.coulomb:
                    v = 0.0  # stuck: the dry friction holds
                else:
                    sgn = math.copysign(1.0, v if v != 0.0 else drive_f)
                    v_new = v + h * (drive_f - cfg.coulomb * sgn) / m
                    if v != 0.0 and v_new * v < 0.0:
                        v_new = 0.0  # friction stops the axis, it does not reverse it
                    v = v_new
                z += v * h
                t += h
        return AxisTrace(out["t"], out["z"], out["fn"], out["u"])
