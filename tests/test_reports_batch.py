"""The batch view of a report: one row per scan, the pass count, batch statistics with
Cp/Cpk, I-MR control limits, the long CSV, and the filtered flatness that does not fail
a good part on roughness (checked on a family of parts drawn from stated ranges)."""

from __future__ import annotations

import csv
import io
import json
import math
import re
import statistics

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from report_support import draw_parts, part_points, write_parts

from lfd_deburr.errors import InputError
from lfd_deburr.metrology import PlaneReference, form_error
from lfd_deburr.metrology.form_error import filtered_flatness, minimum_zone_flatness
from lfd_deburr.reports import AnalysisConfig, build_report
from lfd_deburr.reports.spc import (
    BATCH_METRICS,
    LONG_COLUMNS,
    MIN_CHART_SCANS,
    capability,
    control_limits,
    metric_value,
)

TOL = {"mean": 0.015, "angle_across": 0.2, "flatness": 0.05, "max_abs": 0.06}


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    scans = write_parts(d / "scans", draw_parts(12, seed=33, small=True))
    rep = build_report(scans, d / "report", AnalysisConfig(tolerances=TOL), title="batch")
    return rep, d / "report"


def test_summary_counts_the_scans_that_pass_and_names_the_worst(batch):
    rep, _ = batch
    doc = rep.document
    passes = [s["tolerance"]["pass"] for s in doc["scans"]]
    summary = doc["summary"]
    assert summary["n_scans"] == 12 and summary["n_pass"] == sum(passes)
    assert summary["text"] == f"{sum(passes)}/12 pass"
    assert summary["failing"] == [s["label"] for s in doc["scans"] if not s["tolerance"]["pass"]]
    assert 0 < sum(passes) < 12  # the drawn batch has parts either side of the limits
    # worst per toleranced metric: the scan with the largest |value|
    for key, worst in summary["worst"].items():
        values = {s["label"]: metric_value(s["metrics"], key) for s in doc["scans"]}
        assert worst["label"] == max(values, key=lambda k: abs(values[k]))
    assert set(summary["worst"]) == {m.key for m in BATCH_METRICS if m.tolerance in TOL}


def test_statistics_agree_with_an_independent_computation(batch):
    rep, _ = batch
    doc = rep.document
    for row in doc["statistics"]:
        m = next(b for b in BATCH_METRICS if b.key == row["metric"])
        vals = [metric_value(s["metrics"], m.key) for s in doc["scans"]]
        assert row["n"] == 12
        assert row["mean"] == pytest.approx(statistics.fmean(vals), rel=1e-12, abs=1e-15)
        assert row["sigma"] == pytest.approx(statistics.stdev(vals), rel=1e-9)
        assert (row["min"], row["max"]) == (min(vals), max(vals))
        if m.tolerance in TOL:
            limit = TOL[m.tolerance]
            mr_bar = statistics.fmean(abs(a - b) for a, b in zip(vals[1:], vals[:-1]))
            sw = mr_bar / 1.128
            mu = statistics.fmean(vals)
            ok = [s["tolerance"]["checks"][m.tolerance]["pass"] for s in doc["scans"]]
            assert (row["n_pass"], row["n_fail"]) == (sum(ok), 12 - sum(ok))
            if m.two_sided:
                assert row["cp"] == pytest.approx(2 * limit / (6 * sw))
                assert row["cpk"] == pytest.approx(min(limit - mu, mu + limit) / (3 * sw))
                assert row["ppk"] == pytest.approx(
                    min(limit - mu, mu + limit) / (3 * statistics.stdev(vals))
                )
            else:
                assert row["cp"] is None and row["lsl"] is None
                assert row["cpk"] == pytest.approx((limit - mu) / (3 * sw))
        else:
            assert "cpk" not in row and "tolerance" not in row
        # I-MR limits from 8 scans on
        chart = row["chart"]
        assert chart["ucl"] == pytest.approx(
            statistics.fmean(vals) + 2.66 * chart["mr_bar"], rel=1e-3
        )
        outside = [i for i, v in enumerate(vals) if not chart["lcl"] <= v <= chart["ucl"]]
        assert chart["out_of_control"] == outside


