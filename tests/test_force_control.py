"""The sources' force-control family: signs, stability on the dynamic cell, bounded output."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.control import make_policy, policy_names
from lfd_deburr.control.base import Flag, Measurement
from lfd_deburr.control.force_control import (
    FORCE_CONTROL,
    TORQUE_LAWS,
    MPOImpedanceControl,
    TDEIVFControl,
)
from lfd_deburr.control.limits import Limits
from lfd_deburr.errors import InputError
from lfd_deburr.sim.dynamic import PAPER_002, DynamicCell, force_metrics

DT = 0.004
WIDE = Limits(max_dz=10.0, max_rate=100.0)
#: laws that regulate the force to force_ref (the others only yield to it)
TRACKING = (
    "hybrid-impedance",
    "mpo-impedance",
    "force-inner-velocity",
    "force-inner-position",
    "parallel",
    "parallel-inner",
)
#: every law with a force reference whose state integrates the force error (the
#: anti-windup must release for each of them)
INTEGRATING = (
    "pid",
    "adrc",
    "switching",
    "admittance",
    "hybrid-impedance",
    "mpo-impedance",
    "force-inner-velocity",
    "force-inner-position",
    "parallel",
    "parallel-inner",
)


def _run(policy, forces, dt=DT):
    return [policy.step(Measurement((i + 1) * dt, f)) for i, f in enumerate(forces)]


def test_registered_by_name_in_the_factory():
    names = set(policy_names())
    assert set(FORCE_CONTROL) <= names
    assert not set(TORQUE_LAWS) & names  # torque laws do not drive a pose-offset robot
    for name in FORCE_CONTROL:
        p = make_policy(name, dt=DT)
        assert p.name == name and p.get_params()["dt"] == DT


@pytest.mark.parametrize(
    "name,field,value",
    [
        ("impedance", "stiffness", -1.0),
        ("impedance", "mass", 1e9),
        ("hybrid-impedance", "damping", 0.0),
        ("mpo-impedance", "horizon", 0),
        ("mpo-impedance", "k_min", 10.0),
        ("mpo-impedance", "candidates", 101),  # 20 × 101 predicted steps > the budget
        ("stiffness", "k_p", 0.0),
        ("force-inner-velocity", "kv", 1e9),
        ("force-inner-position", "kic", 1e6),
        ("parallel", "ki", 1e6),
        ("parallel-inner", "kf", -1.0),
        ("mpo-impedance", "max_step", 0.0),
        ("mpo-impedance", "hold_time", -1.0),
    ],
)
def test_out_of_range_parameter_is_refused_by_name(name, field, value):
    with pytest.raises(InputError) as exc:
        make_policy(name, dt=DT, **{field: value})
    assert exc.value.field in (field, "params")


@pytest.mark.parametrize("name", sorted(FORCE_CONTROL))
def test_force_above_reference_raises_the_tool(name):
    # docs/design.md §3: z is the outward normal; too much force must give dz > 0
    p = make_policy(name, dt=DT, limits=WIDE)
    out = _run(p, [p.force_ref + 15.0] * 100)
    assert out[-1].dz > 0.0


@pytest.mark.parametrize("name", TRACKING)
def test_force_below_reference_pushes_into_the_material(name):
    p = make_policy(name, dt=DT, limits=WIDE)
    out = _run(p, [p.force_ref - 10.0] * 100)
    assert out[-1].dz < 0.0


@pytest.mark.parametrize("name", sorted(FORCE_CONTROL))
def test_in_air_the_tool_is_not_driven_into_the_part(name):
    p = make_policy(name, dt=DT, limits=WIDE)
    out = _run(p, [0.0] * 200)
    assert all(c.dz >= -1e-12 for c in out)


@pytest.mark.parametrize("name", sorted(FORCE_CONTROL))
def test_stable_on_the_nominal_dynamic_cell(name):
    """A compliant surface (20 N/mm), approached at 10 mm/s: the force settles (no growing
    or sustained oscillation) and stays bounded."""
    cell = DynamicCell(PAPER_002)
    p = make_policy(name, dt=PAPER_002.dt, limits=WIDE)
    tr = cell.run(p, 1.5, z_nominal=lambda t: max(0.5 - 10.0 * t, -1.5), z0=0.5)
    assert np.all(np.isfinite(tr.fn)) and tr.fn.max() < 80.0
    tail = tr.fn[tr.t > 1.2]
    assert tail.min() > 2.0  # still in contact
    assert np.std(tail) < 1.0  # noise is 0.2 N; an oscillation would be far larger


@pytest.mark.parametrize("name", TRACKING)
def test_tracking_laws_reach_the_reference(name):
    cell = DynamicCell(PAPER_002)
    p = make_policy(name, dt=PAPER_002.dt, limits=WIDE, force_ref=24.75)
    tr = cell.run(p, 1.5, z_nominal=lambda t: max(0.5 - 10.0 * t, -1.5), z0=0.5)
    assert abs(force_metrics(tr.t, tr.fn, 24.75)["steady_error"]) < 0.1 * 24.75


def _mpo_on_a_wall(policy, duration=4.0, k_env=20.0):
    """[3]'s approach to a wall (the nominal path ramps from 1 mm above it to 2 mm into it
    at 5 mm/s) with the law's offset acting directly (Fn = K_ext × penetration, measured one
    cycle late): the stiffness K_d of every cycle and the forces."""
    dt, dz, ks, fs = policy.dt, 0.0, [], []
    for i in range(int(round(duration / dt))):
        t = i * dt
        fn = k_env * max(0.0, -(max(1.0 - 5.0 * t, -2.0) + dz))
        dz = policy.step(Measurement(t + dt, fn)).dz
        ks.append(policy.current_stiffness)
        fs.append(fn)
    return np.array(ks), np.array(fs)


def test_mpo_stiffness_starts_at_k_max_and_falls_gradually():
    """[3] Fig. 11a: K_d held at K_max for a set time after contact, then falling over the
    optimisation's cycles (not a jump to K_min), each cycle within the trust region."""
    p = MPOImpedanceControl(limits=WIDE)
    ks, fs = _mpo_on_a_wall(p)
    contact = np.flatnonzero(fs >= p.contact_force)[0]
    hold_cycles = int(p.hold_time / p.dt)
    assert np.all(ks[: contact + hold_cycles - 1] == p.k_max)  # before and just after contact
    assert np.all((ks >= p.k_min - 1e-12) & (ks <= p.k_max + 1e-12))
    step = np.abs(np.diff(np.log(ks)))
    assert step.max() <= math.log1p(p.max_step) + 1e-9  # gradual: never more than the region
    assert np.all(np.diff(ks) <= 1e-12)  # the optimiser only lowers it on this approach
    falling = np.flatnonzero(ks < p.k_max)[0]
    halved = np.flatnonzero(ks < 0.5 * p.k_max)[0]
    assert halved - falling >= math.log(2.0) / math.log1p(p.max_step) - 1  # no jump
    assert ks[-1] < 0.1 * p.k_max  # and it ends far below where it started
    tail = fs[-int(0.5 / p.dt) :]
    assert abs(tail.mean() - p.force_ref) < 0.05 * p.force_ref  # the force reaches f_d


