"""Discrete and rhythmic DMPs: reproduction, convergence, scaling, stepping, bad input."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.dmp import DiscreteDMP, ForceCoupledDMP, RhythmicDMP
from lfd_deburr.dmp.transformation import TransformationSystem
from lfd_deburr.errors import InputError

#: reproduction bound: RMSE of the rollout against the demo, as a fraction of its range,
#: with the default 20 kernels (measured ≤ 0.21 % discrete, 0.16 % rhythmic on these demos
#: with the least-squares fit; the LWR fit it replaced was at 1–2 %)
REPRODUCTION_BOUND = 0.005


def minimum_jerk(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def imitation_demos(n=1001):
    """The benchmark's three demonstrations (benchmarks/bench_dmp.py): 1 s, 2 DoF."""
    t = np.linspace(0.0, 1.0, n)
    s = minimum_jerk(t)

    def settling(decay, omega):  # step response of an underdamped system: rest to rest-ish
        return 1.0 - np.exp(-decay * t) * (np.cos(omega * t) + decay / omega * np.sin(omega * t))

    return {
        "minimum-jerk": (t, np.c_[s, -0.5 * s]),
        "s-curve": (t, np.c_[s, 0.4 * s + 0.25 * np.sin(2 * np.pi * s)]),
        "decaying-oscillation": (
            t,
            np.c_[settling(5.0, 6 * np.pi), -0.5 * settling(6.0, 4 * np.pi)],
        ),
    }


#: imitation RMSE bounds (units of the demo, range ≈ 1) with 20 kernels, rollout at the
#: demo's dt: measured 4.7e-4, 6.0e-4, 1.38e-3 with ~30 % margin. movement_primitives'
#: DMP (20 weights per DoF, its RK4) reaches 9.4e-4, 1.2e-3, 3.8e-3 on the same demos, so
#: these bounds also hold us below the peer; the LWR fit this replaced was at 7.9e-3, 9.5e-3.
IMITATION_BOUND = {"minimum-jerk": 6e-4, "s-curve": 8e-4, "decaying-oscillation": 1.8e-3}


@pytest.mark.parametrize("name", list(IMITATION_BOUND))
def test_imitation_rmse_with_20_kernels(name):
    t, Y = imitation_demos()[name]
    dmp = DiscreteDMP(n_dims=2, n_basis=20).fit(t, Y)
    _, Y2 = dmp.rollout(dt=t[1] - t[0])
    rmse = float(np.sqrt(np.mean((Y2 - Y) ** 2)))
    assert rmse < IMITATION_BOUND[name], rmse


def test_kernels_are_evenly_spaced_in_time():
    dmp = DiscreteDMP(n_dims=1, n_basis=11)
    t_centres = dmp.canonical.time_of_phase(dmp.basis.centres, 1.0)
    np.testing.assert_allclose(t_centres, np.linspace(0.0, 1.0, 11), atol=1e-12)
    # each kernel falls to `overlap` at its right neighbour
    c, h = dmp.basis.centres, dmp.basis.widths
    np.testing.assert_allclose(np.exp(-h[:-1] * (c[1:] - c[:-1]) ** 2), 0.5)


def _run(dmp, stepper, dts, couplings):
    out = []
    for dt, c in zip(dts, couplings):
        y, yd = stepper(dt, c)
        out.append(np.r_[y, yd])
    return np.array(out)


