"""``lfd-deburr report``: happy path, and bad input -> one-line error, exit 2, nothing written."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_app.report import parse_corners, parse_reference
from lfd_deburr.metrology import write_scan

runner = CliRunner()


def plane_scan(path, offset=0.05, angle=0.2, seed=0):
    rng = np.random.default_rng(seed)
    y = np.repeat(np.linspace(0, 40, 81), 41)
    x = np.tile(np.linspace(0, 8, 41), 81)
    z = offset + math.tan(math.radians(angle)) * x + rng.normal(0, 0.005, x.size)
    return write_scan(path, np.column_stack([x, y, z]))


@pytest.fixture
def scans(tmp_path):
    (tmp_path / "sgp").mkdir()
    a = plane_scan(tmp_path / "sgp" / "scan.ply", 0.07, 0.2, 1)
    b = plane_scan(tmp_path / "dmpl.csv", 0.01, 0.2, 2)
    return a, b


def run(*args):
    result = runner.invoke(app, ["report", *map(str, args)])
    return result.exit_code, result.stdout, result.stderr


def test_report_command_writes_the_report(tmp_path, scans):
    out = tmp_path / "out"
    code, stdout, _ = run(
        scans[0],
        "--label",
        f"DMP-L={scans[1]}",
        "--out",
        out,
        "--title",
        "Straight",
        "--bin-width",
        "1.0",
        "--corners",
        "8,0;0,40;8,40;0,0",
        "--outliers",
        "20,3.0",
        "--baseline",
        "sgp",
    )
    assert code == 0, stdout
    assert "report written to" in stdout
    doc = json.loads((out / "report.json").read_text())
    assert doc["table"]["labels"] == ["sgp", "DMP-L"]  # folder name for …/sgp/scan.ply
    assert doc["settings"]["bin_width"] == 1.0 and doc["settings"]["outlier_neighbours"] == 20
    mean = doc["table"]["rows"][0]["values"]
    assert mean == pytest.approx(
        [0.07 + math.tan(math.radians(0.2)) * 4, 0.01 + math.tan(math.radians(0.2)) * 4], abs=0.002
    )
    assert doc["table"]["rows"][0]["reduction_pct"][1] > 50


def test_mesh_reference_with_icp_flag_is_parsed():
    assert parse_reference("mesh:/a/b:c.stl", icp=True) == {
        "type": "mesh",
        "path": "/a/b:c.stl",
        "icp": True,
    }
    assert parse_reference("plane:z=0.1") == {"type": "plane", "z": 0.1}
    assert parse_reference("fit:ransac,region=0:2:0:40,threshold=0.01") == {
        "type": "fit",
        "method": "ransac",
        "region": [0, 2, 0, 40],
        "threshold": 0.01,
    }
    assert parse_corners("1,2;3,4,5;6,7;8,9")[1] == [3, 4, 5]


def _assert_clean_failure(tmp_path, code, stderr, needle, out):
    assert code == 2
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("error: ") and needle in lines[-1], stderr
    assert "Traceback" not in stderr
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_empty_cloud(tmp_path, scans):
    empty = tmp_path / "empty.csv"
    empty.write_text("x,y,z\n")
    out = tmp_path / "out"
    _assert_clean_failure(tmp_path, *run(scans[0], empty, "--out", out)[::2], "no points", out)


def test_all_points_outside_the_roi(tmp_path, scans):
    out = tmp_path / "out"
    code, _, err = run(scans[0], "--out", out, "--corners", "108,100;100,140;108,140;100,100")
    _assert_clean_failure(tmp_path, code, err, "inside the ROI", out)


def test_unreadable_file(tmp_path, scans):
    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"\x00garbage")
    out = tmp_path / "out"
    _assert_clean_failure(tmp_path, *run(scans[0], bad, "--out", out)[::2], "not a PLY file", out)


def test_mixed_units(tmp_path, scans):
    metres = tmp_path / "metres.npy"
    np.save(
        metres, np.column_stack([np.linspace(0, 0.008, 99), np.linspace(0, 0.04, 99), np.zeros(99)])
    )
    out = tmp_path / "out"
    _assert_clean_failure(
        tmp_path,
        *run(scans[0], metres, "--out", out, "--workers", "2")[::2],
        "looks like metres",
        out,
    )
    code, _, err = run(scans[0], "--out", out, "--units", "m")
    _assert_clean_failure(tmp_path, code, err, "only 'mm'", out)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--reference", "cone:r=1"], "plane:, fit: or mesh:"),
        (["--reference", "mesh:/no/such.stl"], "mesh file not found"),
        (["--corners", "1,2;3,4"], "needs 4 points"),
        (["--label", "novalue"], "NAME=SCAN"),
        (["--bin-width", "0"], "bin_width"),
        (["--workers", "0"], "workers"),
        (["--icp"], "--icp"),
        (["--baseline", "nope"], "--baseline: 'nope' is not the label"),
        (["--flatness", "best"], "--flatness: must be one of filtered, minimum_zone"),
        (["--flatness-cutoff", "0"], "--flatness-cutoff"),
        (["--flatness", "minimum_zone", "--no-minimum-zone"], "needs the minimum-zone"),
    ],
)
def test_bad_options(tmp_path, scans, args, needle):
    out = tmp_path / "out"
    code, _, err = run(scans[0], "--out", out, *args)
    _assert_clean_failure(tmp_path, code, err, needle, out)


def test_console_script_exit_code_in_a_real_process(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            str(Path(sys.executable).parent / "lfd-deburr"),
            "report",
            str(tmp_path / "missing.ply"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert (
        proc.stderr.strip().splitlines()[-1].startswith("error: ")
        and "no such scan file" in proc.stderr
    )
    assert not out.exists()


def test_mesh_reference_and_voxel_down_sampling(tmp_path, scans):
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh.create_box(10.0, 42.0, 1.0).translate((-1.0, -1.0, -1.0))
    mesh.compute_triangle_normals()  # STL stores face normals
    assert o3d.io.write_triangle_mesh(str(tmp_path / "cad.stl"), mesh)  # top face at z = 0
    out = tmp_path / "out"
    code, stdout, err = run(
        scans[1], "--out", out, "--reference", f"mesh:{tmp_path / 'cad.stl'}", "--voxel", "1.0"
    )
    assert code == 0, err
    doc = json.loads((out / "report.json").read_text())
    scan = doc["scans"][0]
    assert scan["reference"]["type"] == "mesh"
    assert scan["n_points_used"] < scan["n_points_read"]
    # 1 mm voxels merge pairs of the 0.5 mm-spaced lines; their centroids form new lines.
    assert scan["metrics"]["line_mode"] == "scan-lines"
    assert 38 <= scan["metrics"]["n_lines"] <= 42
    assert scan["metrics"]["linear"]["mean"] == pytest.approx(
        0.01 + math.tan(math.radians(0.2)) * 4, abs=0.002
    )


HEAVY = ("sklearn", "scipy", "open3d", "matplotlib", "service", "calibration", "fastapi")


@pytest.mark.parametrize("argv", [["--help"], ["report", "--help"]])
def test_help_imports_no_heavy_library(argv):
    code = (
        f"import sys\nfrom lfd_app.cli import app\ntry:\n    app({argv!r})\nexcept SystemExit:\n"
        f"    pass\nprint(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"
    if argv == ["--help"]:
        for name in (
            "demo",
            "simulate",
            "report",
            "train",
            "inspect",
            "serve",
            "calibrate",
            "keys",
        ):
            assert name in out.stdout


def test_lazy_short_help_is_the_commands_own():
    from lfd_app.cli import LAZY_COMMANDS, load_command

    for name, (_, _, _, short) in LAZY_COMMANDS.items():
        cmd = load_command(name)
        own = (cmd.help or "").strip().split("\n\n")[0].replace("\n", " ")
        assert own == short, name


def test_lazy_commands_run_and_fail_cleanly():
    result = runner.invoke(app, ["calibrate", "--help"])
    assert result.exit_code == 0 and "tool" in result.stdout
    result = runner.invoke(app, ["no-such-command"])
    assert result.exit_code == 2


def test_tolerances_on_the_command_line_and_the_exit_code(tmp_path, scans):
    out = tmp_path / "out"
    code, stdout, _ = run(
        scans[0],
        scans[1],
        "--out",
        out,
        "-t",
        "mean=0.05",
        "--tolerance",
        "angle_across=0.3,flatness=0.1",
    )
    assert code == 1  # sgp leaves 0.084 mm: FAIL; the report is written all the same
    doc = json.loads((out / "report.json").read_text())
    assert doc["tolerances"] == {"mean": 0.05, "angle_across": 0.3, "flatness": 0.1}
    assert [s["tolerance"]["pass"] for s in doc["scans"]] == [False, True]
    assert "tolerance mean ≤ 0.05 [mm]" in stdout and "Linear Error MEAN [mm]" in stdout
    assert "1/2 pass" in stdout  # the batch's summary line
    # the long CSV: one row per scan x metric, and the overall verdict per scan
    rows = list(csv.DictReader((out / "report-long.csv").open()))
    flat = [r for r in rows if r["metric"] == "flatness"]
    assert [r["label"] for r in flat] == ["sgp", "dmpl"] and flat[0]["tolerance"] == "0.1"
    assert [r["pass"] for r in rows if r["metric"] == "overall"] == ["FAIL", "PASS"]
    assert float(flat[1]["value"]) == doc["scans"][1]["tolerance"]["checks"]["flatness"]["value"]
    code, _, _ = run(scans[1], "--out", tmp_path / "ok", "-t", "mean=0.05")
    assert code == 0
    code, _, stderr = run(scans[1], "--out", tmp_path / "bad", "-t", "mean")
    assert code == 2 and "NAME=LIMIT" in stderr