def test_mpo_parameters_and_reset():
    p = MPOImpedanceControl(limits=WIDE)
    assert "stiffness" not in p.get_params() and p.get_params()["k_max"] == 5.0
    _mpo_on_a_wall(p, duration=2.0)
    assert p.current_stiffness < p.k_max
    p.reset()
    assert p.current_stiffness == p.k_max


def _hold_then_reverse(name, first, hold_cycles, max_dz):
    """Drive ``name`` with Fn = F_ref + first (N) for ``hold_cycles`` cycles (it ends held at
    the offset bound), then with Fn = F_ref − first: the corrections of the second phase and
    the bound."""
    limits = Limits(max_dz=max_dz, max_rate=100.0)
    p = make_policy(name, dt=DT, limits=limits)
    bound_dz = min(p.max_offset, max_dz)
    held = _run(p, [p.force_ref + first] * hold_cycles)
    assert abs(held[-1].dz) == pytest.approx(bound_dz) and held[-1].flags & Flag.CLAMPED
    t0 = hold_cycles * DT
    after = [p.step(Measurement(t0 + (i + 1) * DT, p.force_ref - first)) for i in range(60)]
    return after, bound_dz


def _first_off(after, bound_dz, sign):
    """Index of the first correction off the bound the law was held at (+bound for a force
    above the reference, ``sign`` > 0), None if it never leaves; a law whose proportional
    term jumps to the opposite bound has left."""
    side = 1.0 if sign > 0 else -1.0
    return next((i for i, c in enumerate(after) if side * c.dz < bound_dz - 1e-9), None)