@pytest.mark.parametrize("n_dims", [1, 2, 3, 4, 5, 6])
def test_compiled_step_matches_reference(n_dims):
    rng = np.random.default_rng(n_dims)
    t = np.linspace(0.0, 1.5, 601)
    Y = (
        rng.normal(0, 3, n_dims)
        + np.outer(minimum_jerk(t / 1.5), rng.normal(0, 5, n_dims))
        + np.outer(np.sin(np.pi * t / 1.5) ** 2, rng.normal(0, 1, n_dims))
    )
    dmp = DiscreteDMP(n_dims=n_dims, n_basis=20).fit(t, Y)
    # nominal cycles, a few late and long ones (each a new transition), a coupling on some
    dts = [0.002] * 600
    for k in range(7, 600, 60):
        dts[k], dts[k + 1] = 0.0021, 0.02
    couplings = [rng.normal(0, 20, n_dims) if k % 3 == 0 else None for k in range(600)]
    for kwargs in ({}, {"start": Y[0] + 1.0, "goal": -Y[-1], "duration": 0.7}):
        dmp.reset(**kwargs)
        fast = _run(dmp, dmp.step, dts, couplings)
        dmp.reset(**kwargs)
        ref = _run(dmp, dmp.step_reference, dts, couplings)
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)
        # interleaved: both continue the same state
        dmp.reset(**kwargs)
        mixed = _run(
            dmp,
            lambda dt, c, k=iter(range(600)): (dmp.step if next(k) % 2 else dmp.step_reference)(
                dt, c
            ),
            dts,
            couplings,
        )
        np.testing.assert_allclose(mixed, ref, rtol=0, atol=1e-12)
    assert dmp.canonical.x == pytest.approx(dmp.canonical.phase(sum(dts), 0.7), rel=1e-9)


def test_compiled_step_allocates_nothing_but_reuses_its_arrays():
    t, Y = imitation_demos()["s-curve"]
    dmp = DiscreteDMP(n_dims=2).fit(t, Y)
    y1, yd1 = dmp.step(0.001)
    y2, yd2 = dmp.step(0.001)
    assert y1 is y2 and yd1 is yd2 and y1 is dmp._y


def test_force_coupled_compiled_step_matches_reference():
    t, Y = rest_to_rest_demo(np.array([0.0, 1.0]), np.array([2.0, -1.0]), np.array([0.3, 0.1]))
    dmp = ForceCoupledDMP([lambda fn, ft: 0.1 * fn - ft, None], n_dims=2).fit(t, Y)
    rng = np.random.default_rng(3)
    forces = rng.uniform(0, 30, (700, 2))
    dmp.reset()
    fast = np.array([np.r_[dmp.step(0.002, fn, ft, coupling=[1.0, -2.0])] for fn, ft in forces])
    dmp.reset()
    ref = np.array(
        [
            np.r_[dmp.step_reference(0.002, fn, ft, coupling=np.array([1.0, -2.0]))]
            for fn, ft in forces
        ]
    )
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)
    for bad in (float("nan"), float("inf"), "x"):
        with pytest.raises(InputError, match="fn"):
            dmp.step(0.002, bad, 0.0)
        with pytest.raises(InputError, match="ft"):
            dmp.step(0.002, 1.0, bad)


def test_rhythmic_compiled_step_matches_reference():
    t = np.linspace(0.0, 2.0, 2001)
    Y = np.c_[np.sin(2 * math.pi * t) + 0.2 * np.cos(6 * math.pi * t), np.cos(2 * math.pi * t)]
    dmp = RhythmicDMP(n_dims=2, n_basis=25).fit(t, Y, period=1.0)
    rng = np.random.default_rng(4)
    dts = [0.001] * 1500
    for k in range(5, 1500, 100):
        dts[k] = 0.0137
    couplings = [rng.normal(0, 5, 2) if k % 4 == 0 else None for k in range(1500)]
    for kwargs in ({}, {"anchor": [1.0, 2.0], "period": 0.6, "amplitude": 1.5}):
        dmp.reset(**kwargs)
        fast = _run(dmp, dmp.step, dts, couplings)
        dmp.reset(**kwargs)
        ref = _run(dmp, dmp.step_reference, dts, couplings)
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12)


def rest_to_rest_demo(start, goal, bump, n=1001, duration=1.0):
    """A smooth demo from rest to rest: minimum jerk plus a bump (positions in mm)."""
    t = np.linspace(0.0, duration, n)
    s = t / duration
    minjerk = 10 * s**3 - 15 * s**4 + 6 * s**5
    shape = np.sin(np.pi * s) ** 4
    Y = start + (goal - start) * minjerk[:, None] + bump * shape[:, None]
    return t, Y


