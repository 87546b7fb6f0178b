"""Agreement with CloudCompare (the reference tool), run headless: ``CloudCompare -SILENT``.

Skipped where CloudCompare is not installed (Debian: ``apt-get install cloudcompare``;
``QT_QPA_PLATFORM=offscreen`` lets it run without a display). CloudCompare keeps
coordinates and scalar fields in float32, hence the 1e-5 mm bounds.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess

import numpy as np
import pytest

from lfd_deburr.metrology import PlaneReference, form_error, write_scan
from lfd_deburr.metrology.deviations import write_deviation_ply

CC = shutil.which("CloudCompare") or shutil.which("cloudcompare")
pytestmark = pytest.mark.skipif(CC is None, reason="CloudCompare is not installed")


def cloudcompare(*args, cwd):
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    out = subprocess.run(
        [CC, "-SILENT", "-AUTO_SAVE", "OFF", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def read_asc(path):
    """CloudCompare's ASCII export with ``-ADD_HEADER``: ``//X Y Z <field>...``."""
    lines = path.read_text().splitlines()
    names = lines[0].lstrip("/").split()
    return names, np.loadtxt(lines[1:], ndmin=2)


def tilted_cloud(seed=0):
    rng = np.random.default_rng(seed)
    y = np.repeat(np.linspace(0.0, 40.0, 161), 41)
    x = np.tile(np.linspace(0.0, 8.0, 41), 161)
    z = (
        0.05
        + math.tan(math.radians(0.2)) * x
        + math.tan(math.radians(0.05)) * y
        + 0.01 * np.sin(y / 3.0)
        + rng.normal(0.0, 0.005, x.size)
    )
    return np.column_stack([x, y, z])


def test_cloudcompare_opens_the_deviation_ply_as_a_scalar_field(tmp_path):
    pts = tilted_cloud()
    fe = form_error(pts, PlaneReference.at_height(0.02))
    write_deviation_ply(tmp_path / "dev.ply", pts, fe.e)
    cloudcompare(
        "-O",
        "dev.ply",
        "-C_EXPORT_FMT",
        "ASC",
        "-ADD_HEADER",
        "-PREC",
        "9",
        "-SAVE_CLOUDS",
        "FILE",
        "dev.asc",
        cwd=tmp_path,
    )
    names, data = read_asc(tmp_path / "dev.asc")
    assert names == ["X", "Y", "Z", "deviation"]
    assert np.allclose(data[:, 3], fe.e, atol=1e-6)
    assert np.allclose(data[:, :3], pts, atol=1e-5)


def test_linear_error_and_its_statistics_agree_with_cloudcompare_c2m(tmp_path):
    pts = tilted_cloud(1)
    write_scan(tmp_path / "scan.ply", pts)
    c = 0.01  # reference plane z = c, as a two-triangle mesh for CloudCompare's C2M
    (tmp_path / "plane.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
        "property double z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
        f"-10 -10 {c}\n20 -10 {c}\n20 60 {c}\n-10 60 {c}\n3 0 1 2\n3 0 2 3\n"
    )
    cloudcompare(
        "-O",
        "scan.ply",
        "-O",
        "plane.ply",
        "-C2M_DIST",
        "-C_EXPORT_FMT",
        "ASC",
        "-ADD_HEADER",
        "-PREC",
        "12",
        "-SAVE_CLOUDS",
        "FILE",
        "c2m.asc",
        cwd=tmp_path,
    )
    names, data = read_asc(tmp_path / "c2m.asc")
    assert names[3] == "C2M_signed_distances"
    d = data[:, 3]
    fe = form_error(pts, PlaneReference.at_height(c))
    assert np.abs(d - fe.e).max() < 1e-5
    theirs = {
        "mean": d.mean(),
        "std": d.std(),
        "rms": np.sqrt((d * d).mean()),
        "max": d.max(),
        "min": d.min(),
        **dict(zip(("p0_1", "p1", "p99", "p99_9"), np.percentile(d, [0.1, 1, 99, 99.9]))),
    }
    ours = fe.to_dict()["linear"]
    for key, value in theirs.items():
        assert ours[key] == pytest.approx(value, abs=1e-5), key


def test_fitted_plane_tilts_agree_with_cloudcompare_best_fit_plane(tmp_path):
    pts = tilted_cloud(2)
    write_scan(tmp_path / "scan.ply", pts)
    cloudcompare("-O", "scan.ply", "-BEST_FIT_PLANE", cwd=tmp_path)
    info = next(tmp_path.glob("scan_BEST_FIT_PLANE_INFO*.txt")).read_text()
    line = next(ln for ln in info.splitlines() if ln.startswith("Normal:"))
    nx, ny, nz = (float(v) for v in line.split("(")[1].rstrip(")").split(","))
    rms = float(next(ln for ln in info.splitlines() if ln.startswith("Fitting RMS")).split(":")[1])
    plane = PlaneReference.fit(pts, "lsq")
    # The plane's tilt across (slope dz/dx) and along (dz/dy), docs/design.md §3 signs.
    assert math.degrees(math.atan(plane.a)) == pytest.approx(
        math.degrees(math.atan(-nx / nz)), abs=1e-3
    )
    assert math.degrees(math.atan(plane.b)) == pytest.approx(
        math.degrees(math.atan(-ny / nz)), abs=1e-3
    )
    fe = form_error(pts, plane, minimum_zone=False)
    assert fe.sq == pytest.approx(rms, abs=1e-5)  # RMS about the least-squares plane