#: cycles a law may take to leave the bound once the error has reversed (ADRC's observer
#: needs a few to see the new force; every other law leaves on the first)
RELEASE_CYCLES = 10


def _signs(name):
    # switching integrates only in force mode, entered above F_lim: it is held on the bound
    # by a force above the limit, never below it (below, its PD returns to the path)
    return (1.0,) if name == "switching" else (1.0, -1.0)


@pytest.mark.parametrize("name,sign", [(n, s) for n in INTEGRATING for s in _signs(n)])
def test_leaves_the_clamp_when_the_error_reverses(name, sign):
    """Held on the offset bound for 2 s, then the force error changes sign: off the bound
    within RELEASE_CYCLES and moving the other way (a frozen integral kept
    force-inner-position's predecessor at +1 mm for ever)."""
    after, bound_dz = _hold_then_reverse(name, sign * 15.0, 500, 0.5)
    off = _first_off(after, bound_dz, sign)
    assert off is not None and off < RELEASE_CYCLES, (name, [c.dz for c in after[:12]])
    assert sign * after[-1].dz < sign * after[off].dz  # and it keeps going


@pytest.mark.parametrize("name", INTEGRATING)
@settings(max_examples=25, deadline=None)
@given(
    first=st.floats(10.0, 15.0),
    negative=st.booleans(),
    hold=st.integers(250, 1500),
    max_dz=st.floats(0.05, 0.6),
)
def test_release_from_the_clamp_is_bounded_whatever_the_hold(name, first, negative, hold, max_dz):
    """Any error of 10–15 N (the force stays in contact both ways), any hold of 1–6 s, any
    bound of 0.05–0.6 mm: off the bound within RELEASE_CYCLES of the reversal."""
    sign = _signs(name)[-1] if negative else 1.0
    after, bound_dz = _hold_then_reverse(name, sign * first, hold, max_dz)
    off = _first_off(after, bound_dz, sign)
    assert off is not None and off < RELEASE_CYCLES


_wild = st.one_of(st.floats(-1e6, 1e6), st.sampled_from([math.nan, math.inf, -math.inf]))
forces = st.lists(_wild, min_size=1, max_size=60)
limits_st = st.builds(Limits, max_dz=st.floats(0.01, 10.0), max_rate=st.floats(0.01, 100.0))


@pytest.mark.parametrize("name", sorted(FORCE_CONTROL))
@settings(max_examples=40, deadline=None)
@given(stream=forces, limits=limits_st)
def test_bounded_output_for_any_input(name, stream, limits):
    p = make_policy(name, dt=DT, limits=limits)
    prev = 0.0
    for c in _run(p, stream):
        assert math.isfinite(c.dz) and abs(c.dz) <= limits.max_dz + 1e-9
        assert abs(c.dz - prev) <= limits.max_rate * DT + 1e-9
        assert c.dv == 0.0 and c.dx == 0.0
        prev = c.dz