@settings(max_examples=25)
@given(
    start=st.lists(st.floats(-10, 10), min_size=2, max_size=2),
    delta=st.lists(st.floats(1.0, 10.0), min_size=2, max_size=2),
    sign=st.sampled_from([-1.0, 1.0]),
    bump=st.lists(st.floats(-3, 3), min_size=2, max_size=2),
)
def test_reproduces_demonstration(start, delta, sign, bump):
    start = np.array(start)
    goal = start + sign * np.array(delta)
    t, Y = rest_to_rest_demo(start, goal, np.array(bump), n=501)
    dmp = DiscreteDMP(n_dims=2, n_basis=20).fit(t, Y)
    t2, Y2 = dmp.rollout(dt=0.002)
    assert t2.shape == t.shape
    rmse = np.sqrt(np.mean((Y2 - Y) ** 2, axis=0))
    assert (rmse <= REPRODUCTION_BOUND * np.ptp(Y, axis=0)).all(), rmse / np.ptp(Y, axis=0)


@given(
    start=st.floats(-100, 100),
    goal=st.floats(-100, 100),
    new_start=st.floats(-100, 100),
    new_goal=st.floats(-100, 100),
)
def test_converges_to_goal_from_any_start(start, goal, new_start, new_goal):
    if abs(goal - start) < 0.5:
        goal = start + 1.0
    t, Y = rest_to_rest_demo(np.array([start]), np.array([goal]), np.array([2.0]), n=301)
    dmp = DiscreteDMP(n_dims=1, n_basis=15).fit(t, Y)
    dmp.reset(start=[new_start], goal=[new_goal])
    for _ in range(1500):  # 3 τ: the phase has long decayed and the spring has settled
        y, yd = dmp.step(0.002)
    scale = 1.0 + abs(new_goal - new_start)
    assert abs(y[0] - new_goal) < 1e-3 * scale
    assert abs(yd[0]) < 1e-2 * scale


def test_temporal_scaling_is_exact():
    t, Y = rest_to_rest_demo(np.array([0.0, 1.0]), np.array([5.0, -2.0]), np.array([1.0, 2.0]))
    dmp = DiscreteDMP(n_dims=2).fit(t, Y)
    t_fast, Y_fast = dmp.rollout(dt=0.001)
    t_slow, Y_slow = dmp.rollout(dt=0.002, duration=2.0)
    # The exact integration depends on dt / τ only: twice the duration at twice the step
    # visits the same states at twice the times.
    np.testing.assert_allclose(t_slow, 2 * t_fast)
    np.testing.assert_allclose(Y_slow, Y_fast, atol=1e-12)


def test_new_goal_scales_the_shape():
    t, Y = rest_to_rest_demo(np.array([1.0]), np.array([3.0]), np.array([0.5]))
    dmp = DiscreteDMP(n_dims=1).fit(t, Y)
    _, Y1 = dmp.rollout(dt=0.001)
    _, Y3 = dmp.rollout(dt=0.001, goal=[7.0])  # g − y0 three times as large
    np.testing.assert_allclose(Y3 - 1.0, 3.0 * (Y1 - 1.0), atol=1e-9)


def test_dofs_share_one_canonical_system_and_are_independent():
    t, Y = rest_to_rest_demo(np.array([0.0, 2.0]), np.array([4.0, -1.0]), np.array([1.0, 0.3]))
    both = DiscreteDMP(n_dims=2).fit(t, Y)
    _, Yb = both.rollout(dt=0.002)
    for j in range(2):
        single = DiscreteDMP(n_dims=1).fit(t, Y[:, j])
        _, Ys = single.rollout(dt=0.002)
        np.testing.assert_allclose(Yb[:, j], Ys[:, 0], atol=1e-12)


def test_step_by_step_equals_rollout():
    t, Y = rest_to_rest_demo(np.array([0.0]), np.array([1.0]), np.array([0.4]))
    dmp = DiscreteDMP().fit(t, Y)
    _, Yr = dmp.rollout(dt=0.004)
    dmp.reset()
    stepped = [dmp.step(0.004)[0][0] for _ in range(len(Yr) - 1)]
    np.testing.assert_allclose(stepped, Yr[1:, 0], atol=1e-12)


