"""Batch reports: the Tables 7.2–7.6 layout, JSON/CSV content, atomic output, Chromium."""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import write_scan
from lfd_deburr.reports import AnalysisConfig, build_report, reduction_percent

REPO = Path(__file__).resolve().parents[1]
SAMPLE_SCANS = sorted(REPO.glob("data/samples/*/scan.ply"))
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def tilted_scan(path, offset, angle_deg, seed, n_lines=120, per_line=60):
    """A noisy plane z = offset + tan(angle)·(x − 4) on scan lines across x."""
    rng = np.random.default_rng(seed)
    y = np.repeat(np.linspace(0.0, 40.0, n_lines), per_line)
    x = np.tile(np.linspace(0.0, 8.0, per_line), n_lines)
    z = offset + math.tan(math.radians(angle_deg)) * (x - 4.0) + rng.normal(0, 0.008, x.size)
    return write_scan(path, np.column_stack([x, y, z]))


@pytest.fixture(scope="module")
def process_scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("scans")
    spec = {"SGP": (0.07, 0.2), "DMP-L": (0.009, 0.21), "DMP-AL": (0.004, 0.034)}
    return [
        (name, tilted_scan(d / f"{name}.ply", o, a, i))
        for i, (name, (o, a)) in enumerate(spec.items())
    ]


