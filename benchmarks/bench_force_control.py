"""The source documents' force-control experiments on the dynamic cell, ours beside theirs.

    PYTHONPATH=. python benchmarks/bench_force_control.py [--short]

Prints one table per paper: the paper's figure, ours, and whether the *direction* of the
paper's claim holds on our cell (our cell is not theirs: sizes differ; where a direction
differs the row says so, and the note under the table says why).
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from lfd_deburr.control.baselines import AdmittanceControl, SwitchingControl
from lfd_deburr.control.force_control import (
    ForceInnerLoopControl,
    HybridImpedanceControl,
    IFBICControl,
    ImpedanceControl,
    MPOImpedanceControl,
    NACControl,
    ParallelControl,
    StiffnessControl,
    SVFControl,
    TDEIVFControl,
)
from lfd_deburr.control.limits import Limits
from lfd_deburr.sim.dynamic import (
    PAPER_000,
    PAPER_001,
    PAPER_002,
    DynamicCell,
    FrictionJoint,
    force_metrics,
    quintic_segments,
)
from lfd_deburr.sim.profiles import large_upsets, random_burrs, scallops

#: wide limits for the experiments (the papers' steps are larger than a deburring offset)
WIDE = Limits(max_dz=10.0, max_rate=100.0)


# ---------------------------------------------------------------------------- 001
def experiment_001(duration: float = 5.0, seed: int = 0) -> dict:
    """Approach an unknown wall (nominal path 1 mm above it, ramping 2 mm into it at
    5 mm/s), hold 20 N; at 60 % of the run the wall steps 0.2 mm toward the tool (the
    paper's 20 mm step of its floating base, scaled to our 20 N/mm wall)."""
    cell = DynamicCell(PAPER_001)
    t_step = 0.6 * duration

    def wall(t, y):
        return 0.2 if t >= t_step else 0.0

    def znom(t):
        return max(1.0 - 5.0 * t, -2.0)

    out = {}
    for name, pol in (
        (
            "impedance",
            AdmittanceControl(
                dt=0.01, force_ref=20.0, mass=0.005, damping=0.6, stiffness=1.0, limits=WIDE
            ),
        ),
        (
            "mpo",
            MPOImpedanceControl(
                dt=0.01,
                force_ref=20.0,
                mass=0.005,
                damping=0.6,
                stiffness=1.0,
                horizon=20,
                limits=WIDE,
            ),
        ),
    ):
        tr = cell.run(pol, duration, surface=wall, z_nominal=znom, z0=1.0, seed=seed)
        before = tr.t < t_step
        m = force_metrics(tr.t[before], tr.fn[before], 20.0)
        after = ~before
        m["step_overshoot"] = float(tr.fn[after].max() - 20.0)
        out[name] = m
    return out


# ---------------------------------------------------------------------------- 004
def _trajectory_004(scale: float = 1.0):
    """004 Fig. 3 in shape: fast free-space swings (0–6 s), then a command through the
    wall at 0.15 rad to 0.2 rad (impact near 8 s), held there (the realised stiffness is
    read over 17–20 s)."""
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
        (8.5 * s, 0.20),
        (12 * s, 0.20),
        (16 * s, 0.20),
        (20 * s, 0.20),
        (21 * s, 0.20),
    ]
    return quintic_segments(pts), 6 * s, 7 * s, (16 * s, 20 * s), 21 * s


def experiment_004(scale: float = 1.0, seed: int = 0) -> dict:
    """Free-space tracking error, impact torque and realised stiffness of the four laws."""
    traj, t_free, t_contact_from, (t_hold0, t_hold1), duration = _trajectory_004(scale)
    joint = FrictionJoint()
    out = {}
    for law in (TDEIVFControl(), NACControl(), IFBICControl(), SVFControl()):
        tr = joint.run(law, traj, duration, seed=seed)
        free = tr.t < t_free
        err = float(np.max(np.abs(tr.q_desired[free] - tr.q[free])))
        hits = np.flatnonzero(tr.contact & (tr.t >= t_contact_from))
        first = hits[0] if hits.size else len(tr.t) - 1
        impact = float(np.max(-tr.tau_s[first : first + int(1.0 * scale / joint.config.dt)]))
        hold = (tr.t >= t_hold0 + 1.0 * scale) & (tr.t < t_hold1)
        dq = tr.q_desired[hold] - tr.q[hold]
        k_real = float(np.mean(-tr.tau_s[hold]) / np.mean(dq)) if np.mean(dq) > 0 else math.nan
        out[law.name] = {"free_error": err, "impact": impact, "stiffness": k_real}
    return out


