"""The batch report page in a real browser: Playwright driving Debian's Chromium
(/usr/bin/chromium, installed by scripts/setup.sh --test; Playwright never downloads one),
offline (a file:// page that loads nothing from the network).

A 32-scan report (the most ``POST /v1/reports`` takes): every row of every per-scan table
is laid out inside the page at 1400 px and in print emulation on A4 landscape, the print
PDF is A4 landscape, every image decodes, and no legend box overlaps its chart's data
area.
"""

from __future__ import annotations

import json
import re
import shutil

import pytest
from report_support import draw_parts, write_parts

from lfd_deburr.reports import AnalysisConfig, build_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
N_SCANS = 32
TOL = {"mean": 0.015, "angle_across": 0.2, "flatness": 0.05}
ROW_TABLES = ("batch", "comparison", "extra", "scans")
#: A4 landscape at CSS 96 px/in less the 10 mm @page margins: (297 − 20) mm, (210 − 20) mm.
A4_LANDSCAPE_PX = (round(277 / 25.4 * 96), round(190 / 25.4 * 96))

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is installed by scripts/setup.sh --test"
)


@pytest.fixture(scope="module")
def report_page(tmp_path_factory):
    d = tmp_path_factory.mktemp("browser")
    scans = write_parts(d / "scans", draw_parts(N_SCANS, seed=3302, small=True))
    build_report(
        scans,
        d / "report",
        AnalysisConfig(tolerances=TOL, export_deviations=False),
        title="32 parts",
        baseline="part-01",
    )
    return d / "report" / "report.html"


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield b
        finally:
            b.close()


# Every row's box, each table's overflow and the page width, measured by the browser.
_LAYOUT = """(ids) => ids.map(id => {
  const t = document.getElementById(id);
  const rows = Array.from(t.tBodies[0].rows).map(r => {
    const b = r.getBoundingClientRect();
    return {left: b.left, right: b.right, height: b.height,
            hidden: getComputedStyle(r).display === 'none' || getComputedStyle(r).visibility === 'hidden'};
  });
  const box = t.parentElement;
  return {id, rows, tableWidth: t.scrollWidth, boxWidth: box.clientWidth,
          page: document.documentElement.clientWidth};
})"""

# Each control chart's legend and data areas (SVG groups by id) as client rectangles.
_CHARTS = """() => Array.from(document.querySelectorAll('figure.control-chart svg')).map(svg => {
  const rect = el => { const b = el.getBoundingClientRect();
                       return {l: b.left, r: b.right, t: b.top, b: b.bottom}; };
  const legend = svg.querySelector('[id$="-legend"]');
  const data = Array.from(svg.querySelectorAll('[id*="-data-"]')).map(rect);
  return {legend: legend ? rect(legend) : null, data};
})"""


def _check_rows_visible(page, where: str):
    for table in page.evaluate(_LAYOUT, list(ROW_TABLES)):
        rows = table["rows"]
        assert len(rows) == N_SCANS, (where, table["id"], len(rows))
        # the whole table fits its box: nothing scrolled off to the right, nothing clipped
        assert table["tableWidth"] <= table["boxWidth"] + 1, (where, table)
        for i, r in enumerate(rows):
            assert not r["hidden"] and r["height"] > 0, (where, table["id"], i)
            assert r["left"] >= -1 and r["right"] <= table["page"] + 1, (where, table["id"], i, r)


def _overlap(a, b) -> bool:
    return a["l"] < b["r"] and b["l"] < a["r"] and a["t"] < b["b"] and b["t"] < a["b"]


def _check_legends(page, where: str):
    charts = page.evaluate(_CHARTS)
    assert len(charts) == len(TOL), where  # an I-MR chart per tolerance (32 ≥ 8 scans)
    for k, c in enumerate(charts):
        assert c["legend"] is not None and len(c["data"]) == 2, (where, k)
        for area in c["data"]:
            assert area["r"] > area["l"] and area["b"] > area["t"]
            assert not _overlap(c["legend"], area), (where, k, c)


def test_every_row_visible_at_1400_px_and_legends_clear_of_the_data(browser, report_page):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(report_page.as_uri())
    page.wait_for_load_state("load")
    doc = json.loads(report_page.with_name("report.json").read_text())
    assert page.inner_text("#summary").startswith(doc["summary"]["text"])  # "n/32 pass"
    _check_rows_visible(page, "screen 1400 px")
    _check_legends(page, "screen 1400 px")
    # every image decoded (a broken data: URI has naturalWidth 0)
    widths = page.evaluate("() => Array.from(document.images).map(i => i.naturalWidth)")
    assert len(widths) == N_SCANS + 2 and min(widths) > 100
    page.close()


def test_every_row_visible_in_print_on_a4_landscape(browser, report_page):
    width, height = A4_LANDSCAPE_PX
    page = browser.new_page(viewport={"width": width, "height": height})
    page.goto(report_page.as_uri())
    page.emulate_media(media="print")
    _check_rows_visible(page, "print A4 landscape")
    _check_legends(page, "print A4 landscape")
    # the page's own @page rule makes the PDF A4 landscape (842 x 595 pt)
    pdf = page.pdf(prefer_css_page_size=True, print_background=True)
    boxes = re.findall(rb"/MediaBox\s*\[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", pdf)
    assert boxes, "no page in the PDF"
    for w, h in boxes:
        assert abs(float(w) - 841.9) < 2 and abs(float(h) - 595.3) < 2, (w, h)
    assert len(boxes) >= 3  # 32 rows in several tables, charts and maps: several pages
    page.close()
