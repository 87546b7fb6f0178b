"""Form-error metrics on synthetic clouds with known answers (docs/design.md §4.7, eq. 7.1/7.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import (
    PlaneReference,
    error_stats,
    form_error,
    minimum_zone_flatness,
)


def grid_scan(n_lines=81, per_line=60, length=40.0, width=8.0, surface=None, noise=0.0, seed=0):
    """A scan as the laser delivers it: ``n_lines`` lines across x at equal y steps."""
    y = np.repeat(np.linspace(0.0, length, n_lines), per_line)
    x = np.tile(np.linspace(0.0, width, per_line), n_lines)
    z = np.zeros_like(x) if surface is None else surface(x, y)
    z = z + np.random.default_rng(seed).normal(0.0, noise, x.size) if noise else z
    return np.column_stack([x, y, z])


@pytest.mark.parametrize("angle_deg", [-0.5, 0.0, 0.2005, 1.0, 5.0])
def test_tilted_plane_gives_its_angle(angle_deg):
    slope = math.tan(math.radians(angle_deg))
    pts = grid_scan(surface=lambda x, y: 0.07 + slope * x)
    fe = form_error(pts)
    assert fe.line_mode == "scan-lines"
    assert fe.angular.n == 81
    assert fe.angular.mean == pytest.approx(angle_deg, abs=1e-3)
    assert fe.angular.std < 1e-9
    assert np.allclose(fe.profile.theta, angle_deg, atol=1e-3)
    # Positive angle = surface rising toward +x (docs/design.md §3).
    assert math.copysign(1, fe.angular.mean) == math.copysign(1, angle_deg) or angle_deg == 0


def test_tilted_plane_in_an_unstructured_cloud_gives_its_angle():
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 8, 50_000), rng.uniform(0, 40, 50_000)
    pts = np.column_stack([x, y, math.tan(math.radians(0.3)) * x])
    fe = form_error(pts, bin_width=1.0)
    assert fe.line_mode == "bins"
    assert fe.angular.n == 40
    assert fe.angular.mean == pytest.approx(0.3, abs=1e-3)


def test_desired_angle_is_subtracted():
    pts = grid_scan(surface=lambda x, y: math.tan(math.radians(0.5)) * x)
    fe = form_error(pts, desired_angle=0.5)
    assert fe.angular.rms == pytest.approx(0.0, abs=1e-6)


def test_angle_sign_follows_the_process_frame_when_scanning_along_scan_x():
    # Feed along scan +x: process x = y × z = -scan y, so a rise toward +scan-y is negative.
    rng = np.random.default_rng(1)
    sx, sy = rng.uniform(0, 40, 20_000), rng.uniform(0, 8, 20_000)
    pts = np.column_stack([sx, sy, math.tan(math.radians(0.4)) * sy])
    fe = form_error(pts, scan_direction=(1, 0, 0), bin_width=2.0)
    assert fe.angular.mean == pytest.approx(-0.4, abs=1e-3)
    assert fe.profile.y.min() >= 0 and fe.profile.y.max() <= 40


def test_known_step_gives_known_mean_std_and_rms():
    h = 0.1
    pts = grid_scan(n_lines=80, length=39.5, surface=lambda x, y: np.where(y < 20.0, h, 0.0))
    fe = form_error(pts, PlaneReference.at_height(0.0), bin_width=0.5)
    assert fe.linear.mean == pytest.approx(h / 2, abs=1e-12)
    assert fe.linear.std == pytest.approx(h / 2, abs=1e-12)
    assert fe.linear.rms == pytest.approx(h / math.sqrt(2), abs=1e-12)
    assert np.allclose(fe.profile.delta[fe.profile.y < 20], h)
    assert np.allclose(fe.profile.delta[fe.profile.y > 20], 0.0)


def test_reference_height_shifts_the_mean_only():
    pts = grid_scan(surface=lambda x, y: 0.05 + 0.01 * np.sin(y), noise=0.004)
    a = form_error(pts, PlaneReference.at_height(0.0))
    b = form_error(pts, PlaneReference.at_height(0.02))
    assert b.linear.mean == pytest.approx(a.linear.mean - 0.02, abs=1e-12)
    assert b.linear.std == pytest.approx(a.linear.std, abs=1e-12)
    assert b.flatness.least_squares == pytest.approx(a.flatness.least_squares, abs=1e-12)


def test_std_and_rms_are_the_thesis_formulas_exactly():
    e = np.array([0.01, -0.02, 0.03, 0.0, 0.07])
    s = error_stats(e)
    mu = sum(e) / len(e)
    assert s.mean == pytest.approx(mu, rel=1e-15)
    assert s.std == pytest.approx(math.sqrt(sum((v - mu) ** 2 for v in e) / len(e)), rel=1e-14)
    assert s.rms == pytest.approx(math.sqrt(sum(v * v for v in e) / len(e)), rel=1e-14)
    assert s.std == pytest.approx(np.std(e, ddof=0), rel=1e-14)  # population, not ddof=1
    assert s.std != pytest.approx(np.std(e, ddof=1), rel=1e-3)


finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, width=64)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 300), elements=finite))
def test_rms_squared_is_mean_squared_plus_std_squared(e):
    s = error_stats(e)
    assert s.rms**2 == pytest.approx(s.mean**2 + s.std**2, rel=1e-9, abs=1e-15)
    assert s.std >= 0 and s.rms >= abs(s.mean) - 1e-15


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_metrics_do_not_depend_on_point_order(seed):
    rng = np.random.default_rng(seed)
    pts = grid_scan(n_lines=21, per_line=15, surface=lambda x, y: 0.02 * x + 0.001 * y, noise=0.01)
    shuffled = pts[rng.permutation(len(pts))]
    a, b = form_error(pts), form_error(shuffled)
    for name in ("mean", "std", "rms"):
        assert getattr(b.linear, name) == pytest.approx(getattr(a.linear, name), abs=1e-12)
        assert getattr(b.angular, name) == pytest.approx(getattr(a.angular, name), abs=1e-9)
    assert np.allclose(a.profile.delta, b.profile.delta, atol=1e-12)
    assert np.allclose(a.profile.theta, b.profile.theta, atol=1e-9)
    assert b.flatness.minimum_zone == pytest.approx(a.flatness.minimum_zone, abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.001, 0.05))
def test_minimum_zone_never_exceeds_least_squares_flatness(seed, noise):
    rng = np.random.default_rng(seed)
    pts = grid_scan(n_lines=25, per_line=20, noise=noise, seed=seed)
    pts[rng.integers(0, len(pts), 5), 2] += rng.normal(0, 5 * noise, 5)  # a few chips/burrs
    fe = form_error(pts)
    assert 0 < fe.flatness.minimum_zone <= fe.flatness.least_squares + 1e-12


def test_minimum_zone_of_a_known_zone():
    # Heights on a tilted plane, with every point inside ±0.01 and the zone touched at
    # four corners: the minimum zone is exactly 0.02 whatever the tilt.
    x, y = np.meshgrid(np.linspace(0, 8, 30), np.linspace(0, 40, 40))
    x, y = x.ravel(), y.ravel()
    r = 0.01 * np.sin(7 * x + 3 * y) * 0.5
    corners = [0, 29, len(x) - 30, len(x) - 1]
    r[corners] = [0.01, -0.01, -0.01, 0.01]
    width = minimum_zone_flatness(x, y, r + 0.003 * x - 0.001 * y + 2.0)
    assert width == pytest.approx(0.02, abs=1e-9)


def test_flat_plane_has_no_flatness_error_and_sa_sq_match_roughness():
    pts = grid_scan(n_lines=200, per_line=200, surface=lambda x, y: 0.3 * x + 0.1, noise=0.008)
    fe = form_error(pts)
    assert fe.sq == pytest.approx(0.008, rel=0.03)
    assert fe.sa == pytest.approx(0.008 * math.sqrt(2 / math.pi), rel=0.03)
    assert fe.flatness.minimum_zone <= fe.flatness.least_squares


def test_profile_bins_line_up_on_the_origin_and_width():
    pts = grid_scan(n_lines=161, length=40.0, surface=lambda x, y: 0.001 * y)
    fe = form_error(pts, bin_width=2.0, bin_origin=1.0)
    assert np.allclose(np.diff(fe.profile.y), 2.0)
    assert np.allclose((fe.profile.y - 1.0 - 1.0) % 2.0, 0.0)
    assert fe.profile.y[0] == pytest.approx(0.0)  # bin [-1, 1) holds the line at y = 0
    assert np.allclose(fe.profile.delta, 0.001 * fe.profile.y, atol=0.0011)
    assert np.isfinite(fe.profile.theta).all()
    d = fe.to_dict()
    assert d["profile"]["bin_width"] == 2.0 and len(d["profile"]["y"]) == len(fe.profile.y)


def test_bad_arguments_are_named():
    pts = grid_scan()
    with pytest.raises(InputError, match="bin_width"):
        form_error(pts, bin_width=0)
    with pytest.raises(InputError, match="bin_width"):
        form_error(pts, bin_width=1e-6)
    with pytest.raises(InputError, match="scan_direction"):
        form_error(pts, scan_direction=(0, 0, 1))
    with pytest.raises(InputError, match="points"):
        form_error(np.empty((0, 3)))
    rng = np.random.default_rng(0)
    loose = np.column_stack([rng.uniform(0, 8, 30), rng.uniform(0, 40, 30), np.zeros(30)])
    with pytest.raises(InputError, match="line_width"):
        form_error(loose, line_width=0.01)  # an area, but bins too thin to hold 3 points
    with pytest.raises(InputError, match="reference"):
        form_error(pts, reference="plane")


@pytest.mark.parametrize(
    "pts, needle",
    [
        (np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]]), "2 point"),
        (
            np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 0.1], [3.0, 3.0, 0.0]]),
            "collinear",
        ),
        (grid_scan()[::60], "collinear"),  # one point per scan line, all at x = 0
        (np.zeros((5, 3)), "coincide"),
    ],
)
def test_degenerate_geometry_is_named_not_line_width(pts, needle):
    with pytest.raises(InputError, match=needle) as err:
        form_error(pts)
    assert err.value.field == "points" and "line_width" not in err.value.message