# ---------------------------------------------------------------------------- 002
def experiment_002(duration: float = 1.5, seed: int = 0) -> dict:
    """002's case study on our cell: a compliant surface (wall mode, 20 N/mm), the nominal
    path approaching from 0.5 mm above it at 10 mm/s to 1.5 mm into it, each scheme asked
    for 24.75 N; then the surface 0.25 mm higher than programmed (002 raised its box by
    25 mm) to show which schemes keep the force where the surface is not known."""
    cell = DynamicCell(PAPER_002)
    out = {}
    for name, make in (
        ("stiffness", lambda: StiffnessControl(k_p=30.0, limits=WIDE)),
        ("impedance", lambda: ImpedanceControl(limits=WIDE)),
        ("admittance", lambda: AdmittanceControl(limits=WIDE)),
        # gains retuned to this 20 N/mm surface (002 tuned each scheme per case)
        ("force-inner", lambda: ForceInnerLoopControl(kf=10.0, ki=100.0, limits=WIDE)),
        ("parallel", lambda: ParallelControl(limits=WIDE)),
    ):
        res = {}
        for label, height in (("nominal", 0.0), ("raised", 0.25)):
            tr = cell.run(
                make(),
                duration,
                surface=lambda t, y, _h=height: _h,
                z_nominal=lambda t: max(0.5 - 10.0 * t, -1.5),
                z0=0.5,
                seed=seed,
            )
            res[label] = force_metrics(tr.t, tr.fn, 24.75)
        out[name] = {
            "steady_error": res["nominal"]["steady_error"],
            "steady_error_raised": res["raised"]["steady_error"],
            "overshoot": res["nominal"]["overshoot"],
        }
    return out


# ---------------------------------------------------------------------------- 000
def experiment_000(length: float = 60.0, seed: int = 0) -> dict:
    """Source 000's burr models at 12 mm/s on ETG steel (Λ_m = 0.535 mm³/(s·N)): force
    error about F_ref = k_c h_c and form error (material left) of impedance, hybrid
    impedance and switching control."""
    cell = DynamicCell(PAPER_000)
    kc = PAPER_000.k_c
    k_eff = kc * PAPER_000.servo_stiffness / (kc + PAPER_000.servo_stiffness)
    out = {}
    burrs = (
        ("sinusoidal", random_burrs(0.5, length=length, seed=seed), 0.5),
        ("large upset", large_upsets(0.4, length=max(length, 90.0), seed=seed), 0.4),
        ("scallop", scallops(0.3, length=length), 0.3),
    )
    for burr, prof, hc in burrs:
        f_ref = k_eff * hc  # the force the standard process holds on the smooth edge
        duration = prof.length / PAPER_000.feed
        row = {}
        for name, pol in (
            ("none", None),
            (
                "impedance",
                ImpedanceControl(
                    force_ref=f_ref, stiffness=300.0, mass=0.05, damping=10.0, limits=WIDE
                ),
            ),
            (
                "hybrid-impedance",
                HybridImpedanceControl(force_ref=f_ref, mass=0.02, damping=4.0, limits=WIDE),
            ),
            ("switching", SwitchingControl(force_limit=f_ref, kf=2.0, kfi=10.0, limits=WIDE)),
        ):
            tr = cell.run(pol, duration, profile=prof, z_nominal=0.0, z0=0.0, y0=0.0, seed=seed)
            on = tr.fn > 0
            row[name] = {
                "rms_force_error": float(np.sqrt(np.mean((tr.fn[on] - f_ref) ** 2))),
                "peak_force": float(tr.fn.max()),
                "form_error": tr.form_error(),
            }
        out[burr] = row
    return out


NOTES = """
Notes (why ours differs from the papers):
- 001: the paper's gains (M_d = 1 kg, B_d = 20 N·s/m, K_d0 = 1000 N/m against K_ext =
  20 000 N/m) give ζ ≈ 0.07 at ω ≈ 145 rad/s, which a 10 ms loop cannot integrate; ours keep
  K_d0 = 1 N/mm and K_ext = 20 N/mm but use M_d = 0.005 N·s²/mm, B_d = 0.6 N·s/mm (ζ ≈ 0.95).
  Fixed impedance then settles only as far as its stiffness lets it (steady error
  K_d/(K_d + k_eff) of the path's excess force, ≈ 4.5 % here, at the band's edge), MPO
  drives K_d toward K_min and removes it: the gain is larger than the paper's 28 %, whose
  settling was dominated by a slow floating base. The 20 mm base step is a 0.2 mm step of
  our 20 N/mm wall.
- 004: our friction values are assumed (the paper does not identify them). TDE+IVF has the
  smallest free-space error; the impact torque is set mostly by the contact damping
  B_d = 120 and the wall, so TDE+IVF, IFBIC and SVF are within ≈ 1 % of each other (NAC,
  with no TDE, is clearly worse); which of the three is lowest depends on the seed and the
  approach speed.
- 002: the survey's steady-state ordering holds (integral schemes ≈ 0, stiffness/impedance
  leave an error that moves with the surface). Overshoot: the survey's claim that dynamic
  compensation limits the transient does not carry over — on a position-controlled axis
  every scheme already has the servo as its inner loop; our force-with-inner-loop
  overshoots more than the parallel regulator at the gains used.
- 000: F_ref is the force the standard process holds on the smooth edge. Hybrid impedance
  cuts the RMS force error on every burr model; switching helps on sinusoidal burrs and
  large upsets but not on scallops (it only acts above F_lim). Holding the force does not
  reduce the form error here: the servo's compliance (290 N/mm at 60–110 N) leaves
  0.2–0.7 mm, and a constant force leaves a constant deflection.
"""