@settings(max_examples=25)
@given(dt=st.floats(0.01, 0.5))
def test_exact_integration_is_stable_for_large_steps(dt):
    t, Y = rest_to_rest_demo(np.array([0.0]), np.array([1.0]), np.array([0.4]))
    dmp = DiscreteDMP().fit(t, Y)
    _, Yr = dmp.rollout(dt=dt, duration=5.0)
    assert np.isfinite(Yr).all()
    assert np.abs(Yr).max() < 10.0
    assert abs(Yr[-1, 0] - 1.0) < 1e-2


@settings(max_examples=25)
@given(dt=st.floats(1e-4, 0.5), tau=st.floats(0.1, 20.0), alpha=st.floats(1.0, 50.0))
def test_transition_is_the_exact_critically_damped_step(dt, tau, alpha):
    """``TransformationSystem.transition`` (used by the compiled DMP and skill steps) is the
    closed-form solution of the unforced system at β_z = α_z/4 (critical damping, ω = α_z /
    2τ): e(t) = (e0 + (z0/τ + ω e0) t) exp(−ω t), z = τ ė."""
    system = TransformationSystem(alpha)
    p00, p01, p10, p11 = system.transition(dt, tau)
    w = alpha / (2.0 * tau)
    decay = math.exp(-w * dt)
    expected = (
        (1 + w * dt) * decay,
        dt / tau * decay,
        -tau * w * w * dt * decay,
        (1 - w * dt) * decay,
    )
    np.testing.assert_allclose((p00, p01, p10, p11), expected, rtol=1e-9, atol=1e-12)
    # step() applies the same coefficients to arrays (g = f = 0: e = y)
    y, z = np.array([1.0, -0.3]), np.array([0.5, 2.0])
    system.step(y, z, np.zeros(2), np.zeros(2), dt, tau)
    np.testing.assert_allclose(y, [p00 * 1.0 + p01 * 0.5, p00 * -0.3 + p01 * 2.0], atol=1e-15)
    np.testing.assert_allclose(z, [p10 * 1.0 + p11 * 0.5, p10 * -0.3 + p11 * 2.0], atol=1e-15)


def test_rhythmic_reproduces_several_periods():
    period = 0.8
    t = np.linspace(0.0, 3 * period, 2401)
    w = 2 * math.pi / period
    Y = np.c_[2.0 + np.sin(w * t) + 0.3 * np.cos(2 * w * t), -1.0 + 0.5 * np.sin(w * t + 1.0)]
    dmp = RhythmicDMP(n_dims=2, n_basis=30).fit(t, Y, period=period)
    t2, Y2 = dmp.rollout(dt=0.001, duration=3 * period)
    assert t2[-1] == pytest.approx(3 * period)
    n = min(len(t2), len(t))
    rmse = np.sqrt(np.mean((Y2[:n] - Y[:n]) ** 2, axis=0))
    assert (rmse < REPRODUCTION_BOUND * np.ptp(Y, axis=0)).all(), rmse / np.ptp(Y, axis=0)
    # The anchor is the mid-position and moves the whole oscillation.
    np.testing.assert_allclose(dmp.anchor, 0.5 * (Y.max(0) + Y.min(0)))
    _, Y_shift = dmp.rollout(dt=0.001, duration=period, anchor=dmp.anchor + [1.0, 0.0])
    np.testing.assert_allclose(Y_shift[:, 0] - 1.0, Y2[: len(Y_shift), 0], atol=1e-9)


def test_rhythmic_period_change_scales_time():
    t = np.linspace(0.0, 1.0, 1001)
    Y = np.sin(2 * math.pi * t)
    dmp = RhythmicDMP(n_dims=1).fit(t, Y)
    _, Y1 = dmp.rollout(dt=0.001)
    _, Y2 = dmp.rollout(dt=0.002, period=2.0)
    np.testing.assert_allclose(Y2, Y1, atol=1e-12)


