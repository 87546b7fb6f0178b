"""F/T bias and tool gravity: recovery from noisy synthetic readings, degenerate inputs.

Tolerances (12 random orientations, noise σ = 0.05 N on forces and 0.002 N·m on torques,
a 1.8 kg tool with its centre of mass 80 mm out): force bias 0.1 N, torque bias
0.005 N·m, mass 0.01 kg, centre of mass 1 mm, each several standard errors of the fit.
Noise-free inputs must be recovered to 1e-6 relative.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibration.ft import (
    STANDARD_GRAVITY,
    FTParams,
    compensate,
    gravity_directions,
    identify_ft,
    process_forces_from_raw,
    to_process_forces,
)
from calibration.profile import default_profile
from lfd_deburr.errors import InputError

BIAS = np.array([1.5, -2.0, 3.0, 0.10, -0.05, 0.02])
MASS = 1.8
COM = np.array([5.0, -3.0, 80.0])


def _readings(rotations, bias=BIAS, mass=MASS, com=COM, noise=(0.0, 0.0), seed=0, contact=None):
    """Raw sensor readings for sensor-to-world rotations (N, 3, 3), world +z up."""
    down = -rotations[:, 2, :]
    weight = mass * STANDARD_GRAVITY * down
    wrench = np.hstack([bias[:3] + weight, bias[3:] + np.cross(com / 1000.0, weight)])
    if contact is not None:
        wrench = wrench + contact
    rng = np.random.default_rng(seed)
    wrench[:, :3] += rng.normal(0.0, noise[0], (len(rotations), 3))
    wrench[:, 3:] += rng.normal(0.0, noise[1], (len(rotations), 3))
    return wrench


def _about(axis, degrees):
    """Rotations about one axis by each of ``degrees``."""
    return Rotation.from_euler(axis, np.asarray(degrees, dtype=float)[:, None], degrees=True)


def _random_rotations(n, seed=1):
    return Rotation.random(n, random_state=seed).as_matrix()


def test_noisy_readings_recover_bias_mass_and_com():
    rotations = _random_rotations(12)
    wrench = _readings(rotations, noise=(0.05, 0.002))
    fit = identify_ft(wrench, rotations)
    np.testing.assert_allclose(fit.params.bias[:3], BIAS[:3], atol=0.1)
    np.testing.assert_allclose(fit.params.bias[3:], BIAS[3:], atol=0.005)
    assert abs(fit.params.mass - MASS) < 0.01
    np.testing.assert_allclose(fit.params.com, COM, atol=1.0)
    # The residuals are the noise: RMS near the σ used.
    assert 0.02 < fit.force_rms < 0.08
    assert 0.0008 < fit.torque_rms < 0.003
    assert fit.force_residuals.shape == fit.torque_residuals.shape == (12, 3)
    assert 0 < fit.mass_std_error < 0.005
    assert np.all(fit.com_std_error < 0.5)


def test_three_classic_orientations_suffice_and_directions_equal_rotations():
    # Tool down, tilted 90° about x, tilted 90° about y: the usual minimal procedure.
    rotations = _about("x", [0.0, 90.0, 0.0]) * _about("y", [0.0, 0.0, 90.0])
    rotations = rotations.as_matrix()
    wrench = _readings(rotations)
    by_rotation = identify_ft(wrench, rotations)
    by_direction = identify_ft(wrench, -rotations[:, 2, :] * 3.0)  # any length
    for fit in (by_rotation, by_direction):
        np.testing.assert_allclose(fit.params.bias, BIAS, atol=1e-9)
        assert fit.params.mass == pytest.approx(MASS, rel=1e-9)
        np.testing.assert_allclose(fit.params.com, COM, atol=1e-6)
    assert by_rotation.force_rms < 1e-9


def test_large_tilts_about_one_axis_suffice():
    # Gravity directions on one great circle are not on one line: with the bias unknown,
    # only differences of directions matter, and these span a plane, which is enough.
    rotations = _about("x", [0.0, 45.0, 90.0, 135.0]).as_matrix()
    fit = identify_ft(_readings(rotations), rotations)
    np.testing.assert_allclose(fit.params.com, COM, atol=1e-6)


def test_compensate_recovers_the_contact_wrench():
    rotations = _random_rotations(8, seed=3)
    params = identify_ft(_readings(rotations), rotations).params
    contact = np.random.default_rng(4).normal(0.0, 10.0, (8, 6))
    raw = _readings(rotations, contact=contact)
    np.testing.assert_allclose(compensate(raw, rotations, params), contact, atol=1e-9)
    # One reading at a time, orientation as a rotation or as a gravity direction.
    np.testing.assert_allclose(compensate(raw[2], rotations[2], params), contact[2], atol=1e-9)
    np.testing.assert_allclose(
        compensate(raw[2], -rotations[2, 2, :], params), contact[2], atol=1e-9
    )


def test_to_process_forces_signs():
    # Sensor axes = process axes. Pressing into the material: the material pushes the tool
    # up (+z), fn > 0. Cutting while feeding along +y: the material resists the tool (−y
    # on the tool), so the tool pushes the workpiece along +y: ft > 0.
    assert to_process_forces([0.0, -7.0, 20.0, 0.0, 0.0, 0.0], np.eye(3)) == (20.0, 7.0)
    # A sensor mounted upside down about x: sensor z = process −z, sensor y = process −y.
    flipped = Rotation.from_euler("x", 180.0, degrees=True).as_matrix()
    fn, ft = to_process_forces([0.0, 7.0, -20.0], flipped)
    assert (fn, ft) == pytest.approx((20.0, 7.0))
    # Batches keep their shape.
    fn, ft = to_process_forces(np.tile([0.0, -7.0, 20.0, 0, 0, 0], (5, 1)), np.eye(3))
    assert fn.shape == ft.shape == (5,)


def test_process_forces_from_raw_with_a_profile():
    rotation_to_process = Rotation.from_euler("z", 30.0, degrees=True).as_matrix()
    profile = default_profile().updated(
        ft_sensor={
            "rotation_to_process": rotation_to_process.tolist(),
            "bias": BIAS.tolist(),
            "tool_mass": MASS,
            "tool_com": COM.tolist(),
        }
    )
    # Contact on the tool in the process frame: fn = 20 N up, ft = 7 N (tool on workpiece).
    contact_process = np.array([0.0, -7.0, 20.0])
    contact_sensor = rotation_to_process.T @ contact_process
    orientation = _random_rotations(1, seed=9)
    raw = _readings(orientation, contact=np.concatenate([contact_sensor, np.zeros(3)]))[0]
    fn, ft = process_forces_from_raw(raw, orientation[0], profile)
    assert (fn, ft) == pytest.approx((20.0, 7.0), abs=1e-9)


@pytest.mark.parametrize(
    "rotations, words",
    [
        (np.repeat(_random_rotations(1), 6, axis=0), "the same direction"),
        (
            _about("x", [0.0, 180.0, 0.0, 180.0]).as_matrix(),
            "a single line",
        ),
        (
            _about("x", [0.0, 1.0, 2.0, 0.5]).as_matrix(),  # within 2°: too close to tell
            "the same direction",
        ),
    ],
)
def test_degenerate_orientations_say_what_is_missing(rotations, words):
    with pytest.raises(InputError) as info:
        identify_ft(_readings(rotations), rotations)
    assert info.value.field == "orientation"
    assert ">= 3 orientations" in info.value.message and words in info.value.message


def test_too_few_readings_nan_and_bad_shapes():
    rotations = _random_rotations(2)
    with pytest.raises(InputError, match="got 2") as info:
        identify_ft(_readings(rotations), rotations)
    assert info.value.field == "readings"

    rotations = _random_rotations(5)
    wrench = _readings(rotations)
    wrench[3, 4] = np.nan
    with pytest.raises(InputError) as info:
        identify_ft(wrench, rotations)
    assert info.value.field == "wrench[3, 4]"

    with pytest.raises(InputError, match=r"\(N, 6\)"):
        identify_ft(np.zeros((5, 3)), rotations)
    with pytest.raises(InputError, match="one orientation per reading"):
        identify_ft(_readings(rotations), rotations[:4])
    scaled = rotations.copy()
    scaled[1] *= 2.0
    with pytest.raises(InputError, match="not a rotation") as info:
        identify_ft(_readings(rotations), scaled)
    assert info.value.field == "orientation[1]"
    with pytest.raises(InputError, match="zero vector"):
        gravity_directions(np.zeros(3))


def test_flipped_sign_convention_is_an_error_not_a_negative_mass():
    rotations = _random_rotations(6)
    with pytest.raises(InputError, match="mass is -1.8"):
        identify_ft(-_readings(rotations, bias=np.zeros(6)), rotations)


def test_compensate_checks_its_inputs():
    params = FTParams(bias=np.zeros(6), mass=1.0, com=np.zeros(3))
    with pytest.raises(InputError, match="orientations for 3"):
        compensate(np.zeros((3, 6)), np.tile([0.0, 0.0, -1.0], (2, 1)), params)
    with pytest.raises(InputError) as info:
        compensate([0, 0, np.inf, 0, 0, 0], np.eye(3), params)
    assert info.value.field == "wrench[2]"
    with pytest.raises(InputError, match="FTParams or a CalibrationProfile"):
        compensate(np.zeros(6), np.eye(3), {"mass": 1.0})


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    mass=st.floats(0.05, 20.0),
    n=st.integers(3, 15),
)
def test_property_noise_free_readings_are_recovered_exactly(seed, mass, n):
    rng = np.random.default_rng(seed)
    bias = rng.normal(0.0, [5, 5, 5, 0.5, 0.5, 0.5])
    com = rng.normal(0.0, 100.0, 3)
    rotations = Rotation.random(n, random_state=seed).as_matrix()
    down = -rotations[:, 2, :]
    # Random orientations can be nearly degenerate; then the fit must refuse, not guess.
    try:
        fit = identify_ft(_readings(rotations, bias=bias, mass=mass, com=com), down)
    except InputError as error:
        assert error.field == "orientation"
        return
    np.testing.assert_allclose(fit.params.bias, bias, atol=1e-6 * (1 + mass))
    assert fit.params.mass == pytest.approx(mass, rel=1e-6)
    np.testing.assert_allclose(fit.params.com, com, atol=1e-4)
