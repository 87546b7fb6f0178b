"""The dynamic cell and [5]'s friction joint; each paper's claim in direction."""

from __future__ import annotations

import importlib.util
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from lfd_deburr.control.force_control import IFBICControl, TDEIVFControl
from lfd_deburr.errors import InputError
from lfd_deburr.sim import SimConfig, run_pass, straight
from lfd_deburr.sim.dynamic import (
    PAPER_001,
    DynamicCell,
    DynamicCellConfig,
    FrictionJoint,
    FrictionJointConfig,
    TorqueAxis,
    TorqueAxisConfig,
    force_metrics,
    quintic_segments,
)

_BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_force_control.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_force_control", _BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def test_config_refuses_bad_values():
    with pytest.raises(InputError) as exc:
        DynamicCellConfig(mode="soup")
    assert exc.value.field == "mode"
    with pytest.raises(InputError):
        DynamicCellConfig(mass=0.0)
    with pytest.raises(InputError):
        FrictionJointConfig(coulomb=5.0, stiction=1.0)
    with pytest.raises(InputError):
        DynamicCell().run(None, 1.0)  # grind mode needs a profile


def test_wall_contact_settles_at_the_series_stiffness():
    # nominal path 1 mm into a 20 N/mm wall through a 290 N/mm servo: 20·290/310 N
    cfg = DynamicCellConfig(mode="wall", noise_std=0.0)
    tr = DynamicCell(cfg).run(None, 0.5, z_nominal=-1.0, z0=0.0)
    assert tr.fn[-1] == pytest.approx(20.0 * 290.0 / 310.0, rel=0.01)
    assert np.isnan(tr.form_error())


def test_grinding_matches_the_static_plant_at_rest():
    """Standard process on straight 450 µm: the quasi-static force of the static plant
    (≈ 20.8 N) and its material left (Fn / K_z)."""
    prof = straight(0.45, length=6.0)
    tr = DynamicCell(DynamicCellConfig(noise_std=0.0)).run(
        None, 8.0, profile=prof, z_nominal=0.0, z0=0.0, y0=-0.1
    )
    static = run_pass(straight(0.45, length=6.0), None, SimConfig(), seed=0)
    steady = tr.fn[(tr.y > 2.0) & (tr.y < 5.0)]
    assert np.mean(steady) == pytest.approx(np.mean(static.log.fn[static.log.fn > 5]), rel=0.05)
    left = tr.left[(tr.y > 2.0) & (tr.y < 5.0)]
    assert np.mean(left) == pytest.approx(np.mean(steady) / 290.0, rel=0.1)  # δ = Fn / K_z
    # the same scanner as the static plant reads the machined surface
    scan = tr.scan(rng=np.random.default_rng(0), roughness=0.0, noise=0.0)
    lines = scan.lines()
    mid = (scan.line_y > 2.0) & (scan.line_y < 3.5)
    assert np.mean(lines[mid, :, 2]) == pytest.approx(np.mean(left), rel=0.05)


def test_plunging_costs_force_eq_2_21():
    # the v_n term: plunging into the material needs far more force than the cutting term
    # k_c · depth alone (the wheel starts on the surface, the servo pulls it 0.45 mm down)
    cfg = DynamicCellConfig(noise_std=0.0)
    tr = DynamicCell(cfg).run(
        None, 0.2, profile=straight(0.45, length=6.0), z_nominal=0.0, z0=0.45, y0=1.0
    )
    cutting = cfg.k_c * (0.45 - tr.z[5:])
    assert np.all(tr.fn[5:] > 2.0 * cutting)
    # without the term the wheel sinks in at the servo's own speed
    cfg0 = DynamicCellConfig(noise_std=0.0, plunge_coefficient=0.0)
    tr0 = DynamicCell(cfg0).run(
        None, 0.2, profile=straight(0.45, length=6.0), z_nominal=0.0, z0=0.45, y0=1.0
    )
    assert tr0.z[-1] < 0.5 * tr.z[-1]


def test_dry_friction_of_the_axis_is_a_deadband_of_the_servo():
    # 1 N of Coulomb friction against a 290 N/mm servo: commands within ±3.4 µm of where
    # the axis stands do not move it; a larger one moves it to within that band
    cfg = DynamicCellConfig(mode="wall", noise_std=0.0, coulomb=1.0)
    small = DynamicCell(cfg).run(None, 0.3, z_nominal=1.002, z0=1.0)
    assert np.all(small.z == 1.0)
    large = DynamicCell(cfg).run(None, 0.3, z_nominal=1.05, z0=1.0)
    assert 1.05 - 1.0 / 290.0 - 1e-9 <= large.z[-1] <= 1.05 + 1e-9
    free = DynamicCell(replace(cfg, coulomb=0.0)).run(None, 0.3, z_nominal=1.002, z0=1.0)
    assert free.z[-1] == pytest.approx(1.002, abs=1e-5)


