"""DMP-L / DMP-AL compensators, tool-offset kinematics, flags, limits, artifact round trip."""

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lfd_deburr.control import (
    CompensationModel,
    DeflectionCompensator,
    Flag,
    Limits,
    Measurement,
    NullPolicy,
    build_artifact,
    first_order_step,
    flag_names,
    load_policy,
    make_policy,
    policy_names,
    read_artifact,
    tip_compensation,
)
from lfd_deburr.errors import InputError
from lfd_deburr.force_models import BayesForceModel, ForceTable, RBFForceModel

K_Z, C_THETA = 290.0, 0.01  # N/mm and deg/N: a linear cell (the former simulator default)
DT = 0.004


@pytest.fixture(scope="module")
def models():
    rng = np.random.default_rng(0)
    fn = rng.uniform(3.0, 30.0, 300)
    deflection = RBFForceModel().fit(fn[:, None], fn / K_Z + rng.normal(0, 0.002, 300))
    deviation = RBFForceModel().fit(fn[:, None], C_THETA * fn + rng.normal(0, 0.005, 300))
    return deflection, deviation


@pytest.fixture(scope="module")
def artifact(models):
    return build_artifact(models[0], tau_z=0.05, deviation=models[1], tau_v=0.08)


def run(policy, forces, dt=DT, t0=0.0):
    return [
        policy.step(Measurement(t0 + dt * (k + 1), fn, 0.35 * fn)) for k, fn in enumerate(forces)
    ]


def test_first_order_step_reaches_g_plus_f_over_alpha():
    for alpha, goal, f in [(1.0, 0.0, 0.07), (2.5, 0.3, -1.2), (0.4, -1.0, 0.5)]:
        s = 0.0
        for _ in range(5000):
            s = first_order_step(s, f, 0.004, tau=0.05, alpha=alpha, goal=goal)
        assert s == pytest.approx(goal + f / alpha, abs=1e-12)


@given(elapsed=st.floats(1e-6, 1e3), s0=st.floats(-10, 10), f=st.floats(-10, 10))
def test_exact_step_never_overshoots(elapsed, s0, f):
    # Exact integration: the state moves monotonically toward the target for any step.
    s1 = first_order_step(s0, f, elapsed, tau=0.01, alpha=1.0)
    lo, hi = sorted((s0, f))
    assert lo - 1e-12 <= s1 <= hi + 1e-12


def test_compensator_reaches_the_predicted_deflection(models):
    deflection, deviation = models
    policy = DeflectionCompensator(
        ForceTable(deflection),
        DT,
        tau_z=0.05,
        deviation=ForceTable(deviation),
        tau_v=0.08,
        alpha_v=2.0,
    )
    c = run(policy, [20.0] * 2000)[-1]
    delta = deflection.predict([[20.0]])[0]
    theta = deviation.predict([[20.0]])[0]
    z0, v = policy.state
    assert z0 == pytest.approx(delta, abs=1e-12)  # α_z = 1, g = 0: z0 = f
    assert v == pytest.approx(theta / 2.0, abs=1e-12)  # α_v = 2: v = f / α
    assert c.dz == pytest.approx(-delta, abs=1e-12) and c.dv == pytest.approx(-theta / 2.0)
    assert delta == pytest.approx(20.0 / K_Z, rel=0.05)
    assert c.flags == Flag.NONE


def test_compensator_matches_first_order_step(models):
    table = ForceTable(models[0])
    policy = DeflectionCompensator(table, DT, tau_z=0.03, angular=False, limits=Limits.unbounded())
    rng = np.random.default_rng(3)
    t, state = 0.0, 0.0
    for k in range(500):
        # Missed cycles are integrated over the gap (the first cycle over one period).
        elapsed = DT * (rng.choice([1, 1, 1, 2, 5]) if k else 1)
        t += elapsed
        fn = float(rng.uniform(0, 35))
        c = policy.step(Measurement(t, fn, 0.0))
        state = first_order_step(state, table(fn), elapsed, tau=0.03)
        assert c.dz == pytest.approx(-state, abs=1e-15)


def test_time_constant_shapes_the_response(models):
    table = ForceTable(models[0])
    fast = DeflectionCompensator(table, DT, tau_z=0.02, angular=False)
    slow = DeflectionCompensator(table, DT, tau_z=0.2, angular=False)

    def after(p):
        return run(p, [20.0] * 25)[-1].dz  # 0.1 s

    target = -table(20.0)
    assert abs(after(fast) - target) < 0.01 * abs(target)  # 5 τ: settled
    assert after(slow) == pytest.approx(target * (1 - math.exp(-0.1 / 0.2)), rel=1e-9)


