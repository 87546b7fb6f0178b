"""Calibration profile: validation naming file + key, TOML round trip, content hash."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.profile import (
    DEFAULT_PROFILE_PATH,
    CalibrationProfile,
    default_profile,
    load_profile,
    profile_from_dict,
    save_profile,
)
from lfd_deburr.errors import InputError


def _calibrated() -> CalibrationProfile:
    rotation = Rotation.from_euler("xyz", [12.0, -7.0, 33.0], degrees=True).as_matrix()
    transform = np.eye(4)
    transform[:3, :3] = rotation.T
    transform[:3, 3] = [-101.25, 3.5, -0.125]
    return default_profile().updated(
        cell_name="hexapod-1",
        notes="synthetic",
        force_limit=35.0,
        tool_offset={"dx": 1.25, "dz": -118.4},
        ft_sensor={
            "rotation_to_process": rotation.tolist(),
            "bias": [0.5, -1.25, 2.0, 0.01, -0.02, 0.003],
            "tool_mass": 1.85,
            "tool_com": [0.4, -1.1, 62.0],
        },
        scanner={"to_workpiece": transform.tolist(), "line_spacing": 0.05},
    )


def test_default_toml_is_the_default_profile():
    profile = load_profile(DEFAULT_PROFILE_PATH)
    assert profile == default_profile()
    assert profile.d_x == 0.0 and profile.d_z == 0.0
    assert profile.force_limit == 40.0
    np.testing.assert_array_equal(profile.sensor_rotation(), np.eye(3))
    np.testing.assert_array_equal(profile.scanner_transform(), np.eye(4))
    assert profile.ft_sensor.bias == (0.0,) * 6


def test_toml_round_trip_is_exact(tmp_path):
    profile = _calibrated()
    path = save_profile(profile, tmp_path / "cell.toml")
    loaded = load_profile(path)
    assert loaded == profile
    assert loaded.content_hash() == profile.content_hash()
    # Written files name their hash, so a reader can check which profile a session used.
    assert profile.content_hash() in path.read_text()


def test_save_leaves_no_temporary_files(tmp_path):
    save_profile(_calibrated(), tmp_path / "cell.toml")
    save_profile(default_profile(), tmp_path / "cell.toml")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cell.toml"]
    assert load_profile(tmp_path / "cell.toml") == default_profile()


def test_hash_changes_with_any_value():
    base = _calibrated()
    h = base.content_hash()
    assert h.startswith("sha256:") and len(h) == len("sha256:") + 64
    assert base.updated(tool_offset={"dz": -118.41}).content_hash() != h
    assert base.updated(force_limit=35.000001).content_hash() != h
    assert base.updated(cell_name="hexapod-2").content_hash() != h
    assert base.updated(scanner={"line_spacing": 0.06}).content_hash() != h


def test_hash_ignores_formatting(tmp_path):
    neat = tmp_path / "neat.toml"
    messy = tmp_path / "messy.toml"
    neat.write_text(
        'schema_version = 1\ncell_name = "c"\nforce_limit = 40.0\n'
        "[tool_offset]\ndx = 1.5\ndz = 0.0\n"
    )
    # Other key order, comments, ints for floats, -0.0, inline table, whitespace.
    messy.write_text(
        "# a comment\n\n"
        "tool_offset = { dz = -0.0, dx = 1.50 }   # mm\n"
        "force_limit=40\n"
        'cell_name = "c"\n'
        "schema_version = 1\n"
    )
    a, b = load_profile(neat), load_profile(messy)
    assert a == b
    assert a.content_hash() == b.content_hash()


@pytest.mark.parametrize(
    "text, key, words",
    [
        ("[tool_offset]\ndx = nan\n", "tool_offset.dx", "finite"),
        ("force_limit = -1.0\n", "force_limit", "greater than 0"),
        ("[tool_offset]\nd_x = 1.0\n", "tool_offset.d_x", "not permitted"),
        ("[ft_sensor]\ntool_mass = -0.5\n", "ft_sensor.tool_mass", "greater than or equal"),
        ("[ft_sensor]\nbias = [0.0, 0.0, 0.0]\n", "ft_sensor.bias", "must have 6 values"),
        (
            "[ft_sensor]\nrotation_to_process = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]]\n",
            "ft_sensor.rotation_to_process",
            "orthonormal",
        ),
        (  # huge entries: refused by magnitude, before RᵀR could overflow
            "[ft_sensor]\nrotation_to_process = [[1e200, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n",
            "ft_sensor.rotation_to_process",
            "above 1",
        ),
        (
            "[ft_sensor]\nrotation_to_process = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]\n",
            "ft_sensor.rotation_to_process",
            "det = +1",
        ),
        (
            "[scanner]\nto_workpiece = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], "
            "[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]]\n",
            "scanner.to_workpiece",
            "last row",
        ),
        ("[scanner]\nline_spacing = 0\n", "scanner.line_spacing", "greater than 0"),
    ],
)
def test_validation_errors_name_file_and_key(tmp_path, text, key, words):
    path = tmp_path / "bad.toml"
    path.write_text("schema_version = 1\n" + text)
    with pytest.raises(InputError) as info:
        load_profile(path)
    assert info.value.field == f"{path}:{key}"
    assert words in info.value.message


def test_file_level_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_profile(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("schema_version = 1\n[tool_offset\n")
    with pytest.raises(InputError, match="not valid TOML.*line 2"):
        load_profile(broken)
    unversioned = tmp_path / "unversioned.toml"
    unversioned.write_text('cell_name = "x"\n')
    with pytest.raises(InputError) as info:
        load_profile(unversioned)
    assert info.value.field.endswith(":schema_version")
    future = tmp_path / "future.toml"
    future.write_text("schema_version = 2\n")
    with pytest.raises(InputError, match="reads schema_version 1"):
        load_profile(future)


def test_updated_merges_sections_and_validates():
    profile = _calibrated()
    moved = profile.updated(tool_offset={"dx": 2.0})
    assert (moved.d_x, moved.d_z) == (2.0, profile.d_z)
    assert profile.d_x == 1.25  # the original is unchanged (frozen model)
    with pytest.raises(InputError) as info:
        profile.updated(tool_offset={"dz": math.inf})
    assert info.value.field == "tool_offset.dz"


def test_profile_from_dict_for_request_bodies():
    profile = profile_from_dict({"schema_version": 1, "tool_offset": {"dx": 0.5, "dz": -3.0}})
    assert (profile.d_x, profile.d_z) == (0.5, -3.0)
    with pytest.raises(InputError) as info:
        profile_from_dict({"tool_offset": {"dx": "left"}}, source="upload")
    assert info.value.field == "upload:tool_offset.dx"
