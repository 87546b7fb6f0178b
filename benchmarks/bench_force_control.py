"""The sources' force-control claims, each checked on a family of cells it was not tuned on.

    PYTHONPATH=. python benchmarks/bench_force_control.py [--cells 8] [--short]

Every claim is a sentence of its paper turned into a test on one cell; it is run on a
family of cells drawn once (seed ``SEED``) from the stated ``RANGES`` (environment
stiffness, axis mass, servo bandwidth, sensor noise, setpoint, friction), and the verdict is
the share of cells where it holds, with the figures of every cell where it does not. The
paper's own metric definitions are used (its settling band; a response that is outside the
band at the end of the record "never settles" and is reported so, never as a number).

One tuning procedure for every law compared (``tuned``): each law keeps the gains it was
designed with on the experiment's nominal cell (its documented defaults, designed against
the default plant gain k_eff = 46.2 N/mm, or the paper's values); on another cell every
force-loop gain is multiplied by ``k_design / k_eff`` (an impedance's mass and damping by
``k_eff / k_design``), with k_eff = K_env K_s / (K_env + K_s) from the cell's stated
environment and servo stiffnesses — the loop gain a user sets from a calibration. Nothing
is tuned per law or per cell. The experiments' paths are scaled the same way: the nominal
path presses as hard, in units of the target force, on every cell.

Under a minute for the nominal cell and eight others (``--short``: three cells, shorter runs,
≈ 15 s).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from lfd_deburr.control import make_policy
from lfd_deburr.control.baselines import DEFAULT_PLANT_GAIN
from lfd_deburr.control.force_control import TORQUE_LAWS, MPOImpedanceControl
from lfd_deburr.control.gains import GAINS, gain_specs
from lfd_deburr.control.limits import Limits
from lfd_deburr.sim.dynamic import (
    PAPER_000,
    PAPER_001,
    PAPER_002,
    DynamicCell,
    DynamicCellConfig,
    FrictionJoint,
    FrictionJointConfig,
    TorqueAxis,
    TorqueAxisConfig,
    force_metrics,
    quintic_segments,
)
from lfd_deburr.sim.profiles import large_upsets, random_burrs, scallops

#: wide limits for the experiments (the papers' steps are larger than a deburring offset)
WIDE = Limits(max_dz=10.0, max_rate=100.0)
#: every law may move 5 mm (the papers' walls need more than the 1 mm product default)
MAX_OFFSET = 5.0
#: the family's seed, fixed before the first run
SEED = 31

#: dry friction (N) of a family cell's axis at friction ×1 (the papers' cells have none)
COULOMB = 1.0
#: v_s (rad/s) of the Stribeck curve of every family cell's joint (the nominal 004 joint
#: has Coulomb friction and stiction only)
STRIBECK = 0.02
#: the ranges the family is drawn from (uniform; env_stiffness log-uniform)
RANGES: dict[str, tuple[float, float]] = {
    "env_stiffness": (8.0, 50.0),  # N/mm: wall K_env; grind mode scales k_c by K_env / 20
    "mass": (3.0, 8.0),  # kg, the moving mass of the axis
    "servo_bandwidth": (150.0, 330.0),  # rad/s, sqrt(K_s / m): K_s from it and the mass
    "noise": (0.05, 0.5),  # N, force-sensor noise (std)
    "setpoint": (0.7, 1.3),  # × the paper's target force (000: × its depth of cut)
    "friction": (0.5, 2.0),  # × nominal friction: axis damping and COULOMB; 004's joint
}


@dataclass(frozen=True)
class Cell:
    """One member of the family (units as in :data:`RANGES`)."""

    name: str
    env_stiffness: float = 20.0
    mass: float = 5.0
    servo_bandwidth: float = math.sqrt(290.0 / 0.005)
    noise: float = 0.2
    setpoint: float = 1.0
    friction: float = 1.0

    @property
    def servo_stiffness(self) -> float:
        """K_s (N/mm) = ω_s² m."""
        return self.servo_bandwidth**2 * self.mass / 1000.0

    def dynamic(self, base: DynamicCellConfig) -> DynamicCellConfig:
        """``base`` (a paper's cell) with this cell's values; the servo damping keeps
        ζ ≈ 0.7, the axis damping is the friction factor × the base's, its dry friction
        the factor × ``COULOMB``. The nominal cell is
        ``base`` itself."""
        if self == NOMINAL:
            return base
        ks, m = self.servo_stiffness, self.mass / 1000.0
        return replace(
            base,
            env_stiffness=self.env_stiffness,
            removal_parameter=base.removal_parameter * 20.0 / self.env_stiffness,
            mass=self.mass,
            servo_stiffness=ks,
            servo_damping=1.4 * math.sqrt(ks * m),
            noise_std=self.noise * base.noise_std / 0.2,
            damping=base.damping * self.friction,
            coulomb=COULOMB * self.friction,
        )

    def joint(self, base: FrictionJointConfig) -> FrictionJointConfig:
        """004's joint with this cell's values (no servo: it is torque-driven)."""
        if self == NOMINAL:
            return base
        return replace(
            base,
            inertia=base.inertia * self.mass / 5.0,
            wall_stiffness=base.wall_stiffness * self.env_stiffness / 20.0,
            torque_noise=base.torque_noise * self.noise / 0.2,
            viscous=base.viscous * self.friction,
            coulomb=base.coulomb * self.friction,
            stiction=base.stiction * self.friction,
            stribeck_velocity=STRIBECK,
        )

    def row(self) -> str:
        return (
            f"K_env {self.env_stiffness:.3g} N/mm, m {self.mass:.3g} kg, "
            f"ω_s {self.servo_bandwidth:.0f} rad/s (K_s {self.servo_stiffness:.0f} N/mm), "
            f"noise {self.noise:.2g} N, setpoint ×{self.setpoint:.2f}, "
            f"friction ×{self.friction:.2f}"
        )


NOMINAL = Cell("nominal")


def family(n: int = 8, seed: int = SEED) -> list[Cell]:
    """``n`` cells drawn from :data:`RANGES` with ``seed``."""
    rng = np.random.default_rng(seed)
    cells = []
    for i in range(n):
        v = {}
        for key, (lo, hi) in RANGES.items():
            u = rng.uniform()
            v[key] = lo * (hi / lo) ** u if key == "env_stiffness" else lo + (hi - lo) * u
        cells.append(Cell(f"c{i + 1}", **v))
    return cells


def k_eff(cfg: DynamicCellConfig) -> float:
    """The force-per-offset gain (N/mm) a quasi-static loop sees on ``cfg``."""
    k_env = cfg.env_stiffness if cfg.mode == "wall" else cfg.k_c
    return k_env * cfg.servo_stiffness / (k_env + cfg.servo_stiffness)


#: the gains the tuning rule scales: +1 × k_design / k_eff, −1 × k_eff / k_design (each
#: gain's ``scaling`` in the laws' table, lfd_deburr/control/gains.py)
FORCE_GAINS: dict[str, dict[str, int]] = {
    law: {n: g.scaling for n, g in gain_specs(table).items() if g.scaling}
    for law, table in GAINS.items()
}


def tuned(name: str, k_design: float, k_cell: float, dt: float, **params):
    """The law ``name`` with ``params`` (its design on the nominal cell, defaults for the
    rest) and its force-loop gains scaled from ``k_design`` to ``k_cell`` (N/mm)."""
    probe = make_policy(name, dt=dt, **params).get_params()
    ratio = k_design / k_cell
    for gain, sign in FORCE_GAINS[name].items():
        params[gain] = probe[gain] * ratio**sign
    params.setdefault("max_offset", MAX_OFFSET)
    return make_policy(name, dt=dt, limits=WIDE, **params)


# ---------------------------------------------------------------------------- 001
def experiment_001(duration: float = 5.0, seed: int = 0, cell: Cell | None = None) -> dict:
    """[3]'s force tracking against a wall: the nominal path starts 1 mm above the wall and
    ramps into it at 5 mm/s to the depth where the uncompensated force is 2 f_d; at 60 % of
    the run the wall steps toward the tool by the distance that adds 0.2 f_d ([3]'s 20 mm
    base step; 0.2 mm on the nominal cell). Fixed impedance (K_d = [3]'s K_d0 = 1 N/mm)
    against MPO (N = 20); M_d, B_d scaled with the wall by the tuning rule, MPO's contact
    model K_ext the cell's wall (as [3] identified its K_ext)."""
    cfg = cell.dynamic(PAPER_001) if cell else PAPER_001
    f_d = 20.0 * (cell.setpoint if cell else 1.0)
    k, k0 = k_eff(cfg), k_eff(PAPER_001)
    depth, step = 2.0 * f_d / k, 0.2 * f_d / k
    t_step = 0.6 * duration

    def wall(t, y):
        return step if t >= t_step else 0.0

    def znom(t):
        return max(1.0 - 5.0 * t, -depth)

    imp = {"force_ref": f_d, "mass": 0.005, "damping": 0.6}
    laws = {
        "impedance": tuned("admittance", k0, k, cfg.dt, stiffness=1.0, **imp),
        "mpo": tuned("mpo-impedance", k0, k, cfg.dt, k_env=cfg.env_stiffness, **imp),
        # [3] gives no K_max: the same law capped at its K_d0, where the fixed law sits
        "mpo-kd0": tuned("mpo-impedance", k0, k, cfg.dt, k_env=cfg.env_stiffness, k_max=1.0, **imp),
    }
    # [3] Fig. 11a: K_d's fall with the horizon N (read 1 s after the first contact)
    for n in (10, 30):
        laws[f"mpo-n{n}"] = tuned(
            "mpo-impedance", k0, k, cfg.dt, k_env=cfg.env_stiffness, horizon=n, **imp
        )
    out = {}
    for name, pol in laws.items():
        k_trace: list[float] = []
        if isinstance(pol, MPOImpedanceControl):
            plain = pol.step

            def recorded(m, _step=plain, _pol=pol, _ks=k_trace):
                c = _step(m)
                _ks.append(_pol.current_stiffness)
                return c

            pol.step = recorded  # type: ignore[method-assign]
        tr = DynamicCell(cfg).run(pol, duration, surface=wall, z_nominal=znom, z0=1.0, seed=seed)
        before = tr.t < t_step
        m = force_metrics(tr.t[before], tr.fn[before], f_d)
        m["settling_10"] = force_metrics(tr.t[before], tr.fn[before], f_d, band=0.10)["settling"]
        m["step_overshoot"] = float(tr.fn[~before].max() - f_d)
        m["target"] = f_d
        if k_trace:
            hit = np.flatnonzero(tr.fn > 0.0)
            at = min(len(k_trace) - 1, (hit[0] if hit.size else 0) + int(round(1.0 / cfg.dt)))
            m["k_1s"] = k_trace[at]
        out[name] = m
    return out


# ---------------------------------------------------------------------------- 002
#: [4]'s schemes: static model-based compensation (§IV) and dynamic (§V)
LAWS_002 = (
    "stiffness",  # §IV-A
    "impedance",  # §V-A
    "admittance",  # position-based impedance
    "parallel",  # §IV-C (§IV-B force control at its default k_p = 0)
    "force-inner-velocity",  # §V-C
    "force-inner-position",  # §V-D
    "parallel-inner",  # §V-E
)


def experiment_002(duration: float = 1.5, seed: int = 0, cell: Cell | None = None) -> dict:
    """[4]'s case study on a wall: the nominal path approaches from 0.5 mm above at
    10 mm/s to the depth where the uncompensated force is 1.13 F_ref (1.5 mm into the
    nominal 20 N/mm wall), each scheme asked for F_ref = 24.75 N × setpoint; then the
    surface higher than programmed by the distance that adds 0.19 F_ref ([4] raised its
    box by 25 mm; 0.25 mm on the nominal cell)."""
    cfg = cell.dynamic(PAPER_002) if cell else PAPER_002
    f_ref = 24.75 * (cell.setpoint if cell else 1.0)
    k = k_eff(cfg)
    depth, raise_by = 1.13 * f_ref / k, 0.19 * f_ref / k
    out = {}
    for name in LAWS_002:
        res = {}
        for label, height in (("nominal", 0.0), ("raised", raise_by)):
            pol = tuned(name, DEFAULT_PLANT_GAIN, k, cfg.dt, force_ref=f_ref)
            tr = DynamicCell(cfg).run(
                pol,
                duration,
                surface=lambda t, y, _h=height: _h,
                z_nominal=lambda t: max(0.5 - 10.0 * t, -depth),
                z0=0.5,
                seed=seed,
            )
            res[label] = force_metrics(tr.t, tr.fn, f_ref)
        out[name] = {
            "target": f_ref,
            "steady_error": res["nominal"]["steady_error"],
            "steady_error_raised": res["raised"]["steady_error"],
            "peak": res["nominal"]["impact"],
            "peak_raised": res["raised"]["impact"],
            "settling": res["nominal"]["settling"],
        }
    return out


#: [4] §V's laws on the torque-driven axis
LAWS_002_TORQUE = ("force-inner-velocity", "force-inner-position", "parallel-inner")
#: dry friction (N) of the torque-driven axis at friction ×1, outside the inverse dynamics
COULOMB_TORQUE = 2.0


def experiment_002_torque(duration: float = 1.5, seed: int = 0, cell: Cell | None = None) -> dict:
    """[4] §V where the survey ran it: a force-driven axis with inverse dynamics (eq. 15)
    whose model has the viscous friction only (eq. 16), the dry friction left as η
    (:class:`~lfd_deburr.sim.dynamic.TorqueAxis`). The tool rests on the surface with
    3 N and is asked for F_ref = 24.75 N × setpoint; the laws' gains by the tuning rule
    with the surface's own stiffness as the plant gain (no servo in between)."""
    c = cell or NOMINAL
    cfg = TorqueAxisConfig(
        mass=c.mass,
        viscous=0.1 * c.friction,
        coulomb=COULOMB_TORQUE * c.friction,
        env_stiffness=c.env_stiffness,
        noise_std=c.noise,
    )
    f_ref = 24.75 * c.setpoint
    axis, z0 = TorqueAxis(cfg), -3.0 / cfg.env_stiffness
    out = {}
    for name in LAWS_002_TORQUE:
        law = tuned(name, DEFAULT_PLANT_GAIN, cfg.env_stiffness, cfg.dt, force_ref=f_ref)
        out[name] = _axis_metrics(axis.run(law, duration, z0=z0, seed=seed), f_ref)
    # §IV-B with static model-based compensation on the same axis (eq. 9): a PD position
    # loop around the force PI's offset, f_d fed forward. Its PD is §V-D's inner loop
    # (K_P, K_V) × the axis mass, so both schemes have the same position bandwidth and
    # differ in the compensation alone; the PI by the tuning rule against what the offset
    # sees through that loop, K_env K_s / (K_env + K_s).
    inner = make_policy("force-inner-position").get_params()
    k_s, k_v = inner["kp"] * cfg.mass / 1000.0, inner["kv"] * cfg.mass / 1000.0
    k_static = cfg.env_stiffness * k_s / (cfg.env_stiffness + k_s)
    law = tuned("parallel", DEFAULT_PLANT_GAIN, k_static, cfg.dt, force_ref=f_ref)
    tr = axis.run_static(law, duration, k_s, k_v, feedforward=f_ref, z0=z0, seed=seed)
    out["parallel"] = _axis_metrics(tr, f_ref)
    return out


def _axis_metrics(tr, f_ref: float) -> dict:
    m = force_metrics(tr.t, tr.fn, f_ref)
    return {
        "target": f_ref,
        "steady_error": m["steady_error"],
        "peak": m["impact"],
        "settling": m["settling"],
    }


# ---------------------------------------------------------------------------- 000
#: feed (mm) after which 000's peak force is read (past the entry impact)
ENTRY = 5.0
#: switching's damage limit, × F_ref ([2]'s limit is above the nominal force)
F_LIM = 1.25


def experiment_000(length: float = 60.0, seed: int = 0, cell: Cell | None = None) -> dict:
    """[2]'s burr models at 12 mm/s on ETG steel: form error (material left), RMS force
    error about F_ref = k_eff h_c and peak force (after the first ``ENTRY`` mm) of the
    standard process, impedance, hybrid
    impedance and switching control with its damage limit F_lim = 1.25 F_ref ([2]: position
    control below the limit, force control at it)."""
    cfg = cell.dynamic(PAPER_000) if cell else PAPER_000
    k, k0 = k_eff(cfg), k_eff(PAPER_000)
    scale = cell.setpoint if cell else 1.0
    burrs = (
        ("sinusoidal", random_burrs(0.5 * scale, length=length, seed=seed), 0.5 * scale),
        (
            "large upset",
            large_upsets(0.4 * scale, length=max(length, 90.0), seed=seed),
            0.4 * scale,
        ),
        ("scallop", scallops(0.3 * scale, length=length), 0.3 * scale),
    )
    out = {}
    for burr, prof, hc in burrs:
        f_ref = k * hc  # the force the standard process holds on the smooth edge
        duration = prof.length / cfg.feed
        laws = {
            "none": None,
            "impedance": tuned(
                "impedance",
                k0,
                k,
                cfg.dt,
                force_ref=f_ref,
                stiffness=300.0,
                mass=0.05,
                damping=10.0,
            ),
            "hybrid-impedance": tuned(
                "hybrid-impedance", k0, k, cfg.dt, force_ref=f_ref, mass=0.02, damping=4.0
            ),
            "switching": tuned(
                "switching", k0, k, cfg.dt, force_limit=F_LIM * f_ref, kf=2.0, kfi=10.0
            ),
        }
        row = {}
        for name, pol in laws.items():
            tr = DynamicCell(cfg).run(
                pol, duration, profile=prof, z_nominal=0.0, z0=0.0, y0=0.0, seed=seed
            )
            on = tr.fn > 0
            # the wheel enters at full depth: its first millimetres are an impact no law
            # sees coming (the same for all), so the peak is read after them
            past_entry = tr.y >= ENTRY
            row[name] = {
                "f_ref": f_ref,
                "rms_force_error": float(np.sqrt(np.mean((tr.fn[on] - f_ref) ** 2))),
                "peak_force": float(tr.fn[past_entry].max()),
                # s spent above 1.1 F_lim (the switching law's limit, 1.25 F_ref)
                "over_limit": float(np.sum(tr.fn[past_entry] > 1.1 * F_LIM * f_ref) * cfg.dt),
                "form_error": tr.form_error(),
            }
        out[burr] = row
    return out


# ---------------------------------------------------------------------------- 004
def _trajectory_004(scale: float = 1.0, hold: float = 0.20):
    """004 Fig. 3 in shape: fast free-space swings (0–6 s), then a command through the
    wall at 0.15 rad to ``hold`` rad (impact near 8 s), held there (the realised stiffness
    is read over the last 4 s but one)."""
    s = scale
    pts = [
        (0, 0.0),
        (1 * s, -0.4),
        (2 * s, 0.0),
        (3 * s, -0.4),
        (4 * s, 0.0),
        (5 * s, -0.4),
        (6 * s, 0.0),
        (7 * s, 0.0),
        (8.5 * s, hold),
        (12 * s, hold),
        (16 * s, hold),
        (20 * s, hold),
        (21 * s, hold),
    ]
    return quintic_segments(pts), 6 * s, 7 * s, (16 * s, 20 * s), 21 * s


def experiment_004(scale: float = 1.0, seed: int = 0, cell: Cell | None = None) -> dict:
    """Free-space tracking error, impact torque and realised stiffness of [5]'s four laws
    (their paper gains, torque laws need no plant-gain rule) on a joint with Coulomb
    friction and stiction; the hold angle is 0.05 rad × setpoint beyond the wall."""
    cfg = cell.joint(FrictionJointConfig()) if cell else FrictionJointConfig()
    hold = cfg.wall_angle + 0.05 * (cell.setpoint if cell else 1.0)
    traj, t_free, t_contact_from, (t_hold0, t_hold1), duration = _trajectory_004(scale, hold)
    joint = FrictionJoint(cfg)
    out = {}
    for name in ("tde-ivf", "nac", "ifbic", "svf"):
        law = TORQUE_LAWS[name]()
        tr = joint.run(law, traj, duration, seed=seed)
        free = tr.t < t_free
        err = float(np.max(np.abs(tr.q_desired[free] - tr.q[free])))
        hits = np.flatnonzero(tr.contact & (tr.t >= t_contact_from))
        first = hits[0] if hits.size else len(tr.t) - 1
        impact = float(np.max(-tr.tau_s[first : first + int(1.0 * scale / cfg.dt)]))
        window = (tr.t >= t_hold0 + 1.0 * scale) & (tr.t < t_hold1)
        dq = tr.q_desired[window] - tr.q[window]
        k_real = float(np.mean(-tr.tau_s[window]) / np.mean(dq)) if np.mean(dq) > 0 else math.nan
        out[name] = {"free_error": err, "impact": impact, "stiffness": k_real}
    return out


# ---------------------------------------------------------------------------- claims
def _fmt(v) -> str:
    if isinstance(v, float) and v == math.inf:
        return "never"
    if isinstance(v, float) and v != v:
        return "—"  # a ratio against a response that never settles
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _faster(a: float, b: float) -> bool:
    """``a`` settles and settles sooner than ``b`` (which may never settle)."""
    return math.isfinite(a) and (a < b)


@dataclass(frozen=True)
class Claim:
    """One paper sentence as a test of one cell's results."""

    key: str
    source: str
    experiment: str
    holds: Callable[[dict], bool]
    figures: Callable[[dict], str]


def _integral_ok(r: dict, name: str) -> bool:
    m = r[name]
    tol = 0.02 * m["target"]
    return abs(m["steady_error"]) <= tol and abs(m["steady_error_raised"]) <= tol


def _moves(r: dict, name: str) -> bool:
    m = r[name]
    return abs(m["steady_error_raised"] - m["steady_error"]) > 0.05 * m["target"]


def _se(r: dict, name: str) -> str:
    m = r[name]
    return (
        f"{name} steady {_fmt(m['steady_error'])} / raised {_fmt(m['steady_error_raised'])} N "
        f"(F_ref {m['target']:.3g})"
    )


def _form(r: dict, burrs: tuple[str, ...]) -> list[tuple[str, bool, str]]:
    rows = []
    for burr in burrs:
        row = r[burr]
        best = min(("impedance", "hybrid-impedance"), key=lambda n: row[n]["form_error"])
        ok = row["switching"]["form_error"] <= row[best]["form_error"]
        rows.append(
            (
                burr,
                ok,
                f"{burr}: switching {row['switching']['form_error']:.3g} vs {best} "
                f"{row[best]['form_error']:.3g} mm",
            )
        )
    return rows


CLAIMS: tuple[Claim, ...] = (
    Claim(
        "001-settling",
        "[3] Fig. 10b: MPO settles into the 5 % band faster than fixed impedance "
        "(5.27 → 3.79 s, −28.1 %)",
        "001",
        lambda r: _faster(r["mpo"]["settling"], r["impedance"]["settling"]),
        lambda r: (
            f"impedance {_fmt(r['impedance']['settling'])} s, "
            f"MPO {_fmt(r['mpo']['settling'])} s (10 % band: {_fmt(r['impedance']['settling_10'])}"
            f" / {_fmt(r['mpo']['settling_10'])} s); steady error {_fmt(r['impedance']['steady_error'])}"
            f" / {_fmt(r['mpo']['steady_error'])} N"
        ),
    ),
    Claim(
        "001-settling-kd0",
        "the same, MPO with K_max = K_d0 (= the fixed law's stiffness; [3] states no K_max)",
        "001",
        lambda r: _faster(r["mpo-kd0"]["settling"], r["impedance"]["settling"]),
        lambda r: (
            f"impedance {_fmt(r['impedance']['settling'])} s, "
            f"MPO (K_max = K_d0) {_fmt(r['mpo-kd0']['settling'])} s"
        ),
    ),
    Claim(
        "001-horizon",
        "[3] Fig. 11a: the longer the horizon, the faster K_d falls (N = 30 below N = 10, "
        "1 s after contact, by > 1 %)",
        "001",
        lambda r: r["mpo-n30"]["k_1s"] < 0.99 * r["mpo-n10"]["k_1s"],
        lambda r: (
            f"K_d at 1 s: N = 10 {r['mpo-n10']['k_1s']:.3g}, N = 30 {r['mpo-n30']['k_1s']:.3g} N/mm"
        ),
    ),
    Claim(
        "001-overshoot",
        "[3]: MPO's overshoot after the base step is lower (14.44 → 10.1 N)",
        "001",
        lambda r: r["mpo"]["step_overshoot"] < r["impedance"]["step_overshoot"],
        lambda r: (
            f"impedance {_fmt(r['impedance']['step_overshoot'])} N, "
            f"MPO {_fmt(r['mpo']['step_overshoot'])} N"
        ),
    ),
    Claim(
        "002-integral",
        "[4] eqs. 11/14, 35, 41: with an integral on the force error (parallel regulator, "
        "force with inner position loop, parallel control) f∞ = f_d, wherever the surface "
        "is (|steady error| <= 2 % on both surfaces)",
        "002",
        lambda r: all(
            _integral_ok(r, n) for n in ("parallel", "force-inner-position", "parallel-inner")
        ),
        lambda r: "; ".join(
            _se(r, n)
            for n in ("parallel", "force-inner-position", "parallel-inner")
            if not _integral_ok(r, n)
        ),
    ),
    Claim(
        "002-static",
        "[4] eqs. 7, 22: stiffness and impedance control's steady force depends on where "
        "the surface is (changes by > 5 % of F_ref when it is raised)",
        "002",
        lambda r: _moves(r, "stiffness") and _moves(r, "impedance"),
        lambda r: "; ".join(_se(r, n) for n in ("stiffness", "impedance") if not _moves(r, n)),
    ),
    Claim(
        "002-VC",
        "[4] eq. 32, Fig. 9: force control with inner velocity loop (P only) does not reach "
        "the target (|steady error| > 2 %)",
        "002",
        lambda r: (
            abs(r["force-inner-velocity"]["steady_error"])
            > 0.02 * r["force-inner-velocity"]["target"]
        ),
        lambda r: _se(r, "force-inner-velocity"),
    ),
    Claim(
        "002-VC-torque",
        "[4] eq. 32 where the survey ran it (force-driven axis, inverse dynamics without "
        "the dry friction): §V-C misses the target (|steady error| > 2 %)",
        "002-torque",
        lambda r: (
            abs(r["force-inner-velocity"]["steady_error"])
            > 0.02 * r["force-inner-velocity"]["target"]
        ),
        lambda r: (
            f"force-inner-velocity steady {_fmt(r['force-inner-velocity']['steady_error'])}"
            f" N (F_ref {r['force-inner-velocity']['target']:.3g})"
        ),
    ),
    Claim(
        "002-VD-torque",
        "[4] eqs. 35, 41 on the same axis: the integral of §V-D and §V-E removes it "
        "(|steady error| <= 2 %)",
        "002-torque",
        lambda r: all(
            abs(r[n]["steady_error"]) <= 0.02 * r[n]["target"]
            for n in ("force-inner-position", "parallel-inner")
        ),
        lambda r: "; ".join(
            f"{n} steady {_fmt(r[n]['steady_error'])} N (F_ref {r[n]['target']:.3g})"
            for n in ("force-inner-position", "parallel-inner")
            if abs(r[n]["steady_error"]) > 0.02 * r[n]["target"]
        ),
    ),
    Claim(
        "002-IVB-torque",
        "[4] eq. 11 on the same axis with static model-based compensation (eq. 9: a PD "
        "position loop around §IV-B's force PI, f_d fed forward): the integral removes "
        "the unmodelled dry friction's effect (|steady error| <= 2 %)",
        "002-torque",
        lambda r: abs(r["parallel"]["steady_error"]) <= 0.02 * r["parallel"]["target"],
        lambda r: (
            f"parallel steady {_fmt(r['parallel']['steady_error'])} N "
            f"(F_ref {r['parallel']['target']:.3g})"
        ),
    ),
    Claim(
        "002-VD-torque-faster",
        "[4] §V, §V-D on the same axis: dynamic model-based compensation (§V-D) settles "
        "faster than static (§IV-B, eq. 9) after a step in f_d from rest in contact",
        "002-torque",
        lambda r: _faster(r["force-inner-position"]["settling"], r["parallel"]["settling"]),
        lambda r: (
            f"force-inner-position {_fmt(r['force-inner-position']['settling'])} s, "
            f"parallel (static) {_fmt(r['parallel']['settling'])} s"
        ),
    ),
    Claim(
        "002-VE-torque",
        "[4] §V-E on the same axis: parallel control's force peak is lower than the "
        "static parallel regulator's (§IV-C, eq. 12)",
        "002-torque",
        lambda r: r["parallel-inner"]["peak"] < r["parallel"]["peak"],
        lambda r: (
            f"parallel-inner {_fmt(r['parallel-inner']['peak'])} N, "
            f"parallel (static) {_fmt(r['parallel']['peak'])} N"
        ),
    ),
    Claim(
        "002-VD",
        "[4] §V-D: force control with inner position loop responds faster than §IV-B's "
        "force control (5 % settling, parallel regulator at k_p = 0)",
        "002",
        lambda r: _faster(r["force-inner-position"]["settling"], r["parallel"]["settling"]),
        lambda r: (
            f"force-inner-position {_fmt(r['force-inner-position']['settling'])} s, "
            f"parallel {_fmt(r['parallel']['settling'])} s"
        ),
    ),
    Claim(
        "002-VE",
        "[4] §V-E: parallel control's force peak is 'greatly reduced' against the "
        "parallel regulator's (§IV-C)",
        "002",
        lambda r: r["parallel-inner"]["peak"] < r["parallel"]["peak"],
        lambda r: (
            f"parallel-inner {_fmt(r['parallel-inner']['peak'])} N, "
            f"parallel {_fmt(r['parallel']['peak'])} N"
        ),
    ),
    Claim(
        "002-VE-raised",
        "[4] §V-E: on the raised surface parallel control's transient force is larger",
        "002",
        lambda r: r["parallel-inner"]["peak_raised"] > r["parallel-inner"]["peak"],
        lambda r: (
            f"peak {_fmt(r['parallel-inner']['peak'])} N, raised "
            f"{_fmt(r['parallel-inner']['peak_raised'])} N"
        ),
    ),
    Claim(
        "000-form",
        "[2] §IV, ch. V: switching control leaves a more accurate edge than impedance and "
        "hybrid impedance (smaller form error; F_lim = 1.25 F_ref): random burrs, scallops",
        "000",
        lambda r: all(ok for _, ok, _ in _form(r, ("sinusoidal", "scallop"))),
        lambda r: "; ".join(text for _, ok, text in _form(r, ("sinusoidal", "scallop")) if not ok),
    ),
    Claim(
        "000-form-upsets",
        "the same on large upsets",
        "000",
        lambda r: all(ok for _, ok, _ in _form(r, ("large upset",))),
        lambda r: "; ".join(text for _, ok, text in _form(r, ("large upset",)) if not ok),
    ),
    Claim(
        "000-limit",
        "[2] ch. V: switching holds the force at its limit (time above 1.1 F_lim at most "
        "half the standard process's, where that exceeds it; past the entry)",
        "000",
        lambda r: all(
            row["switching"]["over_limit"] <= 0.5 * row["none"]["over_limit"]
            for row in r.values()
            if row["none"]["over_limit"] > 0.0
        ),
        lambda r: "; ".join(
            f"{burr}: above 1.1 F_lim for {row['switching']['over_limit']:.3g} s "
            f"(standard process {row['none']['over_limit']:.3g} s; peak "
            f"{row['switching']['peak_force']:.3g} vs {row['none']['peak_force']:.3g} N, "
            f"F_lim {F_LIM * row['switching']['f_ref']:.3g} N)"
            for burr, row in r.items()
            if row["none"]["over_limit"] > 0.0
            and row["switching"]["over_limit"] > 0.5 * row["none"]["over_limit"]
        ),
    ),
    Claim(
        "004-free",
        "[5] Fig. 4: TDE + IVF has the smallest free-space tracking error",
        "004",
        lambda r: min(r, key=lambda n: r[n]["free_error"]) == "tde-ivf",
        lambda r: ", ".join(f"{n} {m['free_error']:.3g} rad" for n, m in r.items()),
    ),
    Claim(
        "004-impact",
        "[5] Fig. 5: TDE + IVF has the smallest impact torque",
        "004",
        lambda r: min(r, key=lambda n: r[n]["impact"]) == "tde-ivf",
        lambda r: ", ".join(f"{n} {m['impact']:.3g} N·m" for n, m in r.items()),
    ),
    Claim(
        "004-stiffness",
        "[5] Table III: TDE + IVF realises the target stiffness (100.41 for 100 N·m/rad: "
        "within 1 %)",
        "004",
        lambda r: abs(r["tde-ivf"]["stiffness"] - 100.0) <= 1.0,
        lambda r: f"tde-ivf K = {_fmt(r['tde-ivf']['stiffness'])} N·m/rad",
    ),
    Claim(
        "004-ivf",
        "[5] §III: the ideal-velocity feedback removes the friction's error (TDE + IVF "
        "below IFBIC, TDE alone, in free space)",
        "004",
        lambda r: r["tde-ivf"]["free_error"] < r["ifbic"]["free_error"],
        lambda r: (
            f"tde-ivf {r['tde-ivf']['free_error']:.3g}, ifbic {r['ifbic']['free_error']:.3g} rad"
        ),
    ),
)


def run_family(cells: list[Cell], short: bool = False) -> dict[str, dict[str, dict]]:
    """Every experiment on every cell: ``{experiment: {cell name: result}}``."""
    runs = {
        "001": lambda c: experiment_001(3.0 if short else 5.0, cell=c),
        "002": lambda c: experiment_002(1.0 if short else 1.5, cell=c),
        "002-torque": lambda c: experiment_002_torque(1.0 if short else 1.5, cell=c),
        "000": lambda c: experiment_000(30.0 if short else 60.0, cell=c),
        "004": lambda c: experiment_004(0.5, cell=c),
    }
    return {exp: {c.name: run(c) for c in cells} for exp, run in runs.items()}


def verdicts(results: dict[str, dict[str, dict]]) -> list[tuple[Claim, int, int, list[str]]]:
    """``(claim, cells where it holds, cells, failing cells' figures)`` for every claim."""
    out = []
    for claim in CLAIMS:
        per_cell = results[claim.experiment]
        fails = [
            f"{name}: {claim.figures(r)}" for name, r in per_cell.items() if not claim.holds(r)
        ]
        out.append((claim, len(per_cell) - len(fails), len(per_cell), fails))
    return out


NOTES = """
Notes (why a claim does not reproduce here; docs/design.md §5):
- 001-settling: fixed impedance at K_d0 = 1 N/mm leaves a steady error
  K_d / (K_d + k_eff) of the path's excess force, ≈ 5 % of f_d on the nominal cell and
  3–11 % on the family's: its
  "settling" is when noise stops crossing the band's edge, so it swings between a few
  tenths of a second and "never" from cell to cell. MPO starts stiff (K_max, held
  0.2 s) and settles only once K_d has fallen below ≈ K_d0. Its gain is where
  fixed impedance sits on the band's edge, not a faster transient.
- 001-horizon: eq. 19's J falls monotonically as K_d falls whenever the tool presses a
  wall stiffer than K_d (at rest E_f = K_d x_e), so every horizon drives K_d down at the
  trust region's rate: the schedule's shape is the trust region's, not N's.
- 002-VC: the survey's eq. 32 error is the model-compensation residue η of a
  torque-controlled arm (p̈ = a − η); on a position-servoed axis the law's acceleration
  is integrated into the commanded offset, which at rest needs K_F e = 0 exactly: no η,
  no steady error. On the force-driven axis with inverse dynamics (002-VC-torque) the
  unmodelled dry friction holds the axis while |m K_F e| <= F_c, and it does reproduce.
- 002-VD-torque-faster, 002-VE-torque: on the force-driven axis §IV-B/§IV-C run as
  eq. 9 writes them, f_d fed forward through a PD as stiff as §V-D's inner loop. The
  feedforward puts the step's force on the wall as soon as the PD settles, while §V-D's
  inner loop waits for its PI's reference: static compensation settles sooner after a
  step in f_d from rest in contact, and neither scheme overshoots much, so which peak is
  lower is a matter of hundredths. [4]'s transient advantage is not this experiment's.
- 000-form-upsets: on an upset switching goes to force control at F_lim and backs off
  the path, leaving the upset's top; impedance (K = 300 N/mm) backs off less, and the
  standard process (position control throughout) least: none removes the upset in one
  pass.
- 002-VD, 002-VE: both act through the same position servo, whose stiffness is the
  "inner loop" of every offset law; [4]'s transient gain is that of inverse dynamics
  on a torque-controlled arm. §V-E's position loop lags its force action (the peak is
  higher, not lower, on most cells).
- 004-impact: in the simulated joint the impact torque is set by the contact damping
  B_d = 120 and the wall; TDE + IVF, IFBIC and SVF are close and which is lowest
  changes with the cell (SVF or IFBIC up to 20 % lower on 4 of the 8).
- 004-stiffness: the hold is stick–slip under stiction; TDE + IVF's K is within 2.2 %
  on every cell (the other laws' too), within 1 % on few.
"""


def step_cost(name: str, cycles: int = 2000, **params) -> np.ndarray:
    """Wall time (µs) of each of ``cycles`` steps of ``name`` in contact (a force
    alternating around its reference, so the laws keep working)."""
    from lfd_deburr.control.base import Measurement

    pol = make_policy(name, dt=0.01, limits=WIDE, **params)
    f0 = pol.get_params()["force_ref"]
    out = np.empty(cycles)
    clock = time.perf_counter_ns
    for i in range(cycles):
        m = Measurement((i + 1) * 0.01, f0 + (3.0 if i % 50 < 25 else -3.0))
        t = clock()
        pol.step(m)
        out[i] = (clock() - t) / 1000.0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=8, help="cells in the family (>= 1)")
    ap.add_argument("--short", action="store_true", help="three cells, shorter runs")
    args = ap.parse_args(argv)
    if args.cells < 1:
        ap.error("--cells must be >= 1")
    n = 3 if args.short else args.cells
    cells = family(n)
    print(f"## the family: {n} cells, seed {SEED}, ranges {RANGES}")
    for c in [NOMINAL, *cells]:
        print(f"- {c.name}: {c.row()}")
    t0 = time.perf_counter()
    results = run_family(cells, short=args.short)
    nominal = run_family([NOMINAL], short=args.short)
    elapsed = time.perf_counter() - t0

    print("\n## verdicts (share of the family's cells where the claim holds)")
    print("| claim | paper | nominal cell | family | failing cells |")
    print("|---|---|---|---|---|")
    nominal_v = {c.key: ok for c, ok, _, _ in verdicts(nominal)}
    for claim, ok, total, fails in verdicts(results):
        print(
            f"| {claim.key} | {claim.source} | {'holds' if nominal_v[claim.key] else 'fails'} "
            f"| {ok}/{total} ({100 * ok / total:.0f} %) | {' · '.join(fails) or '—'} |"
        )

    print("\n## 001 per cell (5 % band; 'never' = outside the band at the end)")
    print(
        "| cell | settling (s) imp / MPO / MPO K_max = K_d0 | MPO / imp | 10 % band imp / MPO "
        "(s) | steady error imp / MPO (N) | step overshoot imp / MPO (N) |"
    )
    print("|---|---|---|---|---|---|")
    for name, r in {**nominal["001"], **results["001"]}.items():
        i, m, m0 = r["impedance"], r["mpo"], r["mpo-kd0"]
        ratio = m["settling"] / i["settling"] if math.isfinite(i["settling"]) else math.nan
        print(
            f"| {name} | {_fmt(i['settling'])} / {_fmt(m['settling'])} / "
            f"{_fmt(m0['settling'])} | {_fmt(ratio)} | "
            f"{_fmt(i['settling_10'])} / {_fmt(m['settling_10'])} | "
            f"{_fmt(i['steady_error'])} / {_fmt(m['steady_error'])} | "
            f"{_fmt(i['step_overshoot'])} / {_fmt(m['step_overshoot'])} |"
        )

    print("\n## 002 per cell: steady error nominal / raised (N), peak (N)")
    print("| cell | " + " | ".join(LAWS_002) + " |")
    print("|---" * (len(LAWS_002) + 1) + "|")
    for name, r in {**nominal["002"], **results["002"]}.items():
        cols = [
            f"{_fmt(r[n]['steady_error'])} / {_fmt(r[n]['steady_error_raised'])}, "
            f"{_fmt(r[n]['peak'])}"
            for n in LAWS_002
        ]
        print(f"| {name} | " + " | ".join(cols) + " |")

    print(
        "\n## 002 on the force-driven axis (dry friction unmodelled): steady error (N), "
        "settling (s), peak (N); §V inverse dynamics, `parallel` static compensation"
    )
    axis_laws = (*LAWS_002_TORQUE, "parallel")
    print("| cell | " + " | ".join(axis_laws) + " |")
    print("|---" * (len(axis_laws) + 1) + "|")
    for name, r in {**nominal["002-torque"], **results["002-torque"]}.items():
        cols = [
            f"{_fmt(r[n]['steady_error'])}, {_fmt(r[n]['settling'])}, {_fmt(r[n]['peak'])}"
            for n in axis_laws
        ]
        print(f"| {name} | " + " | ".join(cols) + " |")

    print("\n## 000 per cell: form error (mm) none / impedance / hybrid / switching")
    print("| cell | sinusoidal | large upset | scallop |")
    print("|---|---|---|---|")
    for name, r in {**nominal["000"], **results["000"]}.items():
        cols = [
            " / ".join(
                f"{r[b][n]['form_error']:.3g}"
                for n in ("none", "impedance", "hybrid-impedance", "switching")
            )
            for b in ("sinusoidal", "large upset", "scallop")
        ]
        print(f"| {name} | " + " | ".join(cols) + " |")

    print("\n## 004 per cell: free-space error (mrad) / impact (N·m) / K (N·m/rad)")
    print("| cell | tde-ivf | nac | ifbic | svf |")
    print("|---|---|---|---|---|")
    for name, r in {**nominal["004"], **results["004"]}.items():
        cols = [
            f"{1000 * r[n]['free_error']:.3g} / {r[n]['impact']:.3g} / {_fmt(r[n]['stiffness'])}"
            for n in ("tde-ivf", "nac", "ifbic", "svf")
        ]
        print(f"| {name} | " + " | ".join(cols) + " |")
    print(NOTES)
    print("## cost of one control cycle (µs; the MPO law's prediction is its cost)")
    print("| law | median | p99 | median / admittance's |")
    print("|---|---|---|---|")
    base = step_cost("admittance", force_ref=20.0)
    for name in ("admittance", "mpo-impedance", "force-inner-position", "parallel-inner"):
        c = base if name == "admittance" else step_cost(name, force_ref=20.0)
        print(
            f"| {name} | {np.median(c):.1f} | {np.percentile(c, 99):.1f} | "
            f"{np.median(c) / np.median(base):.1f}× |"
        )
    print(f"\n({elapsed:.0f} s for {n + 1} cells)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
