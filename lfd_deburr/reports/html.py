"""A self-contained HTML report: inline CSS, images embedded as base64 data: URIs."""

from __future__ import annotations

import base64
import json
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
"""


def _fmt(value, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if float(value).is_integer() and abs(value) >= 1000:
        return f"{int(value):d}"
    return f"{value:.{digits}f}"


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
            cells.append(
                f'<td>{_fmt(v)}<span class="red {css}">{sign}{_fmt(r, 1)} %</span></td>'
            )
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (
        '<div class="scroll"><table id="comparison">'
        f'<thead>{head}</thead><tbody>{"".join(body)}</tbody></table></div>'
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
        digits = 0 if row.unit == "" else 4
        rows.append(
            f'<tr><td class="stat">{e(row.group)} {e(row.statistic)}</td>'
            f'<td class="stat">{e(row.unit)}</td>'
            + "".join(f"<td>{_fmt(v, digits)}</td>" for v in row.values)
            + "</tr>"
        )
    return (
        f'<div class="scroll"><table id="extra"><thead>{head}</thead>'
        f'<tbody>{"".join(rows)}</tbody></table></div>'
    )


def render_html(
    table: ComparisonTable,
    scans: list[dict],
    images: dict,
    settings: dict,
    created: str,
    version: str,
) -> str:
    """The report page.

    Parameters
    ----------
    table : ComparisonTable
    scans : list of dict
        :meth:`ScanSummary.to_dict` per scan, in column order.
    images : dict
        ``{"height_maps": [(label, png)], "profiles": png, "histogram": png}``.
    settings : dict
        The analysis settings (shown verbatim).
    created, version : str
        Time stamp and library version for the header.

    Returns
    -------
    str
        The whole HTML document.
    """
    e = html.escape
    scan_rows = "".join(
        f"<tr><td class='stat'>{e(s['label'])}</td><td class='stat'><code>{e(s['path'])}</code>"
        f"</td><td>{s['n_points_read']}</td><td>{s['n_points_used']}</td>"
        f"<td class='stat'><code>{e(s['sha256'][:16])}…</code></td></tr>"
        for s in scans
    )
    ref = scans[0]["reference"] if scans else {}
    maps = "".join(
        f"<figure>{_img(png, f'residual height map {label}')}"
        f"<figcaption>Residual height map, {e(label)} (mm; red above, blue below the "
        "reference)</figcaption></figure>"
        for label, png in images["height_maps"]
    )
    floor = "the thesis's “almost flat surface” floor: STD 0.0096 mm, 0.0172° (Table 7.1)"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>Form-error report{(' — ' + e(table.title)) if table.title else ''}</title>
<style>{_CSS}</style></head>
<body>
<h1>Form-error report{(' — ' + e(table.title)) if table.title else ''}</h1>
<p class="meta">lfd-deburr {e(version)} · {e(created)} · units mm and degrees ·
reference: <code>{e(json.dumps(ref))}</code></p>
<h2>Linear and angular error</h2>
{_table_html(table)}
<p class="meta">MEAN, population STD (eq. 7.1) and RMS (eq. 7.2). Angular error: lines
fitted across the scanning direction; positive when the surface rises toward +x.
Under each value: its reduction against the first column, 100·(|first| − |value|)/|first| (positive is better). For comparison, {floor}.</p>
<h2>Flatness and areal parameters</h2>
{_extra_html(table)}
<h2>Profiles</h2>
<figure>{_img(images["profiles"], "delta and theta profiles")}
<figcaption>δ(y): mean error per y bin; θ(y): angle of that bin's line fit.</figcaption></figure>
<h2>Error distribution</h2>
<figure>{_img(images["histogram"], "error histogram")}</figure>
<h2>Residual height maps</h2>
{maps}
<h2>Scans</h2>
<table id="scans"><thead><tr><th class="left">Label</th><th class="left">File</th>
<th>Points read</th><th>Points used</th><th class="left">SHA-256</th></tr></thead>
<tbody>{scan_rows}</tbody></table>
<h2>Settings</h2>
<pre>{e(_pretty(settings))}</pre>
</body></html>
"""


def _pretty(settings: dict) -> str:
    return json.dumps(settings, indent=2, sort_keys=True)
