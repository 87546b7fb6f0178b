"""``lfd-deburr calibrate ft|tool|frame`` on CSV files written here."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from calibration.ft import STANDARD_GRAVITY
from calibration.profile import default_profile, load_profile, save_profile
from calibration.tool import tilt_rotation
from lfd_app.cli import app

runner = CliRunner()


def _write_csv(path, header, rows):
    lines = [",".join(header)] + [",".join(str(v) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def _ft_rows(rotation_columns: bool):
    rotations = Rotation.random(8, random_state=3).as_matrix()
    bias = np.array([0.4, -0.3, 1.2, 0.02, 0.01, -0.03])
    mass, com = 2.2, np.array([1.0, 2.0, 95.0])
    down = -rotations[:, 2, :]
    weight = mass * STANDARD_GRAVITY * down
    wrench = np.hstack([bias[:3] + weight, bias[3:] + np.cross(com / 1000.0, weight)])
    if rotation_columns:
        header = ["fx", "fy", "fz", "tx", "ty", "tz"] + [f"r{i}{j}" for i in "123" for j in "123"]
        rows = np.hstack([wrench, rotations.reshape(8, 9)])
    else:
        header = ["gx", "gy", "gz", "fx", "fy", "fz", "tx", "ty", "tz"]  # any column order
        rows = np.hstack([down, wrench])
    return header, rows.tolist(), (bias, mass, com)


def _run(*args):
    return runner.invoke(app, ["calibrate", *map(str, args)])


@pytest.mark.parametrize("rotation_columns", [False, True])
def test_ft_writes_bias_mass_and_com(tmp_path, rotation_columns):
    header, rows, (bias, mass, com) = _ft_rows(rotation_columns)
    csv = _write_csv(tmp_path / "ft.csv", header, rows)
    out = tmp_path / "cell.toml"
    result = _run("ft", csv, "--out", out)
    assert result.exit_code == 0, result.output
    assert "torque residual RMS" in result.output and "tool mass" in result.output
    profile = load_profile(out)
    np.testing.assert_allclose(profile.ft_sensor.bias, bias, atol=1e-9)
    assert profile.ft_sensor.tool_mass == pytest.approx(mass)
    np.testing.assert_allclose(profile.ft_sensor.tool_com, com, atol=1e-6)


def test_tool_keeps_the_rest_of_the_base_profile(tmp_path):
    base = save_profile(
        default_profile().updated(cell_name="cell-7", force_limit=33.0), tmp_path / "base.toml"
    )
    v = np.array([-12.0, -4.0, 4.0, 12.0])
    origins = np.array([0.0, 0.0]) - tilt_rotation(v) @ np.array([1.5, -110.0])
    csv = _write_csv(tmp_path / "tool.csv", ["x", "z", "v"], np.column_stack([origins, v]).tolist())
    out = tmp_path / "cell.toml"
    result = _run("tool", csv, "--out", out, "--base", base)
    assert result.exit_code == 0, result.output
    assert "residual RMS" in result.output
    profile = load_profile(out)
    assert (profile.d_x, profile.d_z) == pytest.approx((1.5, -110.0), abs=1e-9)
    assert profile.cell_name == "cell-7" and profile.force_limit == 33.0


def test_frame_with_named_rows_in_any_order(tmp_path):
    rotation = Rotation.from_euler("z", 30.0, degrees=True).as_matrix()
    points = np.array([[4.0, 20.0, 0.0], [0.0, 40.0, 0.0], [-4.0, 20.0, 0.0], [0.0, 0.0, 0.0]])
    measured = points @ rotation.T + [10.0, 20.0, 30.0]
    order = [3, 0, 2, 1]
    rows = [[f"r{i + 1}", *measured[i]] for i in order]
    csv = _write_csv(tmp_path / "corners.csv", ["name", "x", "y", "z"], rows)
    out = tmp_path / "cell.toml"
    result = _run("frame", csv, "--out", out)
    assert result.exit_code == 0, result.output
    assert "planarity RMS" in result.output
    transform = load_profile(out).scanner_transform()
    mapped = measured @ transform[:3, :3].T + transform[:3, 3]
    np.testing.assert_allclose(mapped, points, atol=1e-9)


@pytest.mark.parametrize(
    "command, header, rows, words",
    [
        ("ft", ["fx", "fy", "fz"], [[1, 2, 3]], "missing column(s) tx, ty, tz"),
        ("ft", ["fx", "fy", "fz", "tx", "ty", "tz"], [[1, 2, 3, 4, 5, 6]], "gx,gy,gz"),
        (
            "ft",
            ["fx", "fy", "fz", "tx", "ty", "tz", "gx", "gy", "gz"],
            [[0, 0, -9.8, 0, 0, 0, 0, 0, -1]] * 5,
            "the same direction",
        ),
        ("tool", ["x", "z", "v"], [[0, 0, 5], [1, 0, 5]], "all 2 poses are at v = 5"),
        ("tool", ["x", "z", "v"], [[0, 0, 5], [1, "nan", 6]], "in.csv:row 3:z"),
        ("tool", ["x", "z", "v"], [[0, 0, 5], [1, "abc", 6]], "not a number"),
        ("frame", ["x", "y", "z"], [[0, 0, 0], [0, 1, 0], [0, 2, 0], [0, 3, 0]], "collinear"),
        ("frame", ["x", "y", "z"], [[0, 0, 0], [0, 1, 0], [1, 2, 0]], "exactly 4 rows"),
        (
            "frame",
            ["name", "x", "y", "z"],
            [["r1", 0, 0, 0], ["r1", 0, 1, 0], ["r3", 1, 2, 0], ["r4", 1, 0, 0]],
            "r1, r2, r3, r4 once",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(tmp_path, command, header, rows, words):
    csv = _write_csv(tmp_path / "in.csv", header, rows)
    out = tmp_path / "out.toml"
    result = _run(command, csv, "--out", out)
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    error_lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(error_lines) == 1 and words in error_lines[0], result.output
    assert not out.exists()


def test_missing_files_and_bad_base(tmp_path):
    result = _run("tool", tmp_path / "nope.csv", "--out", tmp_path / "o.toml")
    assert result.exit_code == 2 and "nope.csv: missing: no such file" in result.output
    csv = _write_csv(tmp_path / "t.csv", ["x", "z", "v"], [[0, 0, 0], [1, 0, 10]])
    bad_base = tmp_path / "base.toml"
    bad_base.write_text("schema_version = 1\nforce_limit = 0\n")
    result = _run("tool", csv, "--out", tmp_path / "o.toml", "--base", bad_base)
    assert result.exit_code == 2 and "base.toml:force_limit" in result.output
    empty = tmp_path / "empty.csv"
    empty.write_text("# only a comment\n")
    result = _run("frame", empty, "--out", tmp_path / "o.toml")
    assert result.exit_code == 2 and "is empty" in result.output


def test_help_documents_the_columns():
    for command, words in (("ft", "gx, gy, gz"), ("tool", "optional point"), ("frame", "r4 → r2")):
        result = _run(command, "--help")
        assert result.exit_code == 0
        assert words in " ".join(result.output.split())