def rotation_about_y(angle_rad):
    """Right-hand rotation about +y, acting on (x, y, z)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@given(
    dv=st.floats(-10, 10),
    d_x=st.floats(-300, 300),
    d_z=st.floats(-300, 300),
    origin=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
)
def test_pure_rotation_keeps_tool_tip(dv, d_x, d_z, origin):
    # docs/design.md §3: a tilt v (positive from +x toward +z) is a right-hand rotation about +y
    # by −v. The tip sits at origin + R p; after tilting by dv and translating by
    # tip_compensation(dv) it must be where it was.
    R = rotation_about_y(-math.radians(dv))
    p = np.array([d_x, 0.0, d_z])
    o = np.array([origin[0], 0.0, origin[1]])
    shift_x, shift_z = tip_compensation(dv, d_x, d_z)
    tip_after = o + np.array([shift_x, 0.0, shift_z]) + R @ p
    np.testing.assert_allclose(tip_after, o + p, atol=1e-9 * (1 + abs(d_x) + abs(d_z)))


def test_positive_tilt_raises_the_plus_x_side():
    # The sign of §3: tilting by +v turns +x toward +z, so a tool edge at +x rises.
    R = rotation_about_y(-math.radians(5.0))
    edge = R @ np.array([1.0, 0.0, 0.0])
    assert edge[2] > 0 and math.degrees(math.atan2(edge[2], edge[0])) == pytest.approx(5.0)


def test_dmp_al_applies_the_tool_offset_kinematics(models):
    deflection, deviation = models
    offset = (12.0, 150.0)
    policy = DeflectionCompensator(
        ForceTable(deflection), DT, tau_z=0.05, deviation=ForceTable(deviation), tool_offset=offset
    )
    plain = DeflectionCompensator(
        ForceTable(deflection), DT, tau_z=0.05, deviation=ForceTable(deviation)
    )
    c, c0 = run(policy, [22.0] * 500)[-1], run(plain, [22.0] * 500)[-1]
    shift_x, shift_z = tip_compensation(c.dv, *offset)
    assert c.dv == c0.dv and c0.dx == 0.0
    assert c.dx == pytest.approx(shift_x) and c.dz == pytest.approx(c0.dz + shift_z)
    assert abs(c.dx) > 0.1  # 150 mm lever × 0.2° ≈ 0.5 mm: the coupling matters


@given(
    forces=st.lists(st.floats(-1e9, 1e9, allow_nan=False), min_size=1, max_size=60),
    max_dz=st.floats(0.01, 2.0),
    max_dv=st.floats(0.01, 5.0),
    max_rate=st.floats(0.1, 100.0),
)
def test_bounded_force_gives_bounded_correction(models, forces, max_dz, max_dv, max_rate):
    deflection, deviation = models
    limits = Limits(max_dz=max_dz, max_dv=max_dv, max_rate=max_rate)
    policy = DeflectionCompensator(
        ForceTable(deflection), DT, tau_z=0.05, deviation=ForceTable(deviation), limits=limits
    )
    free = DeflectionCompensator(
        ForceTable(deflection),
        DT,
        tau_z=0.05,
        deviation=ForceTable(deviation),
        limits=Limits.unbounded(),
    )
    bound_z = ForceTable(deflection).model.predict(np.linspace(0, 40, 4001)[:, None]).max()
    previous = 0.0
    for c, c_free in zip(run(policy, forces), run(free, forces)):
        assert abs(c.dz) <= max_dz + 1e-12 and abs(c.dv) <= max_dv + 1e-12
        assert abs(c.dz - previous) <= max_rate * DT + 1e-12
        previous = c.dz
        # Without limits the correction still stays within the model's own range.
        assert -bound_z - 1e-9 <= c_free.dz <= 1e-9


def test_flags(models):
    deflection, deviation = models
    policy = DeflectionCompensator(
        ForceTable(deflection),
        DT,
        tau_z=0.05,
        deviation=ForceTable(deviation),
        limits=Limits(max_rate=0.5),
    )
    assert run(policy, [45.0])[0].flags & Flag.FORCE_LIMIT
    policy.reset()
    c = run(policy, [35.0])[0]  # above the 30 N the model was trained to
    assert c.flags & Flag.EXTRAPOLATING and not c.flags & Flag.FORCE_LIMIT
    policy.reset()
    steps = run(policy, [20.0] * 50)
    assert steps[0].flags & Flag.CLAMPED  # 0.5 mm/s × 4 ms = 2 µm per cycle at most
    assert flag_names(steps[0].flags) == ["clamped"]


def test_bayes_model_flags_uncertain_predictions():
    rng = np.random.default_rng(2)
    fn = np.r_[rng.uniform(2, 8, 150), rng.uniform(32, 36, 150)]
    model = BayesForceModel(n_basis=12).fit(fn[:, None], fn / K_Z + rng.normal(0, 0.001, 300))
    policy = DeflectionCompensator(ForceTable(model), DT, tau_z=0.05, angular=False)
    assert not run(policy, [5.0])[0].flags & Flag.UNCERTAIN
    assert run(policy, [20.0], t0=1.0)[0].flags & Flag.UNCERTAIN  # in the gap of the data


def test_bad_measurements_never_raise(models):
    policy = DeflectionCompensator(ForceTable(models[0]), DT, tau_z=0.05, angular=False)
    good = run(policy, [20.0] * 10)[-1]
    t = 10 * DT
    for bad in (
        Measurement(t + DT, math.nan, 0.0),
        Measurement(t + DT, 20.0, math.inf),
        Measurement(math.nan, 20.0, 0.0),
        Measurement(t + DT, -math.inf, 0.0),
    ):
        c = policy.step(bad)
        assert (c.dz, c.dv, c.dx) == (good.dz, good.dv, good.dx)  # zero change
        assert c.flags == Flag.INVALID_INPUT
    stale = policy.step(Measurement(t, 25.0, 0.0))  # time did not advance
    assert stale.dz == good.dz and stale.flags == Flag.STALE
    assert policy.step(Measurement(t + DT, 20.0, 0.0)).flags == Flag.NONE


def test_model_error_holds_the_last_correction(models):
    class Broken(NullPolicy):
        def _step(self, elapsed, fn, ft):
            raise ZeroDivisionError("model blew up")

    c = Broken(DT).step(Measurement(DT, 1.0, 0.0))
    assert c.flags == Flag.MODEL_ERROR and c.dz == 0.0


def test_artifact_round_trip_gives_identical_corrections(tmp_path, models, artifact):
    path = tmp_path / "model.json"
    path.write_text(json.dumps(artifact))
    in_memory = DeflectionCompensator(
        ForceTable(models[0]),
        DT,
        tau_z=0.05,
        deviation=ForceTable(models[1]),
        tau_v=0.08,
        tool_offset=(5.0, 80.0),
    )
    loaded = load_policy(str(path), policy="dmp-al", dt=DT, tool_offset=(5.0, 80.0))
    forces = np.random.default_rng(5).uniform(0, 42, 1000)
    assert run(loaded, forces) == run(in_memory, forces)  # bit for bit, flags included


def test_policies_by_name(artifact):
    model = CompensationModel.load(artifact)
    assert make_policy("dmp-l", DT, model=model).name == "dmp-l"
    assert isinstance(make_policy("none", DT), NullPolicy)
    assert {"dmp-l", "dmp-al", "none", "pid", "adrc", "switching", "admittance"} <= set(
        policy_names()
    )
    p1, p2 = model.policy("dmp-al", DT), model.policy("dmp-al", DT)
    run(p1, [20.0] * 10)
    assert p2.state == (0.0, 0.0)  # sessions on one model are independent


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda a: make_policy("dmp-xl", DT), "policy"),
        (lambda a: make_policy("dmp-l", DT), "model"),
        (lambda a: make_policy("none", 0.0), "dt"),
        (lambda a: make_policy("none", -1.0), "dt"),
        (lambda a: load_policy(a, "dmp-al", dt=math.nan), "dt"),
        (lambda a: load_policy("/nonexistent/model.json"), "artifact"),
        (lambda a: load_policy({**a, "format": "other"}), "format"),
        (lambda a: load_policy({**a, "deflection": {"model": {}, "tau": 0.05}}), "model.format"),
        (
            lambda a: load_policy({**a, "deflection": {**a["deflection"], "tau": -1}}),
            "deflection.tau",
        ),
        (lambda a: load_policy({**a, "deviation": None}, "dmp-al"), "policy"),
        (lambda a: load_policy(a, tool_offset=(math.nan, 0.0)), "tool_offset.dx"),
        (lambda a: Limits(max_dz=-1.0), "max_dz"),
    ],
)
def test_bad_arguments_name_the_field(artifact, call, field):
    with pytest.raises(InputError, match=field):
        call(artifact)


def test_read_artifact_rejects_bad_json(tmp_path):
    path = tmp_path / "model.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="artifact"):
        read_artifact(path)


def test_the_compensators_law_cannot_recurse(models):
    """The class's ``_step`` is the compiled closure built in ``__init__``/``reset``, never a
    call back into itself: without the closure it fails at once (it used to recurse until
    RecursionError), and with it it is the very law ``step`` runs."""

    class Uncompiled(DeflectionCompensator):
        def _reset(self) -> None:  # a subclass that forgets to build the closure
            pass

    broken = Uncompiled(ForceTable(models[0]), DT, tau_z=0.05, angular=False)
    with pytest.raises(AttributeError):
        broken._step(DT, 10.0, 0.0)
    assert broken.step(Measurement(DT, 10.0, 0.0)).flags == Flag.MODEL_ERROR  # still answers

    forces = (10.0, 20.0, 25.0)
    policy = DeflectionCompensator(
        ForceTable(models[0]), DT, tau_z=0.05, angular=False, limits=Limits.unbounded()
    )
    twin = DeflectionCompensator(
        ForceTable(models[0]), DT, tau_z=0.05, angular=False, limits=Limits.unbounded()
    )
    via_law = [policy._step(DT, fn, 0.35 * fn) for fn in forces]
    via_step = run(twin, forces)
    assert [c.dz for c in via_law] == [c.dz for c in via_step]
    policy.reset()  # a new closure: fresh state
    assert policy.state == (0.0, 0.0)