def test_torque_axis_inverse_dynamics_resolves_the_acceleration():
    """[4] eq. 17: with the model exact (no dry friction, no noise; no viscous friction,
    whose compensation is held over the period), z̈ = a."""

    class Constant:
        def reset(self):
            pass

        def resolved_acceleration(self, z, vz, fn, elapsed):
            return 100.0  # mm/s², outward

    cfg = TorqueAxisConfig(coulomb=0.0, noise_std=0.0, viscous=0.0)
    tr = TorqueAxis(cfg).run(Constant(), 0.2, z0=1.0)  # in air
    h = cfg.dt / cfg.substeps  # semi-implicit Euler: off by a·t·h/2 at most
    assert tr.z[-1] == pytest.approx(1.0 + 0.5 * 100.0 * tr.t[-1] ** 2, abs=100.0 * tr.t[-1] * h)
    with pytest.raises(InputError):
        TorqueAxisConfig(mass=0.0)


def test_unmodelled_dry_friction_stalls_the_p_only_law_not_the_integral_one():
    """[4] eq. 32 where the survey has it: §V-C's force error stays where m K_F |e| <= F_c
    holds the axis; §V-D's integral breaks away and reaches f_d (eq. 35)."""
    from lfd_deburr.control import make_policy

    err = {}
    for coulomb in (0.0, 2.0):
        cfg = TorqueAxisConfig(coulomb=coulomb, noise_std=0.0)
        for name in ("force-inner-velocity", "force-inner-position"):
            law = make_policy(name, dt=cfg.dt, force_ref=24.75)
            tr = TorqueAxis(cfg).run(law, 1.5, z0=-3.0 / cfg.env_stiffness)
            err[name, coulomb] = force_metrics(tr.t, tr.fn, 24.75)["steady_error"]
    kf, m = 27.0, TorqueAxisConfig().mass / 1000.0
    assert abs(err["force-inner-velocity", 0.0]) < 0.1
    stall = err["force-inner-velocity", 2.0]
    assert -2.0 / (m * kf) - 0.1 <= stall < -0.5 * 2.0 / (m * kf)  # held near the band's edge
    assert abs(err["force-inner-position", 2.0]) < 0.02 * 24.75


def test_static_compensation_rests_where_eq_7_puts_a_pd_and_eq_11_a_force_pi():
    """[4] §IV on the force-driven axis (``run_static``): with no offset the PD around the
    nominal path plus a pushed force f_ff rests at eq. 7's spring force
    k K_s / (k + K_s) · (f_ff / K_s) (the desired position f_ff / K_s into the surface);
    §IV-B's PI on the offset reaches f_d despite the unmodelled dry friction (eq. 11)."""
    from lfd_deburr.control import Limits, NullPolicy, make_policy

    cfg = TorqueAxisConfig(coulomb=0.0, noise_std=0.0)
    k, k_s, f_ff = cfg.env_stiffness, 12.5, 20.0
    tr = TorqueAxis(cfg).run_static(NullPolicy(cfg.dt), 1.5, k_s, 0.45, feedforward=f_ff)
    assert tr.fn[-1] == pytest.approx(k * k_s / (k + k_s) * f_ff / k_s, rel=1e-3)
    assert tr.u[-1] == pytest.approx(-tr.fn[-1], rel=1e-3)  # at rest the drive holds the wall
    for coulomb in (0.0, 2.0):
        cfg = TorqueAxisConfig(coulomb=coulomb, noise_std=0.0)
        # the PI's gains × 46 / 7.7 N/mm, what the offset sees through the PD (the bench's
        # rule); the offset needs 1.2 mm, past the default 1 mm bound
        law = make_policy(
            "parallel",
            dt=cfg.dt,
            force_ref=24.75,
            kf=0.024,
            ki=2.4,
            max_offset=5.0,
            limits=Limits(max_dz=5.0, max_rate=100.0),
        )
        tr = TorqueAxis(cfg).run_static(law, 1.5, k_s, 0.45, 24.75, z0=-3.0 / k)
        assert abs(force_metrics(tr.t, tr.fn, 24.75)["steady_error"]) < 0.02 * 24.75
    with pytest.raises(InputError):
        TorqueAxis(cfg).run_static(law, 1.0, 0.0, 0.45)


