"""Workpiece frame from r1..r4: exact recovery of random rigid frames, noise, degeneracy.

Tolerances: with 0.01 mm noise on the four points of a 40 × 8 mm surface, the axes are
recovered within 0.3° and the origin within 0.05 mm; noise-free within 1e-9.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibration.frame import apply_transform, rigid_transform, workpiece_frame
from calibration.profile import default_profile
from lfd_deburr.errors import InputError

# r1..r4 in the process frame, one point on each edge of a 40 mm × 8 mm surface: the scan
# runs r4 → r2 along y; r1 and r3 bound the scan lines across x (thesis 6.1.1).
EDGE_POINTS = np.array([[4.0, 20.0, 0.0], [0.0, 40.0, 0.0], [-4.0, 20.0, 0.0], [0.0, 0.0, 0.0]])
# The same surface described by corners, r4 → r2 along one long edge.
CORNERS = np.array([[4.0, 0.0, 0.0], [-4.0, 40.0, 0.0], [4.0, 40.0, 0.0], [-4.0, 0.0, 0.0]])


def _measured(local, rotation, origin):
    """Process-frame points seen in a measuring frame where the process frame is (R, o)."""
    return local @ rotation.T + origin


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def test_identity_layout():
    frame = workpiece_frame(EDGE_POINTS)
    np.testing.assert_allclose(frame.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frame.origin, 0.0, atol=1e-12)
    np.testing.assert_allclose(frame.corners_process, EDGE_POINTS, atol=1e-12)
    assert frame.planarity_rms < 1e-12
    # x = y × z: right-handed.
    assert np.linalg.det(frame.rotation) == pytest.approx(1.0)


def test_outward_rule_flips_the_normal_and_keeps_right_handedness():
    frame = workpiece_frame(EDGE_POINTS, outward=(0.0, 0.0, -1.0))
    np.testing.assert_allclose(frame.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(frame.rotation[:, 1], [0.0, 1.0, 0.0], atol=1e-12)  # still r4 → r2
    np.testing.assert_allclose(frame.rotation[:, 0], [-1.0, 0.0, 0.0], atol=1e-12)
    assert np.linalg.det(frame.rotation) == pytest.approx(1.0)


def test_origin_rules():
    rotation = Rotation.from_euler("xyz", [5.0, -3.0, 40.0], degrees=True).as_matrix()
    origin = np.array([310.0, -42.0, 18.0])
    local = CORNERS + [1.0, 0.0, 0.0]  # centroid at x = 1 mm, r4 at y = 0
    measured = _measured(local, rotation, origin)
    start = workpiece_frame(measured, origin="scan_start")
    np.testing.assert_allclose(start.origin, origin + rotation @ [1.0, 0.0, 0.0], atol=1e-9)
    centroid = workpiece_frame(measured, origin="centroid")
    np.testing.assert_allclose(centroid.origin, origin + rotation @ [1.0, 20.0, 0.0], atol=1e-9)
    r4 = workpiece_frame(measured, origin="r4")
    np.testing.assert_allclose(r4.origin, measured[3], atol=1e-9)
    with pytest.raises(InputError) as info:
        workpiece_frame(measured, origin="middle")
    assert info.value.field == "origin"


def test_noisy_points_recover_the_frame():
    rotation = Rotation.from_euler("xyz", [8.0, 4.0, -65.0], degrees=True).as_matrix()
    origin = np.array([-120.0, 250.0, 35.0])
    noisy = _measured(EDGE_POINTS, rotation, origin)
    noisy += np.random.default_rng(5).normal(0.0, 0.01, noisy.shape)
    frame = workpiece_frame(noisy, outward=rotation[:, 2])
    for k in range(3):
        assert _angle_deg(frame.rotation[:, k], rotation[:, k]) < 0.3
    np.testing.assert_allclose(frame.origin, origin, atol=0.05)
    assert frame.planarity_rms < 0.03


def test_planarity_residual_of_a_raised_corner():
    warped = EDGE_POINTS.copy()
    warped[1, 2] = 0.2  # r2 is 0.2 mm high: the best plane leaves ≈ ±0.05 mm at each point
    frame = workpiece_frame(warped)
    # Orthogonal (not vertical) distances to the total-least-squares plane: ≈, not =.
    np.testing.assert_allclose(np.abs(frame.planarity_residuals), 0.05, atol=1e-5)
    assert frame.planarity_rms == pytest.approx(0.05, abs=1e-5)


def test_transform_maps_scans_and_fits_the_profile():
    rotation = Rotation.from_euler("zyx", [20.0, 2.0, -1.0], degrees=True).as_matrix()
    origin = np.array([5.0, 6.0, 7.0])
    frame = workpiece_frame(_measured(EDGE_POINTS, rotation, origin))
    scan_local = np.random.default_rng(0).uniform(-10.0, 10.0, (100, 3))
    mapped = apply_transform(frame.transform, _measured(scan_local, rotation, origin))
    np.testing.assert_allclose(mapped, scan_local, atol=1e-9)
    assert apply_transform(frame.transform, origin).shape == (3,)
    profile = default_profile().updated(scanner={"to_workpiece": frame.transform.tolist()})
    np.testing.assert_allclose(profile.scanner_transform(), frame.transform)
    np.testing.assert_allclose(rigid_transform(np.eye(3), [1.0, 2.0, 3.0])[:3, 3], [-1, -2, -3])


def test_degenerate_points_are_refused():
    collinear = np.array([[0.0, 0.0, 0.0], [0.0, 40.0, 0.0], [0.0, 20.0, 0.0], [0.0, 10.0, 0.0]])
    with pytest.raises(InputError, match="collinear") as info:
        workpiece_frame(collinear)
    assert info.value.field == "corners"
    nearly = collinear + [[1e-5, 0, 0], [0, 0, 0], [-1e-5, 0, 0], [0, 0, 0]]
    with pytest.raises(InputError, match="collinear"):
        workpiece_frame(nearly)
    coincident = EDGE_POINTS.copy()
    coincident[2] = coincident[0]
    with pytest.raises(InputError, match="coincides with r1") as info:
        workpiece_frame(coincident)
    assert info.value.field == "r3"
    with pytest.raises(InputError, match="cannot tell the outward side"):
        workpiece_frame(EDGE_POINTS, outward=(1.0, 0.0, 0.0))
    with pytest.raises(InputError, match=r"\(4, 3\)"):
        workpiece_frame(EDGE_POINTS[:3])
    bad = EDGE_POINTS.copy()
    bad[1, 0] = np.nan
    with pytest.raises(InputError) as info:
        workpiece_frame(bad)
    assert info.value.field == "corners[1, 0]"


@settings(max_examples=60, deadline=None)
@given(
    quaternion=st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: np.linalg.norm(q) > 0.1
    ),
    origin=st.lists(st.floats(-1000.0, 1000.0), min_size=3, max_size=3),
    length=st.floats(5.0, 200.0),
    width=st.floats(2.0, 100.0),
    layout=st.sampled_from(["edges", "corners"]),
)
def test_property_random_rigid_frame_is_recovered(quaternion, origin, length, width, layout):
    rotation = Rotation.from_quat(quaternion).as_matrix()
    origin = np.array(origin)
    scale = np.array([width / 8.0, length / 40.0, 1.0])
    local = (EDGE_POINTS if layout == "edges" else CORNERS) * scale
    measured = _measured(local, rotation, origin)
    # The outward side as the user would state it: roughly the true normal.
    frame = workpiece_frame(measured, outward=rotation[:, 2] + 0.3 * rotation[:, 0])
    np.testing.assert_allclose(frame.rotation, rotation, atol=1e-9)
    np.testing.assert_allclose(frame.origin, origin, atol=1e-9 * (1 + np.abs(origin).max()))
    np.testing.assert_allclose(frame.corners_process, local, atol=1e-8)
