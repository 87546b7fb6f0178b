"""A self-contained HTML report: inline CSS, images embedded as base64 data: URIs."""

from __future__ import annotations

import base64
import html
import math

from lfd_deburr.reports.tables import ComparisonTable

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2rem auto;
max-width:1000px;color:#1d2330;padding:0 1rem}
h1{font-size:1.5rem;margin-bottom:.2rem} h2{font-size:1.15rem;margin-top:2rem;
border-bottom:1px solid #d5dae3;padding-bottom:.2rem}
.meta{color:#5a6272;font-size:.9rem}
table{border-collapse:collapse;margin:.8rem 0;font-size:.92rem}
th,td{border:1px solid #c4cad6;padding:.3rem .6rem;text-align:right}
th{background:#eef1f6} td.group,td.stat,th.left{text-align:left}
td.profile{text-align:center;font-weight:600;background:#f7f8fb}
span.red{display:block;font-size:.78rem;color:#5a6272}
span.better{color:#146c2e} span.worse{color:#a4221b} div.scroll{overflow-x:auto}
figure{margin:1rem 0} figure img{max-width:100%;border:1px solid #e1e5ec}
figcaption{font-size:.85rem;color:#5a6272}
code{font-size:.85rem}
td.pass,b.pass{color:#146c2e} td.fail,b.fail{color:#a4221b}
div.warn{border:1px solid #d9a400;background:#fff8e1;padding:.4rem .8rem;margin:1rem 0}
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


def _table_html(table: ComparisonTable) -> str:
    """Thesis layout: one column per process; each later column shows its % reduction."""
    e = html.escape
    head = (
        '<tr><th class="left">Profile</th><th class="left" colspan="2">Error Type</th>'
        + "".join(f"<th>{e(label)}</th>" for label in table.labels)
        + "</tr>"
    )
    body = []
    n = len(table.rows)
    for i, row in enumerate(table.rows):
        cells = []
        if i == 0:
            cells.append(f'<td class="profile" rowspan="{n}">{e(table.title or "—")}</td>')
        if i % 3 == 0:
            unit = "°" if row.unit == "deg" else row.unit
            cells.append(f'<td class="group" rowspan="3">{e(row.group)} [{e(unit)}]</td>')
        cells.append(f'<td class="stat">{e(row.statistic)}</td>')
        for j, (v, r) in enumerate(zip(row.values, row.reductions)):
            if j == 0:
                cells.append(f"<td>{_fmt(v)}</td>")
                continue
            css = "" if r is None else ("better" if r > 0 else "worse")
            sign = "" if r is None or r < 0 else "+"
            red = "—" if r is None else f"{r:.1f}"
            cells.append(f'<td>{_fmt(v)}<span class="red {css}">{sign}{red} %</span></td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (
        '<div class="scroll"><table id="comparison">'
        f"<thead>{head}</thead><tbody>{''.join(body)}</tbody></table></div>"
    )


def _extra_html(table: ComparisonTable) -> str:
    e = html.escape
    head = (
        '<tr><th class="left">Metric</th><th class="left">Unit</th>'
        + "".join(f"<th>{e(label)}</th>" for label in table.labels)
        + "</tr>"
    )
    rows = []
    for row in table.extra_rows:
        show = _count if row.unit == "" else _fmt
        rows.append(
            f'<tr><td class="stat">{e(row.group)} {e(row.statistic)}</td>'
            f'<td class="stat">{e(row.unit)}</td>'
            + "".join(f"<td>{show(v)}</td>" for v in row.values)
            + "</tr>"
        )
    return (
        f'<div class="scroll"><table id="extra"><thead>{head}</thead>'
        f"<tbody>{''.join(rows)}</tbody></table></div>"
    )


def _tolerance_html(table: ComparisonTable) -> str:
    e = html.escape
    if not table.tolerance_rows:
        return (
            '<p class="meta">No tolerances given: no PASS/FAIL (set them with '
            "<code>--tolerance NAME=LIMIT</code> or <code>AnalysisConfig.tolerances</code>).</p>"
        )
    head = (
        '<tr><th class="left">Tolerance</th><th>Limit</th><th class="left">Unit</th>'
        + "".join(f"<th>{e(label)}</th>" for label in table.labels)
        + "</tr>"
    )
    rows = []
    for row in table.tolerance_rows:
        cells = []
        for v, ok in zip(row.values, row.passes):
            word = "PASS" if ok else "FAIL"
            shown = "" if row.limit is None else f"{_fmt(v)} "
            cells.append(f'<td class="{word.lower()}">{shown}<b>{word}</b></td>')
        limit = "" if row.limit is None else f"≤ {_fmt(row.limit)}"
        name = "Overall" if row.limit is None else row.description
        rows.append(
            f'<tr><td class="stat">{e(name)}</td><td>{limit}</td>'
            f'<td class="stat">{e(row.unit)}</td>{"".join(cells)}</tr>'
        )
    return (
        f'<div class="scroll"><table id="tolerances"><thead>{head}</thead>'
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
    "minimum_zone": ("minimum-zone flatness", ""),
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


def render_html(
    table: ComparisonTable,
    scans: list[dict],
    images: dict,
    settings: dict,
    created: str,
    version: str,
    warnings: list | None = None,
) -> str:
    """The report page.

    Parameters
    ----------
    table : ComparisonTable
    scans : list of dict
        :meth:`ScanSummary.to_dict` per scan (with ``deviation_file``), in column order.
    images : dict
        ``{"height_maps": [(label, png)], "deviation_scale": mm, "profiles": png,
        "histogram": png}``.
    settings : dict
        The analysis settings (shown as a table).
    created, version : str
        Time stamp and library version for the header.
    warnings : list of str, optional
        Shown in a box at the top (e.g. non-finite points dropped).

    Returns
    -------
    str
        The whole HTML document.
    """
    e = html.escape

    def verdict(s):
        t = s.get("tolerance")
        if t is None:
            return "—"
        word = "PASS" if t["pass"] else "FAIL"
        return f'<b class="{word.lower()}">{word}</b>'

    scan_rows = "".join(
        f"<tr><td class='stat'>{e(s['label'])}</td><td class='stat'>{e(s['source'])}</td>"
        f"<td>{_count(s['counts']['read'])}</td><td>{_count(s['counts']['non_finite'])}</td>"
        f"<td>{_count(s['counts']['outside_roi'])}</td><td>{_count(s['counts']['outliers'])}</td>"
        f"<td>{_count(s['counts']['merged_by_voxel'])}</td><td>{_count(s['n_points_used'])}</td>"
        f"<td class='stat'>{e(s.get('deviation_file') or '—')}</td>"
        f"<td class='verdict'>{verdict(s)}</td>"
        f"<td class='stat'><code>{e(s['sha256'][:16])}…</code></td></tr>"
        for s in scans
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
        f"<figcaption>Deviation map, {e(label)}: e = z − z_ref (mm). {e(scale)}</figcaption>"
        "</figure>"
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
            + "".join(
                f"<figure class='removal-map'>{_img(png, f'material removed {label}')}"
                f"<figcaption>Material removed, {e(label)}: r = z_before − z_after (mm), "
                f"before scan {e(bsrc)}, height of the before surface from a least-squares "
                f"plane through its 8 nearest points. {e(rscale)}</figcaption></figure>"
                for label, bsrc, png in images["removal_maps"]
            )
            + (
                '<p class="meta">Its statistics are the "Material removed" rows of the table '
                "above.</p>"
            )
        )
    warn = ""
    if warnings:
        warn = (
            '<div class="warn" id="warnings"><b>Warnings</b><ul>'
            + "".join(f"<li>{e(w)}</li>" for w in warnings)
            + "</ul></div>"
        )
    floor = (
        "published reference values for an “almost flat surface” (the best surface the "
        "original cell achieved): STD 0.0096 mm and 0.0172°"
    )
    title = (" — " + e(table.title)) if table.title else ""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>Form-error report{title}</title>
<style>{_CSS}</style></head>
<body>
<h1>Form-error report{title}</h1>
<p class="meta">lfd-deburr {e(version)} · {e(created)} · lengths in mm, angles in degrees ·
numbers to 4 significant digits (full precision in report.json)</p>
{warn}
<h2>Pass / fail</h2>
{_tolerance_html(table)}
<h2>Linear and angular error</h2>
{_table_html(table)}
<p class="meta">MEAN, population STD and RMS. Angle across the feed: lines fitted across
the scanning direction, positive when the surface rises toward +x. Angle along the feed:
lines fitted along it (tilt about x), positive when the surface rises toward +y.
Under each value: its reduction against the first column, 100·(|first| − |value|)/|first|
(positive is better). For comparison, {floor}.</p>
<h2>Extremes, flatness and areal parameters</h2>
{_extra_html(table)}
<p class="meta">Max and min are signed; percentiles P0.1…P99.9 of e by linear
interpolation. Flatness is measured along z: peak-to-valley about the least-squares plane,
and the minimum zone (narrowest pair of parallel planes holding every point).</p>
<h2>Deviation maps</h2>
{maps}
{removal}
<h2>Profiles</h2>
<figure>{_img(images["profiles"], "delta and theta profiles")}
<figcaption>δ(y): mean error per y bin; θ(y): angle of that bin's line fit.</figcaption></figure>
<h2>Error distribution</h2>
<figure>{_img(images["histogram"], "error histogram")}</figure>
<h2>Scans</h2>
<div class="scroll"><table id="scans"><thead><tr><th class="left">Label</th>
<th class="left">Scan</th><th>Points read</th><th>Non-finite dropped</th><th>Outside ROI</th>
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