def test_force_coupled_dmp_shifts_by_the_force_term():
    t, Y = rest_to_rest_demo(np.array([0.0]), np.array([1.0]), np.array([0.2]))
    plain = DiscreteDMP().fit(t, Y)
    coupled = ForceCoupledDMP(lambda fn, ft: [0.5 * fn + ft], n_dims=1).fit(t, Y)
    _, Yp = plain.rollout(dt=0.001, duration=3.0)
    _, Yc = coupled.rollout(dt=0.001, duration=3.0, forces=lambda t, y: (10.0, 2.0))
    # A constant force term f shifts the equilibrium by f / (α_z β_z).
    shift = (0.5 * 10.0 + 2.0) / (coupled.system.alpha_z * coupled.system.beta_z)
    assert Yc[-1, 0] - Yp[-1, 0] == pytest.approx(shift, rel=1e-3)
    # No force: identical to the plain DMP.
    _, Y0 = coupled.rollout(dt=0.001, duration=3.0)
    np.testing.assert_allclose(Y0, Yp, atol=1e-12)


def test_force_coupled_dmp_takes_an_estimator_per_dof():
    from lfd_deburr.force_models import RBFForceModel

    fn = np.linspace(1, 30, 60)
    model = RBFForceModel().fit(fn[:, None], fn / 290.0)
    t, Y = rest_to_rest_demo(np.array([0.0, 0.0]), np.array([1.0, 2.0]), np.array([0.0, 0.0]))
    dmp = ForceCoupledDMP([model, None], n_dims=2).fit(t, Y)
    term = dmp.grind_term(20.0, 5.0)
    assert term[0] == pytest.approx(20.0 / 290.0, rel=0.03)
    assert term[1] == 0.0
    with pytest.raises(InputError, match="fn"):
        dmp.grind_term(float("nan"))
    with pytest.raises(InputError, match="f_grind"):
        ForceCoupledDMP([model], n_dims=2)


@pytest.mark.parametrize(
    "t, Y, field",
    [
        ([0.0, 0.2, 0.1, 0.3], [0, 1, 2, 3], r"t\[2\]"),
        ([0.0, 0.1, 0.1, 0.3], [0, 1, 2, 3], r"t\[2\]"),
        ([0.0, 0.1, 0.2, 0.3], [0, np.nan, 2, 3], r"Y\[1\]"),
        ([0.0, 0.1, 0.2, 0.3], [[0, 1], [1, 2], [2, np.inf], [3, 4]], r"Y\[2, 1\]"),
        ([0.0, 0.1, 0.2, np.inf], [0, 1, 2, 3], r"t\[3\]"),
        ([0.0, 0.1, 0.2, 0.3], [0, 1, 2], "Y: has 3 samples"),
        ([0.0, 0.1], [0, 1], "t: needs at least 3"),
    ],
)
def test_bad_demonstrations_name_the_field(t, Y, field):
    n_dims = np.asarray(Y).shape[1] if np.ndim(Y) == 2 else 1
    with pytest.raises(InputError, match=field):
        DiscreteDMP(n_dims=n_dims).fit(t, Y)


def test_bad_arguments_name_the_argument():
    t, Y = rest_to_rest_demo(np.array([0.0]), np.array([1.0]), np.array([0.2]))
    with pytest.raises(InputError, match="Y: has 1 columns"):
        DiscreteDMP(n_dims=2).fit(t, Y)
    with pytest.raises(InputError, match="not fitted"):
        DiscreteDMP().rollout()
    dmp = DiscreteDMP().fit(t, Y)
    for bad in (0.0, -0.001, float("nan")):
        with pytest.raises(InputError, match="dt"):
            dmp.step(bad)
        with pytest.raises(InputError, match="dt"):
            dmp.step_reference(bad)
        with pytest.raises(InputError, match="dt"):
            dmp.rollout(dt=bad)
    with pytest.raises(InputError, match="duration"):
        dmp.rollout(duration=-1.0)
    with pytest.raises(InputError, match="n_basis"):
        DiscreteDMP(n_basis=1)
    with pytest.raises(InputError, match="period"):
        RhythmicDMP().fit(t, Y, period=5.0)
