"""Tool-tip offset: the tilt rotation's sign, pivot calibration from noisy poses, degeneracy.

Tolerance: 7 poses over ±15° with 0.005 mm position noise recover (d_x, d_z) within
0.05 mm (standard error ≈ 0.01 mm); noise-free poses within 1e-6 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibration.tool import (
    fit_tool_offset,
    origin_shift_keeping_tip,
    tilt_rotation,
    tool_tip_position,
)
from lfd_deburr.errors import InputError


def _poses(d, point, v_deg, noise=0.0, seed=0):
    """Robot origins (N, 2) whose tip at offset d touches ``point`` at tilts v."""
    origins = np.asarray(point, float) - tilt_rotation(v_deg) @ np.asarray(d, float)
    return origins + np.random.default_rng(seed).normal(0.0, noise, origins.shape)


def test_tilt_turns_x_toward_z_and_is_minus_v_about_y():
    np.testing.assert_allclose(tilt_rotation(90.0) @ [1.0, 0.0], [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(tilt_rotation(90.0) @ [0.0, 1.0], [-1.0, 0.0], atol=1e-15)
    for v in (-37.0, 5.0, 120.0):
        about_y = Rotation.from_euler("y", -v, degrees=True).as_matrix()  # right-hand, −v
        np.testing.assert_allclose(tilt_rotation(v), about_y[np.ix_([0, 2], [0, 2])], atol=1e-15)
    # The tilt has the sign of the slope atan(dz/dx) it cuts (docs/design.md §3).
    tool_axis = tilt_rotation(3.0) @ [1.0, 0.0]
    assert np.degrees(np.arctan2(tool_axis[1], tool_axis[0])) == pytest.approx(3.0)
    assert tilt_rotation(np.array([0.0, 10.0])).shape == (2, 2, 2)


def test_origin_shift_keeps_the_tip_in_place():
    d_x, d_z = 2.5, -115.0
    for v in (-1.0, 0.0, 0.4, 25.0):
        tip_before = tool_tip_position([0.0, 0.0], 0.0, d_x, d_z)
        shift = origin_shift_keeping_tip(v, d_x, d_z)
        np.testing.assert_allclose(tool_tip_position(shift, v, d_x, d_z), tip_before, atol=1e-12)


def test_origin_shift_matches_the_compensator():
    # The control package's compensator must use the same kinematics (one convention).
    compensator = pytest.importorskip("lfd_deburr.control.compensator")
    tip_compensation = getattr(compensator, "tip_compensation", None)
    if tip_compensation is None:
        pytest.skip("lfd_deburr.control.compensator has no tip_compensation")
    for v in (-2.0, 0.3, 7.0):
        np.testing.assert_allclose(
            tip_compensation(v, 2.5, -115.0), origin_shift_keeping_tip(v, 2.5, -115.0), atol=1e-12
        )


def test_noisy_pivot_recovers_the_offset():
    d = (2.5, -115.0)
    v = np.linspace(-15.0, 15.0, 7)
    origins = _poses(d, (12.0, 4.0), v, noise=0.005)
    fit = fit_tool_offset(origins[:, 0], origins[:, 1], v)
    assert fit.d_x == pytest.approx(d[0], abs=0.05)
    assert fit.d_z == pytest.approx(d[1], abs=0.05)
    np.testing.assert_allclose(fit.points[0], (12.0, 4.0), atol=0.05)
    assert 0.001 < fit.residual_rms < 0.01
    assert fit.dof == 14 - 4 and fit.std_error is not None and max(fit.std_error) < 0.03
    assert fit.tilt_spread_deg == pytest.approx(30.0)


def test_several_touch_points_share_one_offset():
    d = (-4.0, 98.0)
    va, vb = np.array([-10.0, 0.0, 10.0]), np.array([-5.0, 5.0])
    origins = np.vstack([_poses(d, (0.0, 0.0), va), _poses(d, (30.0, -2.0), vb)])
    fit = fit_tool_offset(
        origins[:, 0], origins[:, 1], np.concatenate([va, vb]), groups=list("aaabb")
    )
    assert (fit.d_x, fit.d_z) == pytest.approx(d, abs=1e-9)
    assert fit.group_names == ("a", "b")
    np.testing.assert_allclose(fit.points, [[0.0, 0.0], [30.0, -2.0]], atol=1e-9)


def test_two_poses_fit_exactly_and_say_so():
    v = np.array([-8.0, 8.0])
    origins = _poses((1.0, -50.0), (0.0, 0.0), v)
    fit = fit_tool_offset(origins[:, 0], origins[:, 1], v)
    assert (fit.d_x, fit.d_z) == pytest.approx((1.0, -50.0), abs=1e-9)
    assert fit.dof == 0 and fit.std_error is None


def test_degenerate_poses_are_refused():
    with pytest.raises(InputError, match="all 3 poses are at v = 5") as info:
        fit_tool_offset([0.0, 1.0, 2.0], [0.0, 0.0, 0.0], [5.0, 5.0, 5.0])
    assert info.value.field == "v"
    with pytest.raises(InputError, match="at least 2 poses") as info:
        fit_tool_offset([0.0], [0.0], [3.0])
    assert info.value.field == "poses"
    with pytest.raises(InputError, match="span only 0.5"):
        fit_tool_offset([0.0, 1.0], [0.0, 0.0], [0.0, 0.5])
    # Different tilts, but each touch point seen at one tilt only: still unobservable.
    with pytest.raises(InputError, match="no touch point"):
        fit_tool_offset([0.0, 1.0], [0.0, 0.0], [0.0, 10.0], groups=["a", "b"])
    with pytest.raises(InputError) as info:
        fit_tool_offset([0.0, np.nan], [0.0, 0.0], [0.0, 10.0])
    assert info.value.field == "x[1]"
    with pytest.raises(InputError, match="x has 2"):
        fit_tool_offset([0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 10.0])


@settings(max_examples=60, deadline=None)
@given(
    d_x=st.floats(-200.0, 200.0),
    d_z=st.floats(-300.0, 300.0),
    p_x=st.floats(-500.0, 500.0),
    p_z=st.floats(-500.0, 500.0),
    tilts=st.lists(st.floats(-45.0, 45.0), min_size=2, max_size=10),
)
def test_property_pivot_recovers_random_offsets(d_x, d_z, p_x, p_z, tilts):
    v = np.array(tilts)
    origins = _poses((d_x, d_z), (p_x, p_z), v)
    if np.ptp(v) < 1.0:
        with pytest.raises(InputError):
            fit_tool_offset(origins[:, 0], origins[:, 1], v)
        return
    fit = fit_tool_offset(origins[:, 0], origins[:, 1], v)
    # Error grows like rounding / tilt range (rad); 1e-6 mm is far above that here.
    assert fit.d_x == pytest.approx(d_x, abs=1e-6)
    assert fit.d_z == pytest.approx(d_z, abs=1e-6)
    assert fit.residual_rms < 1e-8