@pytest.mark.parametrize("name", sorted(TORQUE_LAWS))
@settings(max_examples=40, deadline=None)
@given(samples=st.lists(st.tuples(*[_wild] * 4), min_size=1, max_size=40))
def test_torque_laws_bounded_for_any_input(name, samples):
    law = TORQUE_LAWS[name](max_torque=50.0, max_torque_rate=1e4)
    law.reset()
    prev = 0.0
    for q, qd, qdd, tau_s in samples:
        tau = law.torque(0.0, q, qd, qdd, tau_s, prev, 0.0, 0.0, 0.0, 0.001)
        assert math.isfinite(tau) and abs(tau) <= 50.0 + 1e-9
        assert abs(tau - prev) <= 1e4 * 0.001 + 1e-9
        prev = tau


@pytest.mark.parametrize("name", sorted(TORQUE_LAWS))
def test_torque_law_signs(name):
    # behind the desired angle in free space: torque forward; a wall pushing back
    # (tau_s < 0) with the joint at the desired angle: the law yields (torque backward)
    law = TORQUE_LAWS[name]()
    law.reset()
    taus = [law.torque(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.001) for _ in range(5)]
    assert taus[-1] > 0.0
    law.reset()
    taus = [law.torque(0.0, 0.1, 0.0, 0.0, -5.0, 0.0, 0.1, 0.0, 0.0, 0.001) for _ in range(5)]
    assert taus[-1] < 0.0


def test_torque_law_policy_interface_is_clamped_and_yields():
    p = TDEIVFControl(limits=Limits(max_dz=0.5, max_rate=1.0))
    out = _run(p, [40.0] * 300, dt=0.001)
    assert all(abs(c.dz) <= 0.5 and c.dz >= 0.0 for c in out)
    assert out[-1].dz > 0.0


def test_every_law_is_reachable_from_the_simulate_command():
    from lfd_app.simulate import make_sim_policy
    from lfd_deburr.sim import SimConfig

    for name in FORCE_CONTROL:
        assert make_sim_policy(name, DT, SimConfig(), {}).name == name
    with pytest.raises(InputError) as exc:
        make_sim_policy("force-inner", DT, SimConfig(), {})  # the former mixed law is gone
    assert exc.value.field == "policy" and "force-inner-position" in str(exc.value)


@pytest.mark.parametrize("name", ["force-inner-velocity", "force-inner-position", "parallel-inner"])
def test_resolved_acceleration_is_the_same_law_as_the_offset(name):
    """[4] §V's laws on a torque-driven axis (resolved_acceleration, measured state) and as
    offsets (step, the law's own state) are one equation: integrating the resolved
    acceleration the way the offset law does gives its offsets."""
    forces = [30.0 - 0.05 * i for i in range(200)]  # in contact, crossing F_ref
    offset = make_policy(name, dt=DT, limits=WIDE, max_offset=5.0)
    out = _run(offset, forces)
    assert not any(c.flags for c in out)  # never clamped: the plain law throughout
    sent = [c.dz for c in out]
    axis = make_policy(name, dt=DT, limits=WIDE, max_offset=5.0)
    axis.reset()
    z = vz = 0.0
    for f, dz in zip(forces, sent, strict=True):
        vz += axis.resolved_acceleration(z, vz, f, DT) * DT
        z += vz * DT
        assert z == pytest.approx(dz, abs=1e-9)


@pytest.mark.parametrize("law", ["tde-ivf", "nac", "ifbic", "svf", "torque-impedance"])
def test_joint_torque_laws_are_refused_as_policies_saying_why(law):
    """[5]'s laws are named, refused with the reason (docs/design.md §5), not 'unknown',
    and not offered among the policy names."""
    assert law not in policy_names()
    with pytest.raises(InputError) as err:
        make_policy(law, dt=0.004)
    assert err.value.field == "policy"
    assert "joint-torque law" in err.value.message and "'impedance'" in err.value.message


def test_every_torque_law_is_among_the_refused():
    from lfd_deburr.control.factory import TORQUE_ONLY
    from lfd_deburr.control.force_control import TorqueImpedance

    assert set(TORQUE_ONLY) == {TorqueImpedance.name, *TORQUE_LAWS}
