"""The sources' force-control family: signs, stability on the dynamic cell, bounded output."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.control import make_policy, policy_names
from lfd_deburr.control.base import Measurement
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
TRACKING = ("hybrid-impedance", "mpo-impedance", "force-inner", "parallel")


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
        ("mpo-impedance", "horizon", 200),
        ("stiffness", "k_p", 0.0),
        ("force-inner", "kv", 1e9),
        ("parallel", "ki", 1e6),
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


def test_mpo_lowers_the_stiffness_when_the_force_is_off():
    # the path asks for far more force than f_d: the prediction favours the softest K_d
    p = MPOImpedanceControl(limits=WIDE)
    _run(p, [35.0] * 10, dt=0.01)
    assert p.current_stiffness < 1.0 and p.k_min <= p.current_stiffness <= p.k_max
    assert p.get_params()["stiffness"] == 1.0  # the manifest names K_d0, not the adapted K_d
    p.reset()
    assert p.current_stiffness == 1.0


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