def test_long_csv_is_one_row_per_scan_and_metric(batch):
    rep, out = batch
    doc = json.loads((out / "report.json").read_text())
    rows = list(csv.DictReader(io.StringIO((out / "report-long.csv").read_text())))
    assert tuple(rows[0]) == LONG_COLUMNS
    per_scan = len(BATCH_METRICS) + 1  # every metric, then "overall"
    assert len(rows) == 12 * per_scan
    for i, s in enumerate(doc["scans"]):
        mine = rows[i * per_scan : (i + 1) * per_scan]
        assert {r["scan"] for r in mine} == {str(i + 1)} and {r["label"] for r in mine} == {
            s["label"]
        }
        assert [r["metric"] for r in mine] == [m.key for m in BATCH_METRICS] + ["overall"]
        assert mine[-1]["pass"] == ("PASS" if s["tolerance"]["pass"] else "FAIL")
        for r, m in zip(mine, BATCH_METRICS):
            assert float(r["value"]) == metric_value(s["metrics"], m.key) and r["unit"] == m.unit
            if m.tolerance in TOL:
                check = s["tolerance"]["checks"][m.tolerance]
                assert float(r["tolerance"]) == TOL[m.tolerance]
                assert r["pass"] == ("PASS" if check["pass"] else "FAIL")
                # the check's own rule: |value| for a signed mean
                v = float(r["value"])
                assert (abs(v) if m.two_sided else v) == pytest.approx(check["value"])
            else:
                assert r["tolerance"] == "" and r["pass"] == ""


def test_html_has_one_row_per_scan_and_the_statistics(batch):
    rep, out = batch
    page = (out / "report.html").read_text()
    body = page.split('<table id="batch">')[1].split("</table>")[0]
    assert body.count("<tr") == 1 + 12  # header + one per scan
    for s in rep.document["scans"]:
        assert f"<td class='stat label'>{s['label']}</td>" in body
    assert f"<b>{rep.document['summary']['text']}</b>" in page
    assert 'id="statistics"' in page and "Cpk" in page
    assert page.count("<figure class='control-chart'") == len(TOL)  # one per tolerance
    assert "@page{size:A4 landscape" in page and "@media print" in page


def test_the_same_batch_is_the_same_page(batch, tmp_path):
    # the charts' SVG carries no date and no random ids: a fanned-out report equals the
    # one-process one byte for byte (tests/test_service_cluster.py), charts included
    rep, out = batch
    scans = [(s.label, out.parent / "scans" / f"{s.label}.ply") for s in rep.scans]
    again = build_report(scans, tmp_path / "again", AnalysisConfig(tolerances=TOL), title="batch")
    created = rep.document["created"]
    page = (tmp_path / "again" / "report.html").read_text()
    assert page.replace(again.document["created"], created) == (out / "report.html").read_text()
    assert page.count("<svg") == len(TOL)
    ids = re.findall(r' id="([^"]+)"', page)
    assert len(ids) == len(set(ids))  # several inline SVGs, no id twice


def test_few_scans_draw_no_control_chart(tmp_path):
    scans = write_parts(tmp_path / "s", draw_parts(MIN_CHART_SCANS - 1, seed=5, small=True))
    rep = build_report(scans, tmp_path / "r", AnalysisConfig(tolerances={"mean": 0.02}))
    assert all(r["chart"] is None for r in rep.document["statistics"])
    page = (tmp_path / "r" / "report.html").read_text()
    assert "control-chart" not in page and f"Drawn from {MIN_CHART_SCANS} scans on" in page


def test_without_tolerances_there_is_no_pass_count(tmp_path):
    scans = write_parts(tmp_path / "s", draw_parts(3, seed=6, small=True))
    rep = build_report(scans, tmp_path / "r", AnalysisConfig())
    s = rep.document["summary"]
    assert s["n_pass"] is None and s["text"] == "3 scan(s), no tolerances given"
    rows = list(csv.DictReader((tmp_path / "r" / "report-long.csv").open()))
    assert len(rows) == 3 * len(BATCH_METRICS) and {r["pass"] for r in rows} == {""}


# -- the flatness a tolerance reads ------------------------------------------------------------
FAMILY_SEED = 3301  # fixed before looking at any result


def test_filtered_flatness_passes_flat_parts_that_raw_minimum_zone_fails():
    """24 flat parts, roughness σ 2–10 µm, tilt ±0.25°, 60–160 lines of 30–80 points:
    the default (filtered, 1 mm cells) passes every one against 0.05 mm; the raw minimum
    zone fails the rough ones, which is the issue's complaint."""
    parts = draw_parts(24, seed=FAMILY_SEED)
    filtered, raw = [], []
    for p in parts:
        fe = form_error(part_points(p), PlaneReference.at_height(0.0))
        filtered.append(fe.flatness.filtered)
        raw.append(fe.flatness.minimum_zone)
    failing = [(p.label, p.roughness, f) for p, f in zip(parts, filtered) if f > 0.05]
    assert not failing, failing  # share 24/24
    rough = [r for p, r in zip(parts, raw) if p.roughness >= 0.008]
    assert rough and all(r > 0.05 for r in rough)  # raw min zone: every rough part fails


