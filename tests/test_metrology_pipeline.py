"""The pipeline order of docs/design.md §4.7 for every entry point: library, CLI, batch report.

read → crop to the ROI → drop non-finite (counted) → outliers → voxel → reference (fitted on
the survivors) → metrics. Clouds are made here, with known truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.errors import InputError
from lfd_deburr.metrology import write_scan
from lfd_deburr.reports import AnalysisConfig, build_report
from lfd_deburr.reports.analysis import analyse_points

FIT = {"type": "fit", "method": "lsq"}
CORNERS = [[8, 0, 0], [0, 40, 0], [8, 40, 0], [0, 0, 0]]  # x 0..8, y 0..40; r4 -> r2 = +y


def flat_scan(width=8.0, n_lines=120, per_line=60, noise=0.004, seed=0):
    rng = np.random.default_rng(seed)
    y = np.repeat(np.linspace(0.0, 40.0, n_lines), per_line)
    x = np.tile(np.linspace(0.0, width, per_line), n_lines)
    return np.column_stack([x, y, rng.normal(0.0, noise, x.size)])


def with_spatter(pts, fraction=0.01, seed=1):
    """Weld spatter: 1 % of the points lifted 0.3-1 mm, all on the +x side of the part."""
    rng = np.random.default_rng(seed)
    out = pts.copy()
    side = np.flatnonzero(out[:, 0] > 6.0)
    hit = rng.choice(side, int(fraction * len(out)), replace=False)
    out[hit, 2] += rng.uniform(0.3, 1.0, hit.size)
    return out


def with_stock(width=12.0):
    """A scan wider than the ROI: unmachined stock 0.5 mm high beyond x = 8 mm."""
    pts = flat_scan(width=width, per_line=90)
    pts[pts[:, 0] > 8.0, 2] += 0.5
    return pts


def test_spatter_removed_before_the_plane_fit_gives_no_tilt():
    cfg = AnalysisConfig(reference=FIT, outlier_neighbours=20, outlier_std_ratio=2.0).validated()
    s = analyse_points(with_spatter(flat_scan()), "spatter", cfg)
    assert s.counts["outliers"] >= 72  # every lifted point, at least
    assert abs(s.metrics["angular"]["mean"]) < 0.001
    assert abs(s.metrics["linear"]["mean"]) < 1e-9  # LSQ plane of the same points
    # The plane was fitted on the survivors: its tilt is the noise's, not the spatter's.
    assert abs(np.degrees(np.arctan(s.reference["a"]))) < 0.001


def test_stock_outside_the_corners_is_cropped_before_the_plane_fit():
    cfg = AnalysisConfig(reference=FIT, corners=CORNERS).validated()
    s = analyse_points(with_stock(), "stock", cfg)
    assert s.counts["outside_roi"] > 0
    assert abs(s.metrics["angular"]["mean"]) < 0.001
    assert abs(s.reference["c"]) < 0.001 and abs(s.reference["a"]) < 1e-4


def test_the_batch_report_and_the_cli_use_the_same_order(tmp_path):
    spatter = write_scan(tmp_path / "spatter.ply", with_spatter(flat_scan()))
    stock = write_scan(tmp_path / "stock.ply", with_stock())
    cfg = AnalysisConfig(reference=FIT, corners=CORNERS, outlier_neighbours=20)
    rep = build_report([("A", spatter), ("B", stock)], tmp_path / "lib", cfg)
    for scan in rep.document["scans"]:
        assert abs(scan["metrics"]["angular"]["mean"]) < 0.001, scan["label"]
    result = CliRunner().invoke(
        app,
        [
            "report",
            str(spatter),
            str(stock),
            "--out",
            str(tmp_path / "cli"),
            "--reference",
            "fit:lsq",
            "--outliers",
            "20,2",
            "--corners",
            "8,0;0,40;8,40;0,0",
        ],
    )
    assert result.exit_code == 0, result.stderr
    doc = json.loads((tmp_path / "cli" / "report.json").read_text())
    assert [abs(s["metrics"]["angular"]["mean"]) < 0.001 for s in doc["scans"]] == [True, True]
    # Scans are named by the file's own name, never by a directory the reader may not have.
    assert [s["source"] for s in doc["scans"]] == ["spatter.ply", "stock.ply"]
    assert str(tmp_path) not in (tmp_path / "cli" / "report.html").read_text()


def test_non_finite_points_are_dropped_counted_and_warned_or_refused_when_strict():
    pts = flat_scan()
    pts[[5, 17, 300], 2] = np.nan
    pts[40, 0] = np.inf
    s = analyse_points(pts, "nan", AnalysisConfig(corners=CORNERS).validated())
    assert s.counts["non_finite"] == 4 and s.counts["outside_roi"] == 0
    assert s.n_points_used == len(pts) - 4
    assert s.warnings and "4 of 7200" in s.warnings[0]
    clean = analyse_points(
        np.delete(pts, [5, 17, 40, 300], axis=0), "ok", AnalysisConfig(corners=CORNERS).validated()
    )
    assert s.metrics["linear"] == clean.metrics["linear"]
    with pytest.raises(InputError, match="strict"):
        analyse_points(pts, "nan", AnalysisConfig(strict=True).validated())
    with pytest.raises(InputError, match="all 3 point"):
        analyse_points(np.full((3, 3), np.nan), "nan", AnalysisConfig().validated())


def test_non_finite_points_in_a_file_through_the_cli(tmp_path):
    pts = flat_scan()
    pts[[3, 9], 2] = np.nan
    path = tmp_path / "nan.npy"
    np.save(path, pts, allow_pickle=False)
    ok = CliRunner().invoke(app, ["report", str(path), "--out", str(tmp_path / "a")])
    assert ok.exit_code == 0 and "warning: nan: 2 of 7200" in ok.stderr
    doc = json.loads((tmp_path / "a" / "report.json").read_text())
    assert doc["scans"][0]["counts"]["non_finite"] == 2 and doc["warnings"]
    strict = CliRunner().invoke(
        app, ["report", str(path), "--strict", "--out", str(tmp_path / "b")]
    )
    assert strict.exit_code == 2 and "strict" in strict.stderr and not (tmp_path / "b").exists()


def test_degenerate_clouds_name_the_geometry_through_the_report(tmp_path):
    line = np.column_stack([np.linspace(0, 8, 50), np.linspace(0, 40, 50), np.zeros(50)])
    path = write_scan(tmp_path / "line.ply", line)
    result = CliRunner().invoke(app, ["report", str(path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "collinear" in result.stderr and "line_width" not in result.stderr


def test_unsupported_format_lists_the_supported_ones(tmp_path):
    path = tmp_path / "scan.stp"
    path.write_text("ISO-10303-21;")
    result = CliRunner().invoke(app, ["report", str(path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    for suffix in (".ply", ".pcd", ".xyz", ".csv", ".npy", ".e57", ".las", ".laz"):
        assert suffix in result.stderr
