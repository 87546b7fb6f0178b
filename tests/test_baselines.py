"""Force-control baselines: closed loop in the simulator, bounds, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.control.base import Flag, Measurement
from lfd_deburr.control.baselines import (
    BASELINES,
    DEFAULT_FORCE_REF,
    AdmittanceControl,
    ADRCForceControl,
    PIDForceControl,
    SwitchingControl,
)
from lfd_deburr.errors import InputError
from lfd_deburr.sim import SimConfig, ramped, run_pass, sinusoidal, straight, trapezoidal

CFG = SimConfig()
# 12 mm is enough for every claim here (entry, a full ramp, a sinusoid period)
PROFILES = {
    "straight": straight(0.45, length=12.0),
    "ramped": ramped(0.45, length=12.0),
    "trapezoidal": trapezoidal(0.45, length=12.0),
    "sinusoidal": sinusoidal(0.40, length=12.0, period=6.0),
}


def test_registry_names():
    assert set(BASELINES) == {"pid", "adrc", "switching", "admittance"}
    for name, cls in BASELINES.items():
        assert cls.name == name
        assert cls().get_params()["dt"] == 0.004


@pytest.mark.parametrize("profile", sorted(PROFILES))
@pytest.mark.parametrize("name", sorted(BASELINES))
def test_every_baseline_runs_every_profile_without_diverging(name, profile):
    policy = BASELINES[name](dt=CFG.dt)
    r = run_pass(PROFILES[profile], policy, CFG, seed=1, scan=False)
    log = r.log
    assert np.isfinite(log.dz).all()
    assert (log.dv == 0).all() and (log.dx == 0).all()
    assert np.abs(log.dz).max() <= policy.max_offset
    # bounded force: never beyond what the deepest clamp could cause
    assert log.fn_true.max() < 55.0 * (0.45 + policy.max_offset)
    # settles: the last quarter of the pass has no growing oscillation
    tail = log.dz[-len(log) // 4 :]
    assert np.abs(np.diff(tail)).max() < 0.01


@pytest.mark.parametrize("cls", [PIDForceControl, ADRCForceControl])
def test_pid_and_adrc_hold_the_reference_on_the_straight_profile(cls):
    r = run_pass(PROFILES["straight"], cls(dt=CFG.dt), CFG, seed=2, scan=False)
    after_entry = r.on_material() & (r.log.y >= 0.5)  # 1 s after contact
    fn = r.log.fn_true[after_entry]
    assert np.abs(fn / DEFAULT_FORCE_REF - 1.0).max() < 0.10
    assert abs(fn.mean() / DEFAULT_FORCE_REF - 1.0) < 0.01


def test_switching_limits_the_force_and_returns_to_position_control():
    policy = SwitchingControl(dt=CFG.dt, force_limit=15.0)
    r = run_pass(PROFILES["trapezoidal"], policy, CFG, seed=3, scan=False)
    fn = r.log.fn_true
    plateau = (r.log.y > 5.0) & (r.log.y < 7.0)
    assert abs(fn[plateau].mean() - 15.0) < 0.5  # held at the limit (SGP would be 21 N)
    assert (r.log.dz[plateau] > 0).all()  # by backing off
    # on the falling flank the force drops below the limit: back on the nominal path
    end = r.log.y > 11.0
    assert np.abs(r.log.dz[end]).max() < 1e-3
    assert not policy.in_force_mode


def test_admittance_settles_on_its_target_stiffness():
    policy = AdmittanceControl(dt=CFG.dt, stiffness=10.0, eta=0.0)
    r = run_pass(PROFILES["straight"], policy, SimConfig(force_noise=0.0), seed=0, scan=False)
    k = -1
    fn, dz = r.log.fn_true[k], r.log.dz[k]
    assert dz == pytest.approx((fn - DEFAULT_FORCE_REF) / 10.0, abs=1e-5)  # eq. 15 at rest
    # η < 0 softens the target: the force comes closer to f_d
    soft = run_pass(
        PROFILES["straight"],
        AdmittanceControl(dt=CFG.dt, eta=-3.0),
        SimConfig(force_noise=0.0),
        seed=0,
        scan=False,
    )
    assert abs(soft.log.fn_true[k] - DEFAULT_FORCE_REF) < abs(fn - DEFAULT_FORCE_REF)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_in_air_the_tool_holds_the_nominal_path(name):
    policy = BASELINES[name](dt=0.004)
    for k in range(500):
        c = policy.step(Measurement(t=0.004 * k, fn=0.3, ft=0.1))
    assert c.dz == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(sorted(BASELINES)),
    forces=st.lists(st.floats(0.0, 200.0), min_size=1, max_size=300),
)
def test_bounded_output_for_bounded_input_and_reset_repeats(name, forces):
    policy = BASELINES[name](dt=0.004)
    first = [policy.step(Measurement(0.004 * k, f, 0.35 * f)) for k, f in enumerate(forces)]
    for c in first:
        assert math.isfinite(c.dz) and abs(c.dz) <= policy.max_offset
        assert c.dv == 0.0 and c.dx == 0.0
        assert c.flags in (Flag.NONE, Flag.CLAMPED)
    policy.reset()
    again = [policy.step(Measurement(0.004 * k, f, 0.35 * f)) for k, f in enumerate(forces)]
    assert again == first


def test_clamping_is_flagged():
    policy = PIDForceControl(dt=0.004, max_offset=0.05)
    flags = [policy.step(Measurement(0.004 * k, 3.0, 1.0)).flags for k in range(200)]
    assert flags[-1] == Flag.CLAMPED


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (PIDForceControl, {"ki": -1.0}, "ki"),
        (PIDForceControl, {"force_ref": 0.0}, "force_ref"),
        (PIDForceControl, {"contact_force": 30.0}, "contact_force"),
        (ADRCForceControl, {"b0": 0.0}, "b0"),
        (ADRCForceControl, {"omega_o": -5.0}, "omega_o"),
        (SwitchingControl, {"kfi": float("inf")}, "kfi"),
        (AdmittanceControl, {"eta": 1.0}, "eta"),
        (AdmittanceControl, {"mass": 0.0}, "mass"),
        (AdmittanceControl, {"dt": 0.0}, "dt"),
    ],
)
def test_bad_gains_name_the_field(cls, kwargs, field):
    with pytest.raises(InputError) as info:
        cls(**kwargs)
    assert info.value.field == field


def _gain_cases():
    from lfd_deburr.control.gains import GAINS, gain_specs

    return [(law, g) for law, table in GAINS.items() for g in gain_specs(table).values()]


@pytest.mark.parametrize(("law", "spec"), _gain_cases(), ids=lambda v: getattr(v, "name", v))
def test_every_law_reads_its_gains_from_the_table(law, spec):
    """The table is the one declaration: the law's default is the table's and a value
    past the table's range is refused naming the gain."""
    from lfd_deburr.control import make_policy

    assert make_policy(law).get_params()[spec.name] == spec.default
    hi = spec.range[1]
    past = hi * 2 + 1 if hi > 0 else hi + 1
    with pytest.raises(InputError) as info:
        make_policy(law, **{spec.name: past})
    # MPO's K_d starts at k_max, so admittance's range of K_d may name it first
    assert info.value.field in (spec.name, "stiffness")
