"""Scanner geometry and noise, PLY/CSV files, dataset folders and the simulate command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.metrology import write_scan
from lfd_deburr.sim import SimConfig, plane_form_error, run_pass, scan_surface, straight
from lfd_deburr.sim.dataset import STANDARD_SET, write_deflection_dataset


def _tilted(angle_deg, offset):
    return lambda x, y: offset + x * math.tan(math.radians(angle_deg)) + 0.0 * y


def test_scan_grid_and_exact_form_error_without_noise():
    scan = scan_surface(
        _tilted(0.3, 0.05),
        length=10.0,
        width=8.0,
        line_spacing=0.5,
        point_spacing=0.1,
        roughness=0.0,
        noise=0.0,
    )
    assert scan.lines().shape == (21, 81, 3)
    np.testing.assert_allclose(scan.line_y, np.arange(0, 10.01, 0.5))
    np.testing.assert_allclose(np.diff(scan.lines()[0, :, 0]), 0.1)
    err = plane_form_error(scan)
    assert err["linear_mean"] == pytest.approx(0.05)
    assert err["angle_mean"] == pytest.approx(0.3)
    assert err["angle_std"] == pytest.approx(0.0, abs=1e-9)


def test_roughness_and_noise_add_in_quadrature():
    scan = scan_surface(
        _tilted(0.0, 0.0),
        length=40.0,
        width=8.0,
        roughness=0.008,
        noise=0.006,
        rng=np.random.default_rng(1),
    )
    assert scan.points[:, 2].std() == pytest.approx(0.010, rel=0.03)


def test_ply_and_csv_round_trip(tmp_path):
    import open3d as o3d

    scan = scan_surface(_tilted(0.2, 0.07), 4.0, 8.0, rng=np.random.default_rng(2))
    ply = write_scan(tmp_path / "scan.ply", scan.points)  # the one scan writer
    back = np.asarray(o3d.io.read_point_cloud(str(ply)).points)
    np.testing.assert_allclose(back, scan.points)
    csv = write_scan(tmp_path / "scan.csv", scan.points)
    assert csv.read_text().splitlines()[0] == "x,y,z"
    np.testing.assert_allclose(np.loadtxt(csv, delimiter=",", skiprows=1), scan.points, atol=1e-6)


def test_dataset_folder_follows_the_manifest_format(tmp_path):
    cfg = SimConfig()
    result = run_pass(straight(0.45, length=4.0), None, cfg, seed=9, pre_scan=True)
    folder = write_deflection_dataset(result, tmp_path / "ds", "straight-test", log_every=5)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["format"] == "lfd-deburr/dataset@1"
    assert manifest["kind"] == "deflection"
    assert manifest["name"] == "straight-test"
    assert manifest["units"] == {"length": "mm", "angle": "deg", "force": "N", "time": "s"}
    assert manifest["process"]["feed_mm_s"] == 0.5
    assert manifest["process"]["set_depth_mm"] == 0.45
    assert {"spindle_rpm", "tool", "material"} <= set(manifest["process"])
    assert manifest["forces"] == "forces.csv" and manifest["scan"] == "scan.ply"
    assert manifest["scan_direction"] == [0, 1, 0]
    assert manifest["reference"] == {"type": "plane", "z": 0.0}
    sim = manifest["simulator"]
    assert sim["seed"] == 9 and sim["config"] == cfg.to_dict() and sim["log_every"] == 5
    assert sim["profile"]["name"] == "straight" and sim["policy"]["name"] == "none"
    assert (folder / manifest["pre_scan"]).exists()
    lines = (folder / "forces.csv").read_text().splitlines()
    assert lines[0] == "t,y,fn,ft,dz,dv,dx"
    table = np.loadtxt(folder / "forces.csv", delimiter=",", skiprows=1)
    assert table.shape == (math.ceil(len(result.log) / 5), 7)
    np.testing.assert_allclose(table[:, 2], result.log.fn[::5], rtol=1e-6, atol=1e-6)


def test_simulate_command_writes_a_dataset(tmp_path):
    out = tmp_path / "pid-run"
    res = CliRunner().invoke(
        app,
        [
            "simulate",
            "--profile",
            "sinusoidal",
            "--length",
            "4",
            "--policy",
            "pid",
            "--policy-param",
            "force_ref=20",
            "--param",
            "n_x=41",
            "--seed",
            "3",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["name"] == "pid-run"
    assert manifest["simulator"]["policy"]["name"] == "pid"
    assert manifest["simulator"]["policy"]["force_ref"] == 20
    assert manifest["simulator"]["config"]["n_x"] == 41
    assert (out / "scan.ply").stat().st_size > 0


def test_simulate_command_names_a_bad_parameter(tmp_path):
    res = CliRunner().invoke(
        app, ["simulate", "--param", "stiffness=-5", "--out", str(tmp_path / "x")]
    )
    assert res.exit_code == 2
    assert "stiffness" in res.output
    res = CliRunner().invoke(app, ["simulate", "--width", "0", "--out", str(tmp_path / "y")])
    assert res.exit_code == 2 and "width" in res.output
    assert not (tmp_path / "x").exists()


def test_calibration_set_writes_every_standard_run(tmp_path):
    res = CliRunner().invoke(
        app,
        [
            "simulate",
            "--calibration-set",
            "--log-every",
            "50",
            "--param",
            "scan_line_spacing=2",
            "--out",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 0, res.output
    for name in STANDARD_SET:
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        assert manifest["name"] == name
    ramp = np.loadtxt(tmp_path / "ramp-450" / "forces.csv", delimiter=",", skiprows=1)
    assert ramp[:, 2].max() > 25.0  # covers the force of a compensated 450 µm pass