def test_quintic_segments_rest_at_the_points():
    f = quintic_segments([(0, 0.0), (1, 1.0), (2, 0.0)])
    assert f(0.0) == (0.0, 0.0, 0.0) and f(1.0)[0] == pytest.approx(1.0)
    assert f(1.0)[1] == pytest.approx(0.0, abs=1e-12)
    assert f(0.5)[1] > 0 and f(3.0) == (0.0, 0.0, 0.0)
    with pytest.raises(InputError):
        quintic_segments([(0, 0.0), (0, 1.0)])


def test_stiction_holds_a_small_torque():
    class Const:
        def reset(self):
            pass

        def torque(self, *a):
            return 10.0  # below the 14 N·m breakaway

    tr = FrictionJoint().run(Const(), lambda t: (0.0, 0.0, 0.0), 0.2)
    assert np.all(tr.q == 0.0)


def test_stribeck_friction_falls_from_breakaway_to_coulomb():
    cfg = FrictionJointConfig(stribeck_velocity=0.02)
    assert cfg.sliding_friction(0.0) == pytest.approx(cfg.stiction)
    assert cfg.sliding_friction(0.02) < cfg.sliding_friction(0.01) < cfg.stiction
    assert cfg.sliding_friction(0.2) == pytest.approx(cfg.coulomb, rel=1e-6)
    assert FrictionJointConfig().sliding_friction(0.001) == FrictionJointConfig().coulomb

    class Push:  # 15 N·m: past the 14 N·m breakaway, then it slides
        def reset(self):
            pass

        def torque(self, *a):
            return 15.0

    # the excess friction at low speed slows the start: less travel in the same time
    far = FrictionJoint(FrictionJointConfig(wall_angle=10.0)).run(Push(), lambda t: (0, 0, 0), 0.5)
    near = FrictionJoint(FrictionJointConfig(wall_angle=10.0, stribeck_velocity=0.05)).run(
        Push(), lambda t: (0, 0, 0), 0.5
    )
    assert 0.0 < near.q[-1] < far.q[-1]


def test_tde_ivf_realises_the_target_stiffness_and_stays_stable():
    traj = quintic_segments([(0, 0.0), (1.0, 0.20), (3.0, 0.20)])
    tr = FrictionJoint().run(TDEIVFControl(), traj, 3.0)
    hold = tr.t > 2.0
    k = np.mean(-tr.tau_s[hold]) / np.mean(tr.q_desired[hold] - tr.q[hold])
    assert k == pytest.approx(100.0, rel=0.01)  # 004: 100.41 vs 100
    # the contact holds (stiction makes it stick-slip around K_d·0.05 ≈ 5 N·m, no knocking)
    assert np.all(tr.contact[hold]) and np.all(-tr.tau_s[hold] < 10.0)


# ------------------------------------------------------------------ each paper's claim


def test_claim_001_mpo_overshoots_less_after_the_step_and_settles(bench):
    r = bench.experiment_001(3.0)
    imp, mpo = r["impedance"], r["mpo"]
    assert mpo["step_overshoot"] < imp["step_overshoot"]  # paper: 4.34 N lower
    assert math.isfinite(mpo["settling"])  # K_d falls below K_d0: MPO settles
    # MPO ends softer than fixed impedance, so its steady error is smaller
    assert abs(mpo["steady_error"]) < abs(imp["steady_error"])


def test_claim_004_tde_ivf_smallest_free_space_error(bench):
    r = bench.experiment_004(0.5)
    best = min(r, key=lambda k: r[k]["free_error"])
    assert best == "tde-ivf"
    assert r["tde-ivf"]["impact"] < r["nac"]["impact"]  # NAC, without TDE, is the worst
    assert r["tde-ivf"]["stiffness"] == pytest.approx(100.0, rel=0.01)


def test_claim_004_ivf_helps_against_coulomb_friction():
    # without the ideal-velocity term (IFBIC) the friction leaves a larger error
    traj = quintic_segments([(0, 0.0), (0.5, -0.4), (1.0, 0.0), (1.5, -0.4), (2.0, 0.0)])
    joint = FrictionJoint()
    err = {}
    for law in (TDEIVFControl(), IFBICControl()):
        tr = joint.run(law, traj, 2.0)
        err[law.name] = np.max(np.abs(tr.q_desired - tr.q))
    assert err["tde-ivf"] < err["ifbic"]


