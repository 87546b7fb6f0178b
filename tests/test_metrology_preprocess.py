"""Region of interest from r1..r4 (thesis 6.1.1), outlier removal and down-sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import (
    RegionOfInterest,
    crop_to_corners,
    remove_statistical_outliers,
    voxel_down_sample,
)


def rectangle(angle_deg, width=8.0, length=40.0, origin=(10.0, -5.0)):
    """Corners r1..r4 of a rectangle rotated by ``angle_deg``; r4 -> r2 runs along its length."""
    c, s = math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))
    along, across = np.array([c, s, 0.0]), np.array([s, -c, 0.0])  # across = along × z
    o = np.array([*origin, 0.0])
    r4 = o
    r2 = o + length * along
    r1 = o + width * across
    r3 = o + width * across + length * along
    return np.array([r1, r2, r3, r4]), along, across, o


@settings(max_examples=30, deadline=None)
@given(st.floats(-180, 180), st.integers(0, 2**32 - 1))
def test_roi_keeps_exactly_the_points_inside(angle, seed):
    corners, along, across, origin = rectangle(angle)
    rng = np.random.default_rng(seed)
    u = rng.uniform(-4, 12, 4000)  # across, box is [0, 8]
    v = rng.uniform(-10, 50, 4000)  # along, box is [0, 40]
    # Keep clear of the boundary by 1 µm so float rounding cannot decide membership.
    keep_clear = (
        (np.abs(u) > 1e-3) & (np.abs(u - 8) > 1e-3) & (np.abs(v) > 1e-3) & (np.abs(v - 40) > 1e-3)
    )
    u, v = u[keep_clear], v[keep_clear]
    z = rng.normal(0, 0.5, u.size)
    pts = origin + np.outer(u, across) + np.outer(v, along) + np.outer(z, [0, 0, 1])
    inside = (u > 0) & (u < 8) & (v > 0) & (v < 40)
    cropped, roi = crop_to_corners(pts, corners)
    assert np.array_equal(cropped, pts[inside])
    assert roi.width == pytest.approx(8.0) and roi.length == pytest.approx(40.0)
    assert np.allclose(roi.along, along) and np.allclose(roi.normal, [0, 0, 1])


def test_corner_order_within_the_rectangle_does_not_matter_but_the_scan_edge_does():
    corners, along, _, _ = rectangle(30)
    r1, r2, r3, r4 = corners
    swapped = np.array([r3, r2, r1, r4])  # r1 and r3 exchanged: same box
    a = RegionOfInterest.from_corners(corners)
    b = RegionOfInterest.from_corners(swapped)
    assert np.allclose(a.origin, b.origin) and np.allclose(a.along, b.along)
    with pytest.raises(InputError, match="r4 -> r2"):
        RegionOfInterest.from_corners(np.array([r1, r3, r2, r4]))  # r4 -> r2 is a diagonal


def test_explicit_scan_direction_and_z_margin():
    corners, _, _, _ = rectangle(0)
    roi = RegionOfInterest.from_corners(corners, scan_direction=(1, 0, 0), z_margin=0.2)
    assert np.allclose(roi.along, [1, 0, 0])
    pts = np.array([[12.0, -6.0, 0.1], [12.0, -6.0, 0.3], [12.0, -6.0, -0.1]])
    assert roi.contains(pts).tolist() == [True, False, True]
    assert roi.to_dict()["z_max"] == 0.2


def test_two_dimensional_corners_and_tilted_plane():
    corners2d = np.array([[8, 0], [0, 40], [8, 40], [0, 0]], dtype=float)
    roi = RegionOfInterest.from_corners(corners2d)
    assert np.allclose(roi.along, [0, 1, 0]) and np.allclose(roi.across, [1, 0, 0])
    tilted = np.column_stack([corners2d, 0.1 * corners2d[:, 0]])
    roi_t = RegionOfInterest.from_corners(tilted)
    assert roi_t.normal[2] > 0.99 and roi_t.normal[0] < 0  # normal leans against the rise


def test_bad_corners_are_refused():
    with pytest.raises(InputError, match="corners"):
        RegionOfInterest.from_corners([[0, 0, 0], [1, 1, 1], [2, 2, 2]])
    with pytest.raises(InputError, match="collinear"):
        RegionOfInterest.from_corners([[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]])
    with pytest.raises(InputError, match="corners"):
        RegionOfInterest.from_corners([[0, 0, 0], [0, 1, float("nan")], [1, 1, 0], [1, 0, 0]])


def test_no_point_inside_the_roi_is_a_clear_error():
    corners, _, _, _ = rectangle(0)
    pts = np.random.default_rng(0).uniform(0, 1, (100, 3)) + [500, 500, 0]
    with pytest.raises(InputError, match="no scan point lies inside") as info:
        crop_to_corners(pts, corners)
    assert info.value.field == "corners"


def test_corners_in_metres_against_a_scan_in_mm_find_nothing():
    corners, _, _, _ = rectangle(0, origin=(0, 0))
    pts = np.column_stack(
        [
            np.random.default_rng(1).uniform(0, 8, 500),
            np.random.default_rng(2).uniform(0, 40, 500),
            np.zeros(500),
        ]
    )
    with pytest.raises(InputError, match="in mm"):
        crop_to_corners(pts + [100, 100, 0], corners / 1000.0)


def test_statistical_outlier_removal_drops_a_spike_and_keeps_order():
    rng = np.random.default_rng(0)
    pts = np.column_stack(
        [rng.uniform(0, 8, 3000), rng.uniform(0, 40, 3000), rng.normal(0, 0.005, 3000)]
    )
    spiky = np.vstack([pts[:1500], [[4.0, 20.0, 5.0]], pts[1500:]])
    kept = remove_statistical_outliers(spiky, neighbours=20, std_ratio=3.0)
    assert not np.any(kept[:, 2] > 1.0)
    assert len(kept) >= 2900
    assert np.all(np.diff(np.flatnonzero(np.isin(spiky[:, 0], kept[:, 0]))) > 0)
    with pytest.raises(InputError, match="outlier_neighbours"):
        remove_statistical_outliers(pts, neighbours=1)


def test_voxel_down_sampling_reduces_density():
    x, y = np.meshgrid(np.linspace(0, 8, 81), np.linspace(0, 40, 401))
    pts = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    down = voxel_down_sample(pts, 1.0)
    assert 300 <= len(down) <= 400  # about 8 x 40 voxels
    assert np.allclose(down[:, 2], 0.0)
    with pytest.raises(InputError, match="voxel_size"):
        voxel_down_sample(pts, -1)


def test_one_corner_frame_for_roi_and_calibration_with_its_tolerance():
    """ROI and calibration frame share corner_frame: same axes; the collinearity tolerance
    is the callers' parameter (calibration refuses 1e-3, the ROI only no area at all)."""
    from calibration.frame import workpiece_frame
    from lfd_deburr.metrology.preprocess import corner_frame

    corners, along, across, _ = rectangle(25)
    roi = RegionOfInterest.from_corners(corners)
    frame = workpiece_frame(corners)
    np.testing.assert_allclose(
        frame.rotation, np.column_stack([across, along, [0, 0, 1]]), atol=1e-12
    )
    np.testing.assert_allclose(
        np.column_stack([roi.across, roi.along, roi.normal]), frame.rotation, atol=1e-12
    )
    thin = np.array([[0.02, 0.0, 0.0], [0.0, 40.0, 0.0], [0.02, 40.0, 0.0], [0.0, 0.0, 0.0]])
    with pytest.raises(InputError, match="collinear"):
        corner_frame(thin)  # 0.02 mm across 40 mm: below the default ratio 1e-3
    with pytest.raises(InputError, match="collinear"):
        workpiece_frame(thin)
    np.testing.assert_allclose(corner_frame(thin, collinear_ratio=1e-9).along, [0, 1, 0], atol=1e-3)
    assert RegionOfInterest.from_corners(thin).width == pytest.approx(0.02)
    with pytest.raises(InputError, match="outward side"):
        corner_frame(corners, outward=(1.0, 0.0, 0.0))  # in the plane z = 0