def _fmt(v):
    return "inf" if v == math.inf else f"{v:.3g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="shorter runs (a quick check)")
    args = ap.parse_args(argv)
    short = args.short

    print("## 001 — impedance vs impedance via MPO (N = 20), 20 N target, 10 ms")
    r = experiment_001(3.0 if short else 5.0)
    imp, mpo = r["impedance"], r["mpo"]
    gain = (
        (imp["settling"] - mpo["settling"]) / imp["settling"]
        if math.isfinite(imp["settling"]) and imp["settling"] > 0
        else math.nan
    )
    print("| metric | paper impedance | paper MPO | ours impedance | ours MPO | direction |")
    print("|---|---|---|---|---|---|")
    print(
        f"| settling to 5 % (s) | 5.27 | 3.79 (−28.1 %) | {_fmt(imp['settling'])} | "
        f"{_fmt(mpo['settling'])} ({_fmt(100 * gain)} %) | "
        f"{'holds' if mpo['settling'] < imp['settling'] else 'DIFFERS'} |"
    )
    print(
        f"| overshoot after step (N) | 14.44 | 10.1 (−4.34) | {_fmt(imp['step_overshoot'])} "
        f"| {_fmt(mpo['step_overshoot'])} | "
        f"{'holds' if mpo['step_overshoot'] < imp['step_overshoot'] else 'DIFFERS'} |"
    )
    print(
        f"| steady error (N) | — | — | {_fmt(imp['steady_error'])} | "
        f"{_fmt(mpo['steady_error'])} | |"
    )

    print("\n## 004 — TDE+IVF vs NAC, IFBIC, SVF, Coulomb friction + stiction, 1 kHz")
    r = experiment_004(0.5 if short else 1.0)
    print("| law | max free-space error (rad) | impact torque (N·m) | realised K (N·m/rad) |")
    print("|---|---|---|---|")
    for name, m in r.items():
        print(
            f"| {name} | {_fmt(m['free_error'])} | {_fmt(m['impact'])} | {_fmt(m['stiffness'])} |"
        )
    best_err = min(r, key=lambda k: r[k]["free_error"])
    best_imp = min(r, key=lambda k: r[k]["impact"])
    k = r["tde-ivf"]["stiffness"]
    print(
        f"paper: TDE+IVF smallest error and impact, K = 100.41 (target 100). ours: smallest "
        f"error {best_err}, smallest impact {best_imp}, K = {_fmt(k)} "
        f"({'within' if abs(k - 100) <= 1 else 'OUTSIDE'} 1 %)"
    )

    print("\n## 002 — steady-state force error and overshoot, target 24.75 N")
    r = experiment_002(1.0 if short else 1.5)
    print(
        "| scheme | steady error (N) | steady error, surface 0.25 mm higher (N) | overshoot (N) |"
    )
    print("|---|---|---|---|")
    for name, m in r.items():
        print(
            f"| {name} | {_fmt(m['steady_error'])} | {_fmt(m['steady_error_raised'])} | "
            f"{_fmt(m['overshoot'])} |"
        )
    print(
        "paper: the integral schemes (force with inner loop, parallel) regulate the force "
        "exactly; stiffness/impedance/admittance leave an error that depends on where the "
        "surface is; dynamic compensation (inner loop) limits the transient."
    )

    print("\n## 000 — impedance vs hybrid impedance vs switching on the burr models")
    r = experiment_000(30.0 if short else 60.0)
    print("| burr | law | RMS force error (N) | peak force (N) | form error (mm) |")
    print("|---|---|---|---|---|")
    for burr, row in r.items():
        for name, m in row.items():
            print(
                f"| {burr} | {name} | {_fmt(m['rms_force_error'])} | "
                f"{_fmt(m['peak_force'])} | {_fmt(m['form_error'])} |"
            )
    print(NOTES)
    return 0


if __name__ == "__main__":
    sys.exit(main())