def test_claim_002_integral_schemes_regulate_the_force(bench):
    r = bench.experiment_002(1.0)
    static = ("stiffness", "impedance", "admittance")
    for integral in ("force-inner-position", "parallel", "parallel-inner"):
        for s in static:
            for key in ("steady_error", "steady_error_raised"):
                assert abs(r[integral][key]) < abs(r[s][key]), (integral, s, key)
        # wherever the surface is (eqs. 14, 35, 41)
        assert abs(r[integral]["steady_error"] - r[integral]["steady_error_raised"]) < 0.5
    # the static schemes' error moves with the surface; the integral ones' does not
    for s in ("stiffness", "impedance"):
        assert abs(r[s]["steady_error"] - r[s]["steady_error_raised"]) > 1.0


def test_claim_000_switching_leaves_the_smallest_form_error_on_burrs(bench):
    r = bench.experiment_000(30.0)
    for burr in ("sinusoidal", "scallop"):  # not on large upsets (benchmarks/README.md)
        row = r[burr]
        assert row["switching"]["form_error"] < row["impedance"]["form_error"]
        assert row["switching"]["form_error"] < row["hybrid-impedance"]["form_error"]
    for row in r.values():
        assert row["hybrid-impedance"]["rms_force_error"] < row["impedance"]["rms_force_error"]


def test_survey_steady_state_holds_on_cells_it_was_not_tuned_on(bench):
    """[4]'s steady-state claims on two of the family's cells (other wall, mass, servo,
    noise, setpoint, friction; the one tuning rule): integral schemes at f_d wherever the
    surface is, stiffness / impedance control's force moving with it."""
    claims = {c.key: c for c in bench.CLAIMS}
    for cell in bench.family(8)[:2]:
        r = bench.experiment_002(1.0, cell=cell)
        for key in ("002-integral", "002-static"):
            assert claims[key].holds(r), (cell.name, key, claims[key].figures(r))


def test_static_and_dynamic_compensation_on_the_force_driven_axis(bench):
    """[4] §IV against §V where the survey compares them, on two of the family's cells:
    static §IV-B reaches f_d despite the unmodelled dry friction (eq. 11), and §V-C stalls
    short of it (eq. 32); what the benchmark reports of the transient (static settles
    sooner after a step in f_d, its f_d fed forward) is what it measures."""
    claims = {c.key: c for c in bench.CLAIMS}
    for cell in bench.family(8)[:2]:
        r = bench.experiment_002_torque(1.0, cell=cell)
        for key in ("002-IVB-torque", "002-VC-torque", "002-VD-torque"):
            assert claims[key].holds(r), (cell.name, key, claims[key].figures(r))
        assert r["parallel"]["settling"] < r["force-inner-position"]["settling"], r
        assert not claims["002-VD-torque-faster"].holds(r)


def test_family_is_fixed_and_within_its_ranges(bench):
    cells = bench.family(8)
    assert cells == bench.family(8)  # the seed fixes it
    assert len({c.name for c in cells}) == 8
    for c in cells:
        for key, (lo, hi) in bench.RANGES.items():
            assert lo <= getattr(c, key) <= hi
        cfg = c.dynamic(PAPER_001)
        assert cfg.servo_stiffness == pytest.approx(c.servo_bandwidth**2 * c.mass / 1000.0)


def test_one_tuning_rule_scales_every_force_gain(bench):
    # half the plant gain: every force-loop gain doubles, an impedance's M and B halve
    p = bench.tuned("force-inner-position", 40.0, 20.0, 0.004)
    assert p.kic == pytest.approx(2.0) and p.kc == pytest.approx(0.02) and p.kp == 2500.0
    q = bench.tuned("hybrid-impedance", 40.0, 20.0, 0.004, mass=0.02, damping=4.0)
    assert q.mass == pytest.approx(0.01) and q.damping == pytest.approx(2.0)
    a = bench.tuned("adrc", 46.2, 23.1, 0.004)
    assert a.b0 == pytest.approx(a.get_params()["b0"]) and a.b0 == pytest.approx(-23.1, rel=0.01)
    assert set(bench.FORCE_GAINS) >= set(bench.LAWS_002)


def test_force_metrics():
    t = np.linspace(0, 1, 101)
    f = np.where(t < 0.5, 30.0, 20.0)
    m = force_metrics(t, f, 20.0, t_start=0.0)
    assert m["settling"] == pytest.approx(0.5)
    assert m["overshoot"] == pytest.approx(10.0)
    assert m["steady_error"] == pytest.approx(0.0)
    assert force_metrics(t, np.full(101, 30.0), 20.0)["settling"] == math.inf


def test_paper_001_cell_is_the_papers_sampling():
    assert PAPER_001.dt == 0.01 and PAPER_001.env_stiffness == 20.0
