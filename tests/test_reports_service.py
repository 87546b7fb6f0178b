"""A batch report through the service over a real uvicorn socket (SQLite and the real
PostgreSQL): 10 parts uploaded as scan datasets, ``POST /v1/reports`` with analysis
settings, tolerances and a named baseline; the document's one row per scan, pass count
and statistics, the long CSV at ``?layout=long``, and every bad setting refused by name."""

from __future__ import annotations

import csv
import io
import json

import httpx
import pytest
from report_support import draw_parts, part_points
from service_support import auth, serve_for_module, wait_job

from lfd_deburr.metrology import write_scan
from lfd_deburr.reports.spc import BATCH_METRICS, LONG_COLUMNS

N = 10
TOL = {"mean": 0.015, "angle_across": 0.2, "flatness": 0.05}
ANALYSIS = {
    "crop": {"corners": [[8, 0, 0], [0, 40, 0], [8, 40, 0], [0, 0, 0]], "z_margin": 1.0},
    "outliers": {"neighbours": 8, "std_ratio": 3.0},
    "flatness": {"method": "filtered", "cutoff": 2.0},
}


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def server(request, tmp_path_factory):
    yield from serve_for_module(request.param, tmp_path_factory, "batch", job_warm_up=False)


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as c:
        yield c


@pytest.fixture(scope="module")
def datasets(client, tmp_path_factory):
    d = tmp_path_factory.mktemp("parts")
    ids = []
    for p in draw_parts(N, seed=3303, small=True):
        scan = write_scan(d / f"{p.label}.ply", part_points(p))
        manifest = {
            "format": "lfd-deburr/dataset@1",
            "kind": "scan",
            "name": p.label,
            "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
            "scan": "scan.ply",
        }
        r = client.post(
            "/v1/datasets",
            data={"manifest": json.dumps(manifest)},
            files=[("files", ("scan.ply", scan.read_bytes()))],
        )
        assert r.status_code == 201, r.text
        ids.append((p.label, r.json()["id"]))
    return ids


def _body(datasets, **extra) -> dict:
    scans = [{"dataset_id": i, "label": label} for label, i in datasets]
    return {"scans": scans, "tolerances": TOL, "analysis": ANALYSIS, **extra}


@pytest.fixture(scope="module")
def report(client, datasets):
    r = client.post("/v1/reports", json=_body(datasets, baseline="part-03", title="batch"))
    assert r.status_code == 202, r.text
    doc = wait_job(client, f"/v1/reports/{r.json()['id']}")
    assert doc["status"] == "ready", doc
    return doc


def test_the_document_has_one_row_per_scan_the_pass_count_and_statistics(report, datasets):
    doc = report["result"]
    assert [(s["label"], s["dataset_id"]) for s in doc["scans"]] == datasets
    assert [s["scan"] for s in doc["scans"]] == list(range(1, N + 1))
    passes = [s["tolerance"]["pass"] for s in doc["scans"]]
    assert doc["summary"]["n_pass"] == sum(passes) and doc["summary"]["n_scans"] == N
    assert doc["summary"]["text"] == f"{sum(passes)}/{N} pass"
    stats = {r["metric"]: r for r in doc["statistics"]}
    assert set(stats) == {m.key for m in BATCH_METRICS}
    assert stats["linear.mean"]["n_pass"] + stats["linear.mean"]["n_fail"] == N
    assert stats["linear.mean"]["cpk"] is not None and stats["flatness"]["cp"] is None
    assert stats["linear.mean"]["chart"] is not None  # 10 ≥ 8 scans: I-MR limits
    # the settings reached the analysis: ROI, outliers and the 2 mm flatness cells
    st = doc["settings"]
    assert st["outlier_neighbours"] == 8 and st["z_margin"] == 1.0
    assert st["flatness_method"] == "filtered" and st["flatness_cutoff"] == 2.0
    assert all(s["metrics"]["flatness"]["filter_cutoff"] == 2.0 for s in doc["scans"])
    assert all(s["roi"] is not None for s in doc["scans"])
    # reductions against the named baseline only
    assert doc["baseline"] == "part-03"
    mean = doc["table"]["rows"][0]
    assert mean["reduction_pct"][2] is None
    assert all(r is not None for i, r in enumerate(mean["reduction_pct"]) if i != 2)


def test_the_long_csv_is_one_row_per_scan_and_metric(client, report, datasets):
    rid = report["id"]
    r = client.get(f"/v1/reports/{rid}.csv", params={"layout": "long"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert tuple(rows[0]) == LONG_COLUMNS
    assert len(rows) == N * (len(BATCH_METRICS) + 1)
    overall = [r for r in rows if r["metric"] == "overall"]
    assert [(r["label"], r["dataset_id"]) for r in overall] == datasets
    doc = report["result"]
    assert [r["pass"] == "PASS" for r in overall] == [s["tolerance"]["pass"] for s in doc["scans"]]
    flat = [r for r in rows if r["metric"] == "flatness"]
    assert {r["tolerance"] for r in flat} == {"0.05"}
    for r, s in zip(flat, doc["scans"]):
        assert float(r["value"]) == s["tolerance"]["checks"]["flatness"]["value"]
    wide = client.get(f"/v1/reports/{rid}.csv").text.splitlines()[0].split(",")
    assert wide[3 : 3 + N] == [label for label, _ in datasets]
    assert client.get(f"/v1/reports/{rid}.csv", params={"layout": "tall"}).json()["field"] == (
        "layout"
    )
    page = client.get(f"/v1/reports/{rid}.html").text
    body = page.split('<table id="batch">')[1].split("</table>")[0]
    assert body.count("<tr") == N + 1


@pytest.mark.parametrize(
    "change, field",
    [
        ({"baseline": "part-99"}, "baseline"),
        ({"analysis": {"voxel": -1.0}}, "analysis.voxel"),
        ({"analysis": {"voxel": "0.1"}}, "analysis.voxel"),
        ({"analysis": {"flatness": {"method": "best"}}}, "analysis.flatness.method"),
        ({"analysis": {"flatness": {"cutoff": 0}}}, "analysis.flatness.cutoff"),
        ({"analysis": {"outliers": {"neighbours": 1}}}, "analysis.outliers.neighbours"),
        ({"analysis": {"outliers": {"std_ratio": 2.0}}}, "analysis.outliers.neighbours"),
        ({"analysis": {"crop": {"corners": [[0, 0, 0]] * 3}}}, "analysis.crop.corners"),
        # four corners on one line span no area: found by the library, named by the API
        ({"analysis": {"crop": {"corners": [[0, 0, 0]] * 4}}}, "analysis.crop.corners"),
        ({"analysis": {"filter": "gauss"}}, "analysis.filter"),
    ],
)
def test_bad_settings_are_refused_by_name(client, datasets, change, field):
    r = client.post("/v1/reports", json=_body(datasets[:2]) | change)
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.json()
