"""The simulated cell: thesis magnitudes, the ideal compensator, determinism, the fixed point."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from lfd_deburr.control.base import NullPolicy
from lfd_deburr.sim import (
    DeflectionLaw,
    IdealCompensator,
    Plant,
    SimConfig,
    cutting_stiffness,
    plane_form_error,
    ramped,
    run_pass,
    straight,
)
from lfd_deburr.sim.config import THESIS_SGP_FIT
from lfd_deburr.sim.plant import tool_tip


@pytest.fixture(scope="module")
def sgp_and_ideal():
    """Straight 450 µm, the full 40 mm pass, standard process and ideal compensation."""
    cfg = SimConfig()
    profile = straight(0.45)
    sgp = run_pass(profile, NullPolicy(cfg.dt), cfg, seed=11)
    ideal = run_pass(profile, IdealCompensator(cfg), cfg, seed=11)
    return sgp, ideal


def _mean_fn(result, skip_mm=1.0):
    """Mean measured Fn over the workpiece, after the first ``skip_mm`` of entry."""
    on = result.on_material() & (result.log.y >= skip_mm)
    return float(result.log.fn[on].mean())


def test_defaults_reproduce_thesis_standard_process(sgp_and_ideal):
    sgp, _ = sgp_and_ideal
    err = plane_form_error(sgp.scan)
    # thesis Table 7.2, SGP straight 450 µm: 0.0701 mm, 0.2005°; docs/design.md §5: Fn ≈ 21 N
    assert 0.05 <= err["linear_mean"] <= 0.09
    assert 0.15 <= err["angle_mean"] <= 0.25
    assert 15.0 <= _mean_fn(sgp) <= 30.0


def test_ideal_compensator_raises_force_and_removes_the_error(sgp_and_ideal):
    sgp, ideal = sgp_and_ideal
    gain = _mean_fn(ideal) / _mean_fn(sgp) - 1.0
    assert 0.10 <= gain <= 0.25  # thesis: 24.67 N with compensation
    err = plane_form_error(ideal.scan)
    assert abs(err["linear_mean"]) < 0.01
    assert abs(err["angle_mean"]) < 0.05
    # the residual is the roughness + scanner floor, not deflection
    assert err["linear_std"] < 0.012


def _flat_force(cfg, depth):
    """F with F = k_c (depth − δ(F)) on a flat cut, by bisection on the law alone."""
    law = DeflectionLaw.from_config(cfg)
    lo, hi = 0.0, cfg.k_c * depth
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid < cfg.k_c * (depth - law.deflection(mid)) else (lo, mid)
    return 0.5 * (lo + hi)


def test_standard_process_matches_the_fixed_point(sgp_and_ideal):
    sgp, _ = sgp_and_ideal
    cfg = sgp.config
    fn = _flat_force(cfg, 0.45)
    delta = float(DeflectionLaw.from_config(cfg).deflection(fn))
    on = sgp.on_material()
    np.testing.assert_allclose(sgp.log.fn_true[on], fn, rtol=1e-9)
    np.testing.assert_allclose(sgp.log.deflection[on], delta, rtol=1e-9)
    np.testing.assert_allclose(sgp.log.deviation[on], cfg.angular_compliance * fn)
    # the measurement is the truth plus the sensor noise
    noise = sgp.log.fn - sgp.log.fn_true
    assert abs(noise.std() - cfg.force_noise) < 0.01
    # the machined surface is the tool line: raised by δ and tilted by +θ (docs/design.md §3)
    z = sgp.machined_height(np.array([-4.0, 0.0, 4.0]), 20.0)
    theta = math.radians(cfg.angular_compliance * fn)
    np.testing.assert_allclose(z, delta + np.array([-4, 0, 4]) * math.tan(theta))


def test_backlash_makes_the_thesis_low_force_rows():
    # [1] Tables 7.2 and 7.4: SGP leaves 0.0701 mm on straight 450 µm but only 0.0139 mm on
    # straight 300 µm; the fitted law (backlash crossed at ≈ 16.7 N), the default, gives
    # both within 20 %
    cfg = SimConfig()
    assert {k: getattr(cfg, k) for k in THESIS_SGP_FIT} == dict(THESIS_SGP_FIT)
    law = DeflectionLaw.from_config(cfg)
    for depth, thesis in ((0.45, 0.0701), (0.30, 0.0139)):
        assert float(law.deflection(_flat_force(cfg, depth))) == pytest.approx(thesis, rel=0.2)
    # δ(0) = 0, monotone, and the slope is the derivative of the law
    f = np.linspace(0.0, 40.0, 4001)
    d = law.deflection(f)
    assert d[0] == 0.0 and (np.diff(d) > 0).all()
    np.testing.assert_allclose(np.gradient(d, f)[1:-1], law.deflection_slope(f)[1:-1], rtol=1e-3)
    # a linear cell: backlash 0 is Fn / K_z
    linear = DeflectionLaw(290.0, 0.01, 0.0, 0.0)
    assert linear.linear and linear.deflection(29.0) == pytest.approx(0.1)


def test_air_before_the_workpiece_has_no_force(sgp_and_ideal):
    sgp, _ = sgp_and_ideal
    air = sgp.log.y < 0
    assert air.any()
    assert (sgp.log.fn_true[air] == 0.0).all()


def test_deterministic_for_a_seed():
    cfg = SimConfig()
    profile = straight(0.45, length=4.0)
    a = run_pass(profile, IdealCompensator(cfg), cfg, seed=5, pre_scan=True)
    b = run_pass(profile, IdealCompensator(cfg), cfg, seed=5, pre_scan=True)
    c = run_pass(profile, IdealCompensator(cfg), cfg, seed=6)
    for name in ("fn", "ft", "dz", "dv", "fn_true", "line_offset"):
        np.testing.assert_array_equal(getattr(a.log, name), getattr(b.log, name))
    np.testing.assert_array_equal(a.scan.points, b.scan.points)
    np.testing.assert_array_equal(a.pre_scan.points, b.pre_scan.points)
    assert not np.array_equal(a.log.fn, c.log.fn)
    assert not np.array_equal(a.scan.points, c.scan.points)


def test_cut_never_adds_material():
    cfg = SimConfig()
    profile = ramped(0.45, length=6.0)
    r = run_pass(profile, IdealCompensator(cfg), cfg, seed=0, scan=False)
    X, Y = np.meshgrid(np.linspace(-4, 4, 9), np.linspace(0, 6, 61))
    assert (r.machined_height(X, Y) <= profile.surface(X, Y) + 1e-15).all()


def test_cutting_stiffness_from_the_removal_parameter():
    # eq. 2.21 with v_n = 0: k_c = v_t b / Λ_m
    assert cutting_stiffness(0.5, 8.0, 4.0 / 55.0) == pytest.approx(55.0)
    explicit = run_pass(straight(0.45, length=2.0), None, SimConfig(), seed=1, scan=False)
    derived = run_pass(
        straight(0.45, length=2.0),
        None,
        SimConfig(removal_parameter=4.0 / 55.0, k_c=1.0),
        seed=1,
        scan=False,
    )
    np.testing.assert_allclose(derived.log.fn_true, explicit.log.fn_true, rtol=1e-12)


def test_tool_wear_raises_the_force_along_the_pass():
    cfg = SimConfig(wear_rate=0.01, force_noise=0.0)
    r = run_pass(straight(0.45, length=10.0), None, cfg, seed=0, scan=False)
    on = r.on_material()
    fn = r.log.fn_true[on]
    assert fn[-1] > fn[0] * 1.05
    assert (np.diff(fn) >= -1e-12).all()


def test_sensor_lag_delays_the_measured_force():
    fast = run_pass(straight(0.45, length=2.0), None, SimConfig(force_noise=0.0), scan=False)
    slow = run_pass(
        straight(0.45, length=2.0), None, SimConfig(force_noise=0.0, sensor_lag=0.05), scan=False
    )
    k0 = int(np.argmax(fast.log.fn_true > 0))
    assert fast.log.fn[k0] == pytest.approx(fast.log.fn_true[k0])
    tau_cycles = int(0.05 / 0.004)
    # after one time constant a first-order lag has reached 1 − 1/e of the step
    ratio = slow.log.fn[k0 + tau_cycles - 1] / slow.log.fn_true[k0]
    assert ratio == pytest.approx(1.0 - math.exp(-1.0), abs=0.03)
    np.testing.assert_allclose(slow.log.fn_true, fast.log.fn_true)


def test_nonlinear_stiffness_deflects_more():
    lin = run_pass(straight(0.45, length=2.0), None, SimConfig(force_noise=0.0), scan=False)
    nonlin = run_pass(
        straight(0.45, length=2.0),
        None,
        SimConfig(force_noise=0.0, stiffness_quadratic=2e-5),
        scan=False,
    )
    on = lin.on_material()
    assert nonlin.log.deflection[on].mean() > lin.log.deflection[on].mean()
    law = DeflectionLaw.from_config(nonlin.config)
    # consistency: the logged deflection is the law at the logged force
    np.testing.assert_allclose(nonlin.log.deflection, law.deflection(nonlin.log.fn_true))


def _residual(plant, height, z_tip, v_cmd, x_tip, fn):
    """g(F) = F − k_c mean max(0, h − z_tool(x; F)), evaluated independently of the plant."""
    law = plant.law
    slope = math.tan(math.radians(v_cmd + law.deviation(fn)))
    z_tool = z_tip + law.deflection(fn) + (plant.x - x_tip) * slope
    return fn - plant.k_c * np.maximum(0.0, height - z_tool).mean()


@settings(max_examples=150, deadline=None)
@given(
    height=st.floats(-0.2, 1.5),
    z_tip=st.floats(-0.5, 0.5),
    v_cmd=st.floats(-20.0, 20.0),
    x_tip=st.floats(-2.0, 2.0),
    q=st.sampled_from([0.0, 1e-4]),
    backlash=st.sampled_from([0.0, 0.049, 0.2]),
)
# Newton cycled between two points an ulp inside its bracket on this steep backlash
@example(
    height=0.691977506036072, z_tip=0.19262386449521318, v_cmd=0.0, x_tip=0.0, q=0.0, backlash=0.2
)
def test_force_solves_the_fixed_point(height, z_tip, v_cmd, x_tip, q, backlash):
    plant = Plant(SimConfig(stiffness_quadratic=q, backlash=backlash), straight(0.45))
    fn = plant.solve_force(height, z_tip, v_cmd, x_tip, plant.k_c)
    assert fn >= 0.0 and math.isfinite(fn)
    assert abs(_residual(plant, height, z_tip, v_cmd, x_tip, fn)) < 1e-6
    # bounded: never more than the undeflected deepest engagement allows
    deepest = height - z_tip + 4.0 * abs(math.tan(math.radians(v_cmd + 0.01 * fn))) + abs(x_tip)
    assert fn <= plant.k_c * max(deepest, 0.0) + 1e-9


def test_rotation_about_the_robot_origin_moves_the_tip():
    # R(v) rotates from +x toward +z (docs/design.md §3); the tip moves by R(v) d − d
    d = np.array([3.0, 120.0])
    v = 2.0
    c, s = math.cos(math.radians(v)), math.sin(math.radians(v))
    moved = np.array([[c, -s], [s, c]]) @ d - d
    x_tip, z_tip = tool_tip(0.0, v, 0.0, *d)
    np.testing.assert_allclose([x_tip, z_tip], moved)
    # and with the compensating translation the tip stays put
    x_tip, z_tip = tool_tip(-moved[1], v, -moved[0], *d)
    np.testing.assert_allclose([x_tip, z_tip], [0.0, 0.0], atol=1e-12)


def test_default_cell_matches_every_sgp_row():
    # [1] Tables 7.2–7.5, SGP mean linear error; full 40 mm passes, one seed (~2 s)
    from lfd_deburr.sim.experiment import workpiece

    cfg = SimConfig()
    rows = {"straight-450": 0.0701, "ramped-450": 0.0256, "trapezoidal-450": 0.0319}
    rows["straight-300"] = 0.0139
    for name, thesis in rows.items():
        sgp = run_pass(workpiece(name), NullPolicy(cfg.dt), cfg, seed=100)
        assert plane_form_error(sgp.scan)["linear_mean"] == pytest.approx(thesis, rel=0.2), name
    # a linear cell does not (the reason for the fit): straight 300 µm is 3.4× the thesis
    linear = SimConfig(stiffness=290.0, backlash=0.0)
    lin = run_pass(workpiece("straight-300"), NullPolicy(cfg.dt), linear, seed=100)
    assert plane_form_error(lin.scan)["linear_mean"] > 3 * 0.0139
