"""Discrete and rhythmic DMPs: reproduction, convergence, scaling, stepping, bad input."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.dmp import DiscreteDMP, ForceCoupledDMP, RhythmicDMP
from lfd_deburr.errors import InputError

#: reproduction bound: RMSE of the rollout against the demo, as a fraction of its range,
#: with the default 20 kernels (measured 1–2 % on these demos)
REPRODUCTION_BOUND = 0.03


def rest_to_rest_demo(start, goal, bump, n=1001, duration=1.0):
    """A smooth demo from rest to rest: minimum jerk plus a bump (positions in mm)."""
    t = np.linspace(0.0, duration, n)
    s = t / duration
    minjerk = 10 * s**3 - 15 * s**4 + 6 * s**5
    shape = np.sin(np.pi * s) ** 4
    Y = start + (goal - start) * minjerk[:, None] + bump * shape[:, None]
    return t, Y


@settings(max_examples=25)
@given(start=st.lists(st.floats(-10, 10), min_size=2, max_size=2),
       delta=st.lists(st.floats(1.0, 10.0), min_size=2, max_size=2),
       sign=st.sampled_from([-1.0, 1.0]),
       bump=st.lists(st.floats(-3, 3), min_size=2, max_size=2))
def test_reproduces_demonstration(start, delta, sign, bump):
    start = np.array(start)
    goal = start + sign * np.array(delta)
    t, Y = rest_to_rest_demo(start, goal, np.array(bump), n=501)
    dmp = DiscreteDMP(n_dims=2, n_basis=20).fit(t, Y)
    t2, Y2 = dmp.rollout(dt=0.002)
    assert t2.shape == t.shape
    rmse = np.sqrt(np.mean((Y2 - Y) ** 2, axis=0))
    assert (rmse <= REPRODUCTION_BOUND * np.ptp(Y, axis=0)).all(), rmse / np.ptp(Y, axis=0)


@given(start=st.floats(-100, 100), goal=st.floats(-100, 100),
       new_start=st.floats(-100, 100), new_goal=st.floats(-100, 100))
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


@pytest.mark.parametrize("t, Y, field", [
    ([0.0, 0.2, 0.1, 0.3], [0, 1, 2, 3], r"t\[2\]"),
    ([0.0, 0.1, 0.1, 0.3], [0, 1, 2, 3], r"t\[2\]"),
    ([0.0, 0.1, 0.2, 0.3], [0, np.nan, 2, 3], r"Y\[1\]"),
    ([0.0, 0.1, 0.2, 0.3], [[0, 1], [1, 2], [2, np.inf], [3, 4]], r"Y\[2, 1\]"),
    ([0.0, 0.1, 0.2, np.inf], [0, 1, 2, 3], r"t\[3\]"),
    ([0.0, 0.1, 0.2, 0.3], [0, 1, 2], "Y: has 3 samples"),
    ([0.0, 0.1], [0, 1], "t: needs at least 3"),
])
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
            dmp.rollout(dt=bad)
    with pytest.raises(InputError, match="duration"):
        dmp.rollout(duration=-1.0)
    with pytest.raises(InputError, match="n_basis"):
        DiscreteDMP(n_basis=1)
    with pytest.raises(InputError, match="period"):
        RhythmicDMP().fit(t, Y, period=5.0)