def test_filtered_flatness_still_sees_real_form():
    """20 bowed parts (bow 0.06–0.12 mm, minimum-zone flatness = bow) with roughness
    2–10 µm: the filtered flatness is within 10 % + 5 µm of the bow, so every one fails a
    0.05 mm tolerance as it should."""
    parts = draw_parts(20, seed=FAMILY_SEED + 1, bow=(0.06, 0.12))
    bad = []
    for p in parts:
        f = form_error(part_points(p), PlaneReference.at_height(0.0)).flatness.filtered
        if not (0.9 * p.bow - 0.005 <= f <= 1.1 * p.bow + 0.005):
            bad.append((p.label, p.bow, f))
    assert not bad, bad


def test_flatness_method_chooses_what_the_tolerance_reads(tmp_path):
    (scan,) = write_parts(tmp_path / "s", draw_parts(1, seed=7, roughness=(0.009, 0.010)))
    got = {}
    for method in ("filtered", "minimum_zone", "least_squares"):
        cfg = AnalysisConfig(tolerances={"flatness": 0.05}, flatness_method=method)
        rep = build_report([scan], tmp_path / method, cfg)
        s = rep.document["scans"][0]
        assert s["metrics"]["flatness"]["method"] == method
        got[method] = s["tolerance"]["checks"]["flatness"]
        assert got[method]["value"] == s["metrics"]["flatness"][method]
    assert got["filtered"]["pass"] and not got["minimum_zone"]["pass"]
    assert not got["least_squares"]["pass"]
    with pytest.raises(InputError, match="flatness_method"):
        AnalysisConfig(flatness_method="best").validated()
    with pytest.raises(InputError, match="flatness_cutoff"):
        AnalysisConfig(flatness_cutoff=0.0).validated()
    with pytest.raises(InputError, match="needs the minimum-zone"):
        AnalysisConfig(flatness_method="minimum_zone", minimum_zone=False).validated()


coords = st.floats(-50, 50, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.tuples(coords, coords, st.floats(-1, 1, allow_nan=False)), min_size=4, max_size=200
    ),
    st.floats(0.05, 20),
)
def test_filtered_flatness_is_bounded_by_the_raw_minimum_zone(pts, cutoff):
    # a cell mean is a convex combination of its points, so it lies in any zone that holds
    # them all: 0 ≤ filtered ≤ raw minimum zone (up to the LP's tolerance)
    a = np.asarray(pts)
    x, y, r = a[:, 0], a[:, 1], a[:, 2]
    f = filtered_flatness(x, y, r, cutoff)
    mz = minimum_zone_flatness(x, y, r)
    assert math.isfinite(f) and 0.0 <= f <= mz + 1e-9 + 1e-7 * mz


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=2, max_size=64),
    st.floats(-1e3, 1e3),
    st.floats(0.01, 100),
)
def test_control_limits_are_bounded_and_equivariant(values, shift, scale):
    lim = control_limits(values)
    x = np.asarray(values)
    assert lim["lcl"] <= lim["centre"] <= lim["ucl"]
    assert x.min() - 1e-9 <= lim["centre"] <= x.max() + 1e-9
    assert 0.0 <= lim["mr_bar"] <= np.ptp(x) + 1e-9 and lim["mr_ucl"] >= lim["mr_bar"]
    assert all(math.isfinite(v) for v in (lim["ucl"], lim["lcl"], lim["mr_ucl"]))
    moved = control_limits(list(x * scale + shift))
    span = max(1.0, float(np.abs(x).max())) * scale + abs(shift)
    assert moved["ucl"] == pytest.approx(lim["ucl"] * scale + shift, abs=1e-9 * span)
    assert moved["mr_bar"] == pytest.approx(lim["mr_bar"] * scale, abs=1e-9 * span)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-1, 1, allow_nan=False), min_size=2, max_size=64),
    st.floats(0.001, 10),
)
def test_cpk_never_exceeds_cp(values, limit):
    c = capability(values, limit, two_sided=True)
    for p, pk in (("cp", "cpk"), ("pp", "ppk")):  # each None only where its σ is 0
        if c[p] is not None:
            assert math.isfinite(c[p]) and c[pk] <= c[p] + 1e-12
    one = capability(values, limit, two_sided=False)
    assert one["cp"] is None and one["pp"] is None and one["lsl"] is None
