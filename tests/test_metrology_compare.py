"""Before/after comparison: the material a pass removed, against the known truth."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.errors import InputError
from lfd_deburr.metrology import write_scan
from lfd_deburr.metrology.compare import material_removed
from lfd_deburr.reports import AnalysisConfig, build_report


def surface(x, y):
    return 0.4 + math.tan(math.radians(0.3)) * x + 0.03 * np.sin(y / 4.0)


def removal(x, y):
    return 0.2 + 0.05 * np.sin(2 * np.pi * y / 20.0) + 0.002 * x


def grid(n_lines, per_line, shift=0.0, width=8.0, length=40.0):
    y = np.repeat(np.linspace(0.0, length, n_lines), per_line) + shift
    x = np.tile(np.linspace(0.0, width, per_line), n_lines) + shift
    return x, y


def scans(noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    bx, by = grid(161, 41)
    before = np.column_stack([bx, by, surface(bx, by) + rng.normal(0, noise, bx.size)])
    # The after scan samples other positions (half a step off), as a second scan would.
    ax, ay = grid(120, 30, shift=0.1, width=7.8, length=39.8)
    after = np.column_stack(
        [ax, ay, surface(ax, ay) - removal(ax, ay) + rng.normal(0, noise, ax.size)]
    )
    return before, after


def test_removed_material_matches_the_truth():
    before, after = scans()
    mr = material_removed(before, after)
    truth = removal(after[:, 0], after[:, 1])
    assert mr.n_matched == len(after) and mr.n_unmatched == 0
    assert np.abs(mr.removed - truth).max() < 1e-3
    assert mr.stats.mean == pytest.approx(truth.mean(), abs=1e-4)
    assert mr.stats.std == pytest.approx(truth.std(), abs=1e-4)
    assert mr.extremes["max"] == pytest.approx(truth.max(), abs=1e-3)
    assert mr.extremes["p1"] == pytest.approx(np.percentile(truth, 1), abs=1e-3)


def test_scan_lines_far_apart_fall_back_to_inverse_distance():
    bx, by = grid(11, 400)  # lines 4 mm apart, points 0.02 mm apart: collinear neighbours
    before = np.column_stack([bx, by, 0.3 + 0.01 * bx])
    after = np.column_stack([bx + 0.01, by, 0.1 + 0.01 * (bx + 0.01)])
    mr = material_removed(before, after)
    assert mr.stats.mean == pytest.approx(0.2, abs=1e-4)


def test_points_without_a_before_neighbour_are_counted_and_left_out():
    before, after = scans()
    far = after.copy()
    far[:100, 0] += 30.0
    mr = material_removed(before, far)
    assert mr.n_unmatched == 100 and mr.n_matched == len(after) - 100
    with pytest.raises(InputError, match="same frame"):
        material_removed(before, after + [100.0, 0.0, 0.0])


def test_report_and_cli_show_the_material_removed(tmp_path):
    before, after = scans(noise=0.002, seed=1)
    b = write_scan(tmp_path / "before.ply", before)
    a = write_scan(tmp_path / "after.ply", after)
    rep = build_report([("pass-1", a)], tmp_path / "r", AnalysisConfig(), before={"pass-1": b})
    m = rep.document["scans"][0]["metrics"]["material_removed"]
    truth = removal(after[:, 0], after[:, 1])
    assert m["mean"] == pytest.approx(truth.mean(), abs=1e-3)
    assert rep.document["scans"][0]["before_source"] == "before.ply"
    page = (tmp_path / "r" / "report.html").read_text()
    assert page.count("<figure class='removal-map'>") == 1 and "material removed" in page
    rows = list(csv.reader(io.StringIO((tmp_path / "r" / "report.csv").read_text())))
    assert float(next(r for r in rows if r[:2] == ["Material removed", "MEAN"])[3]) == m["mean"]
    result = CliRunner().invoke(
        app, ["report", str(a), "--before", f"after={b}", "--out", str(tmp_path / "c")]
    )
    assert result.exit_code == 0, result.stderr
    doc = json.loads((tmp_path / "c" / "report.json").read_text())
    assert doc["scans"][0]["metrics"]["material_removed"]["mean"] == pytest.approx(m["mean"])
    bad = CliRunner().invoke(
        app, ["report", str(a), "--before", f"nope={b}", "--out", str(tmp_path / "d")]
    )
    assert bad.exit_code == 2 and "nope" in bad.stderr
    # Without a before scan the report has no material-removed rows at all.
    plain = build_report([("x", a)], tmp_path / "p", AnalysisConfig())
    assert all(r.group != "Material removed" for r in plain.table.extra_rows)


def test_cli_prints_a_warning_line_for_points_left_out(tmp_path):
    before, after = scans()
    b = write_scan(tmp_path / "before.ply", before[before[:, 1] < 30.0])  # covers y < 30 only
    a = write_scan(tmp_path / "after.ply", after)
    result = CliRunner().invoke(
        app, ["report", str(a), "--before", f"after={b}", "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 0, result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.startswith("warning: after: ")]
    assert len(lines) == 1 and "no point of the before scan before.ply" in lines[0]
    doc = json.loads((tmp_path / "o" / "report.json").read_text())
    assert doc["warnings"] and "warnings" in (tmp_path / "o" / "report.html").read_text()