@pytest.fixture(scope="module")
def report(process_scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "report"
    return build_report(
        process_scans, out, AnalysisConfig(), title="Straight 450 µm", baseline="SGP"
    )


def test_reduction_is_against_the_baseline_in_absolute_value():
    assert reduction_percent(0.0701, 0.0091) == pytest.approx(87.0, abs=0.05)  # Table 7.2
    assert reduction_percent(-0.2, 0.1) == pytest.approx(50.0)
    assert reduction_percent(0.1, 0.2) == pytest.approx(-100.0)
    assert reduction_percent(0.0, 0.1) is None


def test_table_has_the_thesis_rows_and_one_column_per_process(report):
    t = report.table
    assert t.labels == ["SGP", "DMP-L", "DMP-AL"]
    assert [(r.group, r.statistic, r.unit) for r in t.rows] == [
        ("Linear Error", "MEAN", "mm"),
        ("Linear Error", "STD", "mm"),
        ("Linear Error", "RMS", "mm"),
        ("Angular Error", "MEAN", "deg"),
        ("Angular Error", "STD", "deg"),
        ("Angular Error", "RMS", "deg"),
        ("Angular Error along feed", "MEAN", "deg"),
        ("Angular Error along feed", "STD", "deg"),
        ("Angular Error along feed", "RMS", "deg"),
    ]
    mean = t.rows[0].values
    assert mean == pytest.approx([0.07, 0.009, 0.004], abs=0.002)
    assert t.rows[3].values == pytest.approx([0.2, 0.21, 0.034], abs=0.01)  # 0.0023° noise
    for row in t.rows:
        assert row.reductions[0] is None
        for v, r in zip(row.values[1:], row.reductions[1:]):
            assert r == pytest.approx(100 * (abs(row.values[0]) - abs(v)) / abs(row.values[0]))


def test_reductions_only_against_a_named_baseline(tmp_path, process_scans):
    # no baseline: no reduction anywhere (not "vs the first column")
    rep = build_report(process_scans, tmp_path / "none", AnalysisConfig())
    assert all(r is None for row in rep.table.rows for r in row.reductions)
    header = (tmp_path / "none" / "report.csv").read_text().splitlines()[0]
    assert "reduction" not in header and rep.document["baseline"] is None
    page = (tmp_path / "none" / "report.html").read_text()
    assert 'class="red' not in page and "No baseline named" in page
    # a baseline in the middle: reductions of the others against it, none at itself
    rep = build_report(process_scans, tmp_path / "mid", AnalysisConfig(), baseline="DMP-L")
    mean = rep.table.rows[0]
    assert mean.reductions[1] is None
    base = mean.values[1]
    for i in (0, 2):
        assert mean.reductions[i] == pytest.approx(
            100 * (abs(base) - abs(mean.values[i])) / abs(base)
        )
    header = (tmp_path / "mid" / "report.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["reduction_SGP_vs_DMP-L_pct", "reduction_DMP-AL_vs_DMP-L_pct"]
    with pytest.raises(InputError, match="baseline.*'nope' is not the label"):
        build_report(process_scans, tmp_path / "bad", AnalysisConfig(), baseline="nope")
    assert not (tmp_path / "bad").exists()


def test_report_files_agree_with_each_other(report):
    out = report.out_dir
    assert sorted(p.name for p in out.iterdir()) == [
        "deviation-01-SGP.ply",
        "deviation-02-DMP-L.ply",
        "deviation-03-DMP-AL.ply",
        "report-long.csv",
        "report.csv",
        "report.html",
        "report.json",
    ]
    doc = json.loads((out / "report.json").read_text())
    assert doc["format"] == "lfd-deburr/report@1" and doc["units"] == {
        "length": "mm",
        "angle": "deg",
    }
    assert [s["label"] for s in doc["scans"]] == ["SGP", "DMP-L", "DMP-AL"]
    sgp = doc["scans"][0]["metrics"]
    assert sgp["linear"]["rms"] ** 2 == pytest.approx(
        sgp["linear"]["mean"] ** 2 + sgp["linear"]["std"] ** 2
    )
    assert len(doc["scans"][0]["sha256"]) == 64
    # 0.5 mm bins from y = 0; the line at y = 40 opens bin [40, 40.5): 81 bins.
    assert (
        len(sgp["profile"]["y"]) == 81
        and sgp["flatness"]["minimum_zone"] <= sgp["flatness"]["least_squares"]
    )
    rows = list(csv.reader(io.StringIO((out / "report.csv").read_text())))
    assert rows[0] == [
        "group",
        "statistic",
        "unit",
        "SGP",
        "DMP-L",
        "DMP-AL",
        "reduction_DMP-L_vs_SGP_pct",
        "reduction_DMP-AL_vs_SGP_pct",
    ]
    assert rows[1][:3] == ["Linear Error", "MEAN", "mm"]
    assert float(rows[1][3]) == sgp["linear"]["mean"]
    assert float(rows[6][5]) == doc["scans"][2]["metrics"]["angular"]["rms"]
    page = (out / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 3 + 2  # 3 height maps, profiles, histogram
    assert "Straight 450 µm" in page and "http://" not in page and "https://" not in page


def test_labels_are_escaped_in_html(tmp_path, process_scans):
    scans = [("<b>SGP</b>", process_scans[0][1]), ("A&B", process_scans[1][1])]
    rep = build_report(scans, tmp_path / "r", AnalysisConfig())
    page = (tmp_path / "r" / "report.html").read_text()
    assert "&lt;b&gt;SGP&lt;/b&gt;" in page and "<b>SGP</b>" not in page
    assert rep.table.labels == ["<b>SGP</b>", "A&B"]


def test_bad_input_leaves_no_partial_report(tmp_path, process_scans):
    metres = tmp_path / "metres.ply"
    write_scan(
        metres, np.column_stack([np.linspace(0, 0.008, 50), np.linspace(0, 0.04, 50), np.zeros(50)])
    )
    scans = [process_scans[0], ("m", metres)]
    out = tmp_path / "out"
    with pytest.raises(InputError, match="looks like metres"):
        build_report(scans, out, AnalysisConfig())
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [metres]  # no temp directory left either
    with pytest.raises(InputError, match="used twice"):
        build_report([process_scans[0], ("SGP", process_scans[1][1])], out)
    with pytest.raises(InputError, match="reference.type"):
        build_report(process_scans[:1], out, AnalysisConfig(reference={"type": "cone"}))
    assert not out.exists()


def test_existing_report_is_only_replaced_on_request(tmp_path, process_scans):
    out = tmp_path / "out"
    build_report(process_scans[:1], out)
    stamp = (out / "report.json").read_text()
    with pytest.raises(InputError, match="--overwrite"):
        build_report(process_scans[1:2], out)
    assert (out / "report.json").read_text() == stamp
    build_report(process_scans[1:2], out, overwrite=True)
    assert json.loads((out / "report.json").read_text())["scans"][0]["label"] == "DMP-L"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_corners_and_fitted_reference_are_applied(tmp_path, process_scans):
    corners = [[8, 0, 0], [0, 30, 0], [8, 30, 0], [0, 0, 0]]  # r4 -> r2 along +y, 30 mm
    # The reference region is looked up among the points left after the ROI crop.
    cfg = AnalysisConfig(
        reference={"type": "fit", "method": "lsq", "region": [0, 8, 20, 30]}, corners=corners
    )
    rep = build_report(process_scans[:1], tmp_path / "r", cfg)
    scan = rep.document["scans"][0]
    assert scan["roi"]["length"] == pytest.approx(30.0)
    assert scan["n_points_used"] < scan["n_points_read"]
    assert abs(scan["metrics"]["linear"]["mean"]) < 0.005  # reference fitted on the same plane
    assert max(scan["metrics"]["profile"]["y"]) < 30


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is installed by scripts/setup.sh --test")
def test_sample_scan_report_renders_in_headless_chromium(tmp_path, process_scans):
    # The simulator's sample scans when they are in the checkout, else the synthetic ones.
    scans = [(p.parent.name, p) for p in SAMPLE_SCANS] or process_scans
    out = tmp_path / "report"
    build_report(
        scans,
        out,
        AnalysisConfig(tolerances={"mean": 0.05, "angle_across": 0.3}),
        title="samples",
        workers=2,
    )
    # Let the page report how its images decoded: naturalWidth is 0 for a broken image.
    probe = tmp_path / "probe.html"
    probe.write_text(
        (out / "report.html")
        .read_text()
        .replace(
            "</body>",
            "<script>window.addEventListener('load',()=>{document.body.setAttribute('data-widths',"
            "Array.from(document.images).map(i=>i.naturalWidth).join(','))});</script></body>",
        )
    )
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
    ]
    dom = subprocess.run(
        [CHROMIUM, *flags, "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=90
    ).stdout
    assert 'id="comparison"' in dom and "Linear Error" in dom and "Angular Error" in dom
    for label, _ in scans:
        assert f'<td class="stat label">{label}</td>' in dom
    widths = [int(w) for w in dom.split('data-widths="')[1].split('"')[0].split(",")]
    assert len(widths) == len(scans) + 2 and min(widths) > 100
    # The deviation maps (decoded, above) with their stated scale, and the PASS/FAIL column.
    assert dom.count('class="deviation-map"') == len(scans) and "Colour scale" in dom
    assert 'id="batch"' in dom and "<th>Result</th>" in dom
    assert dom.count('class="verdict"') == len(scans)
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            CHROMIUM,
            *flags,
            "--window-size=1100,1400",
            f"--screenshot={shot}",
            (out / "report.html").as_uri(),
        ],
        capture_output=True,
        timeout=90,
    )
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.shape[0] > 1000 and pixels.std() > 0.05  # not a blank page


def read_ply_vertices(path):
    """Parse a binary little-endian PLY's header and vertices with numpy (independent reader)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    types = {"double": "<f8", "float": "<f4"}
    props = [(h.split()[2], types[h.split()[1]]) for h in header if h.startswith("property")]
    return np.frombuffer(data, dtype=np.dtype(props), count=n, offset=end)


def test_deviation_ply_holds_every_used_point_with_its_deviation(tmp_path, process_scans):
    from lfd_deburr.metrology import PlaneReference, form_error, read_scan

    rep = build_report(
        process_scans[:1], tmp_path / "r", AnalysisConfig(reference={"type": "plane", "z": 0.01})
    )
    scan = rep.document["scans"][0]
    path = tmp_path / "r" / scan["deviation_file"]
    vertices = read_ply_vertices(path)
    assert vertices.dtype.names == ("x", "y", "z", "deviation", "scalar_deviation")
    assert np.array_equal(vertices["deviation"], vertices["scalar_deviation"])
    assert len(vertices) == scan["n_points_used"]
    pts = read_scan(process_scans[0][1])
    fe = form_error(pts, PlaneReference.at_height(0.01))
    assert np.allclose(vertices["deviation"], fe.e, atol=1e-6)  # float32 scalar field
    assert np.array_equal(np.column_stack([vertices["x"], vertices["y"], vertices["z"]]), pts)
    # Open3D's tensor reader sees the extra property as a per-point attribute, as CloudCompare
    # sees it as a scalar field.
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(str(path))
    assert np.allclose(cloud.point["deviation"].numpy().ravel(), fe.e, atol=1e-6)


def test_tolerances_give_pass_fail_in_json_csv_and_html(tmp_path, process_scans):
    tol = {"mean": 0.02, "angle_across": 0.1, "max_abs": 0.2, "flatness": 0.2, "angle_along": 0.01}
    build_report(process_scans, tmp_path / "r", AnalysisConfig(tolerances=tol))
    doc = json.loads((tmp_path / "r" / "report.json").read_text())
    verdicts = [s["tolerance"]["pass"] for s in doc["scans"]]
    # SGP leaves 0.07 mm and 0.2°, DMP-L 0.21°; DMP-AL meets every limit.
    assert verdicts == [False, False, True] and doc["pass"] is False
    sgp = doc["scans"][0]["tolerance"]["checks"]
    assert sgp["mean"]["pass"] is False and sgp["mean"]["value"] == pytest.approx(0.07, abs=0.002)
    assert sgp["angle_along"]["pass"] is True
    rows = list(csv.reader(io.StringIO((tmp_path / "r" / "report.csv").read_text())))
    tol_rows = {r[1]: r[3:6] for r in rows if r[0] == "Tolerance"}
    assert tol_rows["mean <= 0.02"] == ["FAIL", "PASS", "PASS"]
    assert tol_rows["angle_across <= 0.1"] == ["FAIL", "FAIL", "PASS"]
    assert tol_rows["overall"] == ["FAIL", "FAIL", "PASS"]
    page = (tmp_path / "r" / "report.html").read_text()
    assert 'id="batch"' in page and "<th>Result</th>" in page
    assert page.count("<td class='verdict'><b class=\"fail\">FAIL</b>") == 2
    assert page.count("<td class='verdict'><b class=\"pass\">PASS</b>") == 1
    with pytest.raises(InputError, match="unknown tolerance"):
        AnalysisConfig(tolerances={"flat": 1.0}).validated()
    with pytest.raises(InputError, match="tolerances.mean"):
        AnalysisConfig(tolerances={"mean": -1.0}).validated()


def test_html_holds_the_deviation_map_with_its_scale_and_reads_like_a_report(
    tmp_path, process_scans
):
    scans = [("SGP", process_scans[0][1], "dataset 'sgp-run' (ds_0001)"), process_scans[1]]
    build_report(
        scans,
        tmp_path / "r",
        AnalysisConfig(corners=[[8, 0, 0], [0, 40, 0], [8, 40, 0], [0, 0, 0]]),
    )
    page = (tmp_path / "r" / "report.html").read_text()
    doc = json.loads((tmp_path / "r" / "report.json").read_text())
    assert page.count("<figure class='deviation-map'>") == 2
    assert "Colour scale (the same for every scan): blue −" in page and "red +" in page
    assert [s["source"] for s in doc["scans"]] == ["dataset 'sgp-run' (ds_0001)", "DMP-L.ply"]
    assert "dataset &#x27;sgp-run&#x27; (ds_0001)" in page
    for text in (page, json.dumps(doc)):
        assert str(process_scans[0][1].parent) not in text  # no directory of the server's
    assert 'id="settings"' in page and '"bin_width"' not in page  # a table, not raw JSON
    assert 'y-bin width of δ(y), θ(y)</td><td class="stat">0.5</td>' in page
    assert "published reference values" in page
    assert "Table 7" not in page and "thesis" not in page.lower() and "eq. 7" not in page
    # 4 significant digits in the tables; the JSON keeps full precision.
    mean = doc["scans"][0]["metrics"]["linear"]["mean"]
    assert f"<td>{float(f'{mean:.4g}'):g}</td>" in page or f"<td>{mean:.4g}</td>" in page
    assert len(repr(mean)) > 8
    assert "7\u202f200" in page or "7200" not in page  # counts as grouped integers


def test_source_names_are_checked(tmp_path, process_scans):
    with pytest.raises(InputError, match="source"):
        build_report([("A", process_scans[0][1], "bad\nname")], tmp_path / "r")


def test_a_report_from_its_pieces_is_the_report_build_report_writes(tmp_path, process_scans):
    """The pieces a service spreads over workers (common scales, one scan's maps at a time,
    through their blob form) give the very report :func:`build_report` writes."""
    from lfd_deburr.reports import (
        ReportOverlays,
        figures_from_bytes,
        figures_to_bytes,
        plots_from_bytes,
        plots_to_bytes,
        render_overlays,
        render_scan_plots,
        report_scales,
        write_report,
    )

    cfg = AnalysisConfig()
    whole = build_report(process_scans, tmp_path / "whole", cfg, title="t")
    summaries = whole.scans
    scales = report_scales(summaries)
    # each scan drawn on its own (as in a task of its own), then gathered
    plots = [
        p
        for s in summaries
        for p in plots_from_bytes(plots_to_bytes([render_scan_plots(s, scales)]))
    ]
    overlays = figures_from_bytes(figures_to_bytes(vars(render_overlays(summaries))))
    parts = write_report(
        summaries,
        tmp_path / "parts",
        cfg.validated(),
        title="t",
        scales=scales,
        plots=plots,
        overlays=ReportOverlays(**overlays),
    )
    assert sorted(p.name for p in parts.out_dir.iterdir()) == sorted(
        p.name for p in whole.out_dir.iterdir()
    )
    created = whole.document["created"]
    for name in ("report.json", "report.csv", "report.html"):
        a = (whole.out_dir / name).read_text()
        b = (parts.out_dir / name).read_text().replace(parts.document["created"], created)
        assert a == b, name
    # a scale of its own changes the maps: the common one is what makes them comparable
    own = render_scan_plots(summaries[2], report_scales(summaries[2:]))
    assert scales != report_scales(summaries[2:])
    assert own.height_map != plots[2].height_map
    with pytest.raises(ValueError):
        write_report(summaries, tmp_path / "bad", cfg.validated(), scales=scales, plots=plots[:1])
