"""A self-contained HTML report: inline CSS, images embedded as base64 data: URIs."""

from __future__ import annotations

import base64
import html
import math

from lfd_deburr.reports.spc import MIN_CHART_SCANS
from lfd_deburr.reports.tables import ComparisonTable

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:1.5rem auto;
max-width:1360px;color:#1d2330;padding:0 1rem}
h1{font-size:1.5rem;margin-bottom:.2rem} h2{font-size:1.15rem;margin-top:2rem;
border-bottom:1px solid #d5dae3;padding-bottom:.2rem}
.meta{color:#5a6272;font-size:.9rem}
p.summary{font-size:1.1rem;margin:.8rem 0}
table{border-collapse:collapse;margin:.8rem 0;font-size:.85rem}
th,td{border:1px solid #c4cad6;padding:.2rem .45rem;text-align:right}
th{background:#eef1f6} td.group,td.stat,th.left{text-align:left}
span.red{display:block;font-size:.75rem;color:#5a6272}
span.better{color:#146c2e} span.worse{color:#a4221b} div.scroll{overflow-x:auto}
figure{margin:1rem 0} figure img,figure svg{max-width:100%;height:auto;border:1px solid #e1e5ec}
figcaption{font-size:.85rem;color:#5a6272}
div.maps{display:grid;grid-template-columns:repeat(2,minmax(0,1fr));gap:.6rem}
div.maps figure{margin:0}
code{font-size:.85rem}
td.pass,b.pass{color:#146c2e} td.fail,b.fail{color:#a4221b} tr.fail td.label{font-weight:700}
div.warn{border:1px solid #d9a400;background:#fff8e1;padding:.4rem .8rem;margin:1rem 0}
@page{size:A4 landscape;margin:10mm}
@media print{
 body{max-width:none;margin:0;padding:0;font-size:8pt}
 h2{break-after:avoid;margin-top:1rem} table{font-size:7pt;margin:.4rem 0}
 th,td{padding:.1rem .25rem}
 div.scroll{overflow:visible} thead{display:table-header-group}
 tr,figure{break-inside:avoid} div.maps{grid-template-columns:repeat(3,minmax(0,1fr))}
 div.warn{break-inside:avoid}
}
"""


def _fmt(value, digits: int = 4) -> str:
    """``value`` to ``digits`` significant digits (no exponent for ordinary magnitudes)."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    v = float(value)
    if v == 0.0:
        return "0"
    text = f"{v:.{digits}g}"
    if "e" in text and 1e-4 <= abs(v) < 1e6:
        text = f"{float(text):f}".rstrip("0").rstrip(".")
    return text


def _count(value) -> str:
    return "—" if value is None else f"{int(value):,}".replace(",", "\u202f")


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _label_cells(scans: list[dict], i: int) -> str:
    e = html.escape
    s = scans[i]
    return (
        f"<td>{s.get('scan', i + 1)}</td><td class='stat label'>{e(s['label'])}</td>"
        f"<td class='stat'>{e(s['source'])}</td>"
    )


_SCAN_HEAD = '<th>#</th><th class="left">Label</th><th class="left">Dataset / scan</th>'


def _rows_table(table_id: str, rows_of, table: ComparisonTable, scans, show) -> str:
    """A table of ``rows_of`` (TableRows) with one row per scan: the rows become columns;
    under each value its reduction against the baseline, when one is named."""
    e = html.escape
    head = _SCAN_HEAD + "".join(
        f"<th>{e(r.group)}<br>{e(r.statistic)}{(' [' + e(r.unit) + ']') if r.unit else ''}</th>"
        for r in rows_of
    )
    body = []
    for i in range(len(table.labels)):
        cells = []
        for r in rows_of:
            v, red = r.values[i], r.reductions[i]
            extra = ""
            if table.baseline is not None and table.labels[i] != table.baseline:
                css = "" if red is None else ("better" if red > 0 else "worse")
                sign = "" if red is None or red < 0 else "+"
                text = "—" if red is None else f"{red:.1f}"
                extra = f'<span class="red {css}">{sign}{text} %</span>'
            cells.append(f"<td>{show(r)(v)}{extra}</td>")
        body.append(f"<tr>{_label_cells(scans, i)}{''.join(cells)}</tr>")
    return (
        f'<div class="scroll"><table id="{table_id}"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _table_html(table: ComparisonTable, scans) -> str:
    """MEAN/STD/RMS of the linear error and the angles: one row per scan."""
    return _rows_table("comparison", table.rows, table, scans, lambda r: _fmt)


def _extra_html(table: ComparisonTable, scans) -> str:
    return _rows_table(
        "extra", table.extra_rows, table, scans, lambda r: _count if r.unit == "" else _fmt
    )


def _batch_html(table: ComparisonTable, scans: list[dict]) -> str:
    """The batch table: one row per scan, its value and PASS/FAIL per tolerance and
    overall (without tolerances: the main metrics)."""
    e = html.escape
    tol_rows = list(table.tolerance_rows)
    if tol_rows:
        head = _SCAN_HEAD + "".join(
            f"<th>{e(r.key)}<br>≤ {_fmt(r.limit)} {e(r.unit)}</th>"
            if r.limit is not None
            else "<th>Overall</th>"
            for r in tol_rows
        )
    else:
        head = _SCAN_HEAD + "<th>MEAN e [mm]</th><th>RMS e [mm]</th><th>MEAN angle [deg]</th>"
    body = []
    for i, s in enumerate(scans):
        cells = []
        ok_all = None
        for r in tol_rows:
            ok = r.passes[i]
            word = "PASS" if ok else "FAIL"
            if r.limit is None:
                ok_all = ok
                cells.append(f'<td class="{word.lower()} verdict"><b>{word}</b></td>')
            else:
                cells.append(f'<td class="{word.lower()}">{_fmt(r.values[i])} <b>{word}</b></td>')
        if not tol_rows:
            m = s["metrics"]
            cells = [
                f"<td>{_fmt(m['linear']['mean'])}</td><td>{_fmt(m['linear']['rms'])}</td>"
                f"<td>{_fmt(m['angular']['mean'])}</td>"
            ]
        css = "" if ok_all is None else (" class='pass'" if ok_all else " class='fail'")
        body.append(f"<tr{css}>{_label_cells(scans, i)}{''.join(cells)}</tr>")
    return (
        f'<div class="scroll"><table id="batch"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>"
    )


def _summary_html(summary: dict) -> str:
    e = html.escape
    worst = "; ".join(
        f"{e(k)}: {e(w['label'])} ({_fmt(w['value'])} {e(w['unit'])})"
        for k, w in summary["worst"].items()
    )
    failing = ""
    if summary["failing"]:
        failing = " — failing: " + ", ".join(e(x) for x in summary["failing"])
    return (
        f'<p class="summary" id="summary"><b>{e(summary["text"])}</b>{failing}</p>'
        f'<p class="meta" id="worst">Worst scan per metric (largest |value|): {worst}</p>'
    )


def _statistics_html(statistics: list[dict]) -> str:
    e = html.escape
    head = (
        '<th class="left">Metric</th><th class="left">Unit</th><th>n</th><th>Mean</th>'
        "<th>σ</th><th>Min</th><th>Max</th><th>Tolerance</th><th>Pass</th><th>Cp</th>"
        "<th>Cpk</th><th>Pp</th><th>Ppk</th>"
    )
    rows = []
    for r in statistics:
        if not r["n"]:
            continue
        tol = "—"
        if "tolerance" in r:
            tol = (
                f"±{_fmt(r['tolerance'])}" if r["lsl"] is not None else f"≤ {_fmt(r['tolerance'])}"
            )
        passes = f"{r['n_pass']}/{r['n_pass'] + r['n_fail']}" if "tolerance" in r else "—"
        cap = [_fmt(r.get(k), 3) for k in ("cp", "cpk", "pp", "ppk")]
        rows.append(
            f'<tr><td class="stat">{e(r["name"])} <code>{e(r["metric"])}</code></td>'
            f'<td class="stat">{e(r["unit"])}</td><td>{r["n"]}</td><td>{_fmt(r["mean"])}</td>'
            f"<td>{_fmt(r['sigma'])}</td>"
            f"<td>{_fmt(r['min'])} <span class='red'>{e(r['min_label'])}</span></td>"
            f"<td>{_fmt(r['max'])} <span class='red'>{e(r['max_label'])}</span></td>"
            f"<td>{tol}</td><td>{passes}</td>" + "".join(f"<td>{c}</td>" for c in cap) + "</tr>"
        )
    return (
        f'<div class="scroll"><table id="statistics"><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(rows)}</tbody></table></div>"
    )


_SETTING_NAMES = {
    "corners": ("ROI corners r1..r4", "mm"),
    "scan_direction": ("scanning direction", ""),
    "z_margin": ("ROI half-height about the corners' plane", "mm"),
    "outlier_neighbours": ("outlier removal: neighbours", ""),
    "outlier_std_ratio": ("outlier removal: std ratio", ""),
    "voxel_size": ("voxel down-sampling edge", "mm"),
    "bin_width": ("y-bin width of δ(y), θ(y)", "mm"),
    "bin_origin": ("y-bin origin", "mm"),
    "line_width": ("line width for the angle across", "mm"),
    "column_width": ("column width for the angle along", "mm"),
    "desired_angle": ("desired angle across", "deg"),
    "minimum_zone": ("minimum-zone flatness of the raw points", ""),
    "flatness_method": ("flatness a tolerance is checked against", ""),
    "flatness_cutoff": ("cell side (cut-off) of the filtered flatness", "mm"),
    "units": ("units of the scan files", ""),
    "strict": ("refuse scans with NaN/inf points", ""),
    "export_deviations": ("per-point deviation PLY files", ""),
}


def _value_text(value) -> str:
    if value is None:
        return "off"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        return _fmt(value)
    if isinstance(value, (list, tuple)):
        if value and isinstance(value[0], (list, tuple)):
            return "; ".join("(" + ", ".join(_fmt(v) for v in p) + ")" for p in value)
        return "(" + ", ".join(_value_text(v) for v in value) + ")"
    return str(value)


def _reference_text(ref: dict) -> str:
    kind = ref.get("type")
    if kind == "plane":
        src = ref.get("source", "given")
        how = {
            "given": "given",
            "lsq": "least-squares fit to the cleaned scan",
            "ransac": "RANSAC fit to the cleaned scan",
        }.get(src, src)

        def term(v, suffix):
            sign = "−" if v < 0 else "+"
            return f" {sign} {_fmt(abs(v))}{suffix}"

        return (
            f"plane z = {_fmt(ref['a'])}·x{term(ref['b'], '·y')}{term(ref['c'], '')} mm ({how})"
        ).replace("= -", "= −")
    if kind == "fit":
        region = ref.get("region")
        where = (
            "the whole cleaned scan"
            if region is None
            else (
                f"x {_fmt(region[0])}…{_fmt(region[1])}, y {_fmt(region[2])}…{_fmt(region[3])} mm"
            )
        )
        return f"plane fitted per scan ({ref.get('method')}) on {where}"
    if kind == "mesh":
        from pathlib import Path

        icp = f", ICP {ref.get('icp_method')}" if ref.get("icp") else ""
        return f"CAD mesh {Path(str(ref.get('path'))).name}{icp}"
    return str(ref)


def _settings_html(settings: dict) -> str:
    e = html.escape
    rows = [
        f'<tr><td class="stat">reference</td><td class="stat">'
        f'{e(_reference_text(settings.get("reference") or {}))}</td><td class="stat"></td></tr>'
    ]
    for key, (name, unit) in _SETTING_NAMES.items():
        if key not in settings:
            continue
        value = settings[key]
        if key in ("outlier_std_ratio",) and settings.get("outlier_neighbours") is None:
            continue
        text = _value_text(value)
        if value is None and key in ("line_width", "column_width"):
            text = (
                "the scanner's own lines"
                if key == "line_width"
                else "the scanner's own columns, else the y-bin width"
            )
        if value is None and key == "scan_direction":
            text = "r4 → r2 of the corners, else +y"
        if value is None and key in ("corners", "z_margin"):
            text = "whole scan" if key == "corners" else "unbounded"
        rows.append(
            f'<tr><td class="stat">{e(name)}</td><td class="stat">{e(text)}</td>'
            f'<td class="stat">{e(unit)}</td></tr>'
        )
    tol = settings.get("tolerances") or {}
    if tol:
        from lfd_deburr.reports.analysis import TOLERANCES

        for key, limit in tol.items():
            desc, unit = TOLERANCES[key]
            rows.append(
                f'<tr><td class="stat">tolerance: {e(desc)}</td><td class="stat">≤ '
                f'{_fmt(limit)}</td><td class="stat">{e(unit)}</td></tr>'
            )
    return (
        '<table id="settings"><thead><tr><th class="left">Setting</th><th class="left">'
        'Value</th><th class="left">Unit</th></tr></thead><tbody>'
        + "".join(rows)
        + "</tbody></table>"
    )


def render_html(table: ComparisonTable, document: dict, images: dict, version: str) -> str:
    """The report page: one row per scan throughout, printable on A4 landscape.

    Parameters
    ----------
    table : ComparisonTable
    document : dict
        The report document (``report.json``): ``scans`` (:meth:`ScanSummary.to_dict`
        with ``scan``, ``dataset_id``, ``deviation_file``), ``summary``, ``statistics``,
        ``settings``, ``created``, ``warnings``.
    images : dict
        ``{"height_maps": [(label, png)], "deviation_scale": mm, "profiles": png,
        "histogram": png, "control_charts": [(metric, svg)], "removal_maps": [...],
        "removal_scale": mm}``.
    version : str
        Library version for the header.

    Returns
    -------
    str
        The whole HTML document.
    """
    e = html.escape
    scans, settings, created = document["scans"], document["settings"], document["created"]
    warnings = document.get("warnings")

    def verdict(s):
        t = s.get("tolerance")
        if t is None:
            return "—"
        word = "PASS" if t["pass"] else "FAIL"
        return f'<b class="{word.lower()}">{word}</b>'

    scan_rows = "".join(
        f"<tr>{_label_cells(scans, i)}"
        f"<td>{_count(s['counts']['read'])}</td><td>{_count(s['counts']['non_finite'])}</td>"
        f"<td>{_count(s['counts']['outside_roi'])}</td><td>{_count(s['counts']['outliers'])}</td>"
        f"<td>{_count(s['counts']['merged_by_voxel'])}</td><td>{_count(s['n_points_used'])}</td>"
        f"<td class='stat'>{e(s.get('deviation_file') or '—')}</td>"
        f"<td class='verdict'>{verdict(s)}</td>"
        f"<td class='stat'><code>{e(s['sha256'][:12])}…</code></td></tr>"
        for i, s in enumerate(scans)
    )
    refs = "".join(
        f"<tr><td class='stat'>{e(s['label'])}</td><td class='stat'>"
        f"{e(_reference_text(s['reference']))}</td></tr>"
        for s in scans
    )
    vmax = images.get("deviation_scale", 0.0)
    scale = (
        f"Colour scale (the same for every scan): blue −{_fmt(vmax)} mm (below the "
        f"reference) — white 0 — red +{_fmt(vmax)} mm (material left above it); "
        "diverging map RdBu, each cell the mean e of its points, grey where no point fell."
    )
    maps = "".join(
        f"<figure class='deviation-map'>{_img(png, f'deviation map {label}')}"
        f"<figcaption>{e(label)}</figcaption></figure>"
        for label, png in images["height_maps"]
    )
    removal = ""
    if images.get("removal_maps"):
        rmax = images.get("removal_scale", 0.0)
        rscale = (
            f"Colour scale (the same for every comparison): red +{_fmt(rmax)} mm "
            f"(material removed) — white 0 — blue −{_fmt(rmax)} mm (surface higher "
            "after than before); each cell the mean r of its points."
        )
        removal = (
            "<h2>Material removed (before → after)</h2>"
            f'<p class="meta">r = z_before − z_after (mm), the height of the before surface '
            f"from a least-squares plane through its 8 nearest points. {e(rscale)}</p>"
            '<div class="maps">'
            + "".join(
                f"<figure class='removal-map'>{_img(png, f'material removed {label}')}"
                f"<figcaption>{e(label)}, before scan {e(bsrc)}</figcaption></figure>"
                for label, bsrc, png in images["removal_maps"]
            )
            + "</div>"
            + (
                '<p class="meta">Its statistics are the "Material removed" columns of the '
                "extremes table above.</p>"
            )
        )
    warn = ""
    if warnings:
        warn = (
            '<div class="warn" id="warnings"><b>Warnings</b><ul>'
            + "".join(f"<li>{e(w)}</li>" for w in warnings)
            + "</ul></div>"
        )
    charts = images.get("control_charts") or []
    chart_html = (
        "".join(
            f"<figure class='control-chart' data-metric='{e(metric)}'>{svg}</figure>"
            for metric, svg in charts
        )
        + '<p class="meta">Individual values in report order with centre x̄ and limits '
        "x̄ ± 2.66·MR̄; moving ranges |x_i − x_(i−1)| with MR̄ and 3.267·MR̄ (AIAG I-MR "
        "constants). A ringed point lies outside the limits.</p>"
        if charts
        else f'<p class="meta">Drawn from {MIN_CHART_SCANS} scans on (this report has '
        f"{len(scans)}).</p>"
    )
    floor = (
        "published reference values for an “almost flat surface” (the best surface the "
        "original cell achieved): STD 0.0096 mm and 0.0172°"
    )
    baseline = table.baseline
    reductions = (
        f"Under each value: its reduction against the baseline {e(baseline)}, "
        "100·(|baseline| − |value|)/|baseline| (positive is better)."
        if baseline is not None
        else "No baseline named, so no reductions (name one with "
        '<code>"baseline": "&lt;label&gt;"</code> or <code>--baseline LABEL</code>).'
    )
    method = settings.get("flatness_method", "minimum_zone")
    title = (" — " + e(table.title)) if table.title else ""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>Form-error report{title}</title>
<style>{_CSS}</style></head>
<body>
<h1>Form-error report{title}</h1>
<p class="meta">lfd-deburr {e(version)} · {e(created)} · {len(scans)} scan(s) · lengths in
mm, angles in degrees · numbers to 4 significant digits (full precision in report.json)</p>
{_summary_html(document["summary"])}
{warn}
<h2>Results per scan</h2>
{_batch_html(table, scans)}
<h2>Batch statistics</h2>
{_statistics_html(document["statistics"])}
<p class="meta">σ: sample standard deviation (n − 1). Cp, Cpk from the within-batch
σ̂ = MR̄/1.128 of the moving ranges, Pp, Ppk from σ. A tolerance on a MEAN (|MEAN| ≤ T)
is two-sided on the signed MEAN (−T…+T); largest |e| and flatness are one-sided (≤ T:
Cp and Pp undefined, shown —). Flatness here is the <code>{e(method)}</code> flatness.</p>
<h2>Control charts</h2>
{chart_html}
<h2>Linear and angular error</h2>
{_table_html(table, scans)}
<p class="meta">MEAN, population STD and RMS. Angle across the feed: lines fitted across
the scanning direction, positive when the surface rises toward +x. Angle along the feed:
lines fitted along it (tilt about x), positive when the surface rises toward +y.
{reductions} For comparison, {floor}.</p>
<h2>Extremes, flatness and areal parameters</h2>
{_extra_html(table, scans)}
<p class="meta">Max and min are signed; percentiles P0.1…P99.9 of e by linear
interpolation. Flatness is measured along z: peak-to-valley about the least-squares plane,
the minimum zone of every point (narrowest pair of parallel planes holding them all), and
the filtered flatness: the minimum zone of e averaged over square cells of side
{_fmt(settings.get("flatness_cutoff"))} mm, so roughness below that cut-off does not count
as form.</p>
<h2>Deviation maps</h2>
<p class="meta">Deviation e = z − z_ref (mm) of each scan. {e(scale)}</p>
<div class="maps">{maps}</div>
{removal}
<h2>Profiles</h2>
<figure>{_img(images["profiles"], "delta and theta profiles, one panel per scan")}
<figcaption>δ(y): mean error per y bin; θ(y): angle of that bin's line fit; one panel
per scan on shared axes.</figcaption></figure>
<h2>Error distribution</h2>
<figure>{_img(images["histogram"], "error histograms, one panel per scan")}</figure>
<h2>Scans</h2>
<div class="scroll"><table id="scans"><thead><tr>{_SCAN_HEAD}
<th>Points read</th><th>Non-finite dropped</th><th>Outside ROI</th>
<th>Outliers removed</th><th>Merged by voxel</th><th>Points used</th>
<th class="left">Deviation PLY</th><th>Result</th><th class="left">SHA-256</th></tr></thead>
<tbody>{scan_rows}</tbody></table></div>
<p class="meta">Each deviation PLY holds the points used (mm) with the scalar field
<code>deviation</code> (e, mm), which CloudCompare opens as a scalar field.</p>
<h2>Reference</h2>
<table id="reference"><tbody>{refs}</tbody></table>
<h2>Settings</h2>
{_settings_html(settings)}
</body></html>
"""
