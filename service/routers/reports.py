"""``/v1/reports``: batch form-error report jobs (Tables 7.2–7.6, plots, JSON/CSV/HTML):
create, poll, list, cancel, delete."""

from __future__ import annotations

import json
import secrets
from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from lfd_deburr.errors import InputError
from service.auth import Principal, require
from service.bodies import BoundedJSONRoute
from service.deps import get_db
from service.problems import Problem
from service.routers._common import get_or_404, iso
from service.routers.models import cancel_job
from service.routers.paging import CURSOR, LIMIT, page
from service.schemas import (
    ANALYSIS_FIELDS,
    PROBLEM_RESPONSES,
    JobStatus,
    ReportIn,
    ReportList,
    ReportOut,
)
from service.storage.models import DatasetRow, ReportRow

router = APIRouter(tags=["reports"], responses=PROBLEM_RESPONSES, route_class=BoundedJSONRoute)

_MEDIA = {
    "json": "application/json",
    "csv": "text/csv; charset=utf-8",
    "html": "text/html; charset=utf-8",
}


def _row(db: Session, report_id: str) -> ReportRow:
    row = get_or_404(db, ReportRow, report_id, "report")
    return row


def _out(state, row: ReportRow, with_result: bool = True) -> ReportOut:
    result = None
    if with_result and row.status == "ready" and row.json_sha256:
        result = json.loads(state.blobs.read(row.json_sha256))
    return ReportOut(
        id=row.id,
        status=row.status,
        stage=row.stage or "",
        progress=row.progress or 0.0,
        error=row.error,
        result=result,
        created=iso(row.created),
    )


@router.post(
    "/v1/reports",
    status_code=202,
    response_model=ReportOut,
    summary="Run a batch form-error report (a job)",
)
def create_report(
    request: Request,
    body: ReportIn,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ReportOut:
    """Queue a report over scans of stored datasets, in production order; reductions
    only against the named ``baseline``."""
    from lfd_deburr.reports import validate_reference_spec
    from lfd_deburr.reports.analysis import validate_tolerances
    from service.jobs import report_config

    labels = set()
    for i, scan in enumerate(body.scans):
        row = get_or_404(db, DatasetRow, scan.dataset_id, "dataset", f"scans.{i}.dataset_id")
        if row.kind not in ("deflection", "scan"):
            raise Problem(
                422,
                f"dataset {scan.dataset_id!r} ({row.kind}) holds no scan",
                f"scans.{i}.dataset_id",
            )
        if scan.label in labels:
            raise Problem(422, f"label {scan.label!r} is used twice", f"scans.{i}.label")
        labels.add(scan.label)
    # (a mesh reference is refused by ReportIn's validator, which hands the reference on
    # as the dict the report pipeline reads)
    try:
        reference = validate_reference_spec(body.reference)
    except InputError as exc:
        field = exc.field if exc.field.startswith("reference") else f"reference.{exc.field}"
        raise Problem(422, exc.message, field) from None
    try:
        tolerances = validate_tolerances(body.tolerances)
    except InputError as exc:
        raise Problem(422, exc.message, "tolerances") from None
    if body.baseline is not None and body.baseline not in labels:
        raise Problem(
            422,
            f"{body.baseline!r} is not the label of a scan in this report "
            f"(labels: {', '.join(sorted(labels))})",
            "baseline",
        )
    request_doc = {
        "scans": [s.model_dump() for s in body.scans],
        "reference": reference,
        "title": body.title,
        "tolerances": tolerances,
        "strict": body.strict,
        "baseline": body.baseline,
        # AnalysisConfig's own field names (service.jobs.report_config reads them)
        "analysis": body.analysis.config_fields(),
    }
    try:  # what pydantic cannot see (e.g. corners that span no area): the job's own config
        report_config(request_doc)
    except InputError as exc:
        where, message = ANALYSIS_FIELDS.get(exc.field), exc.message
        if where is None and exc.field in ("r1", "r2", "r3", "r4"):  # the ROI's own names
            where, message = "analysis.crop.corners", f"{exc.field} {message}"
        raise Problem(422, message, where or "analysis") from None
    row = ReportRow(
        id="rp_" + secrets.token_hex(8),
        request=request_doc,
        status="queued",
        stage="queued",
        progress=0.0,
    )
    db.add(row)
    db.commit()
    request.app.state.lfd.jobs.submit("report", row.id)
    return _out(request.app.state.lfd, row)


def _file(request: Request, db: Session, report_id: str, ext: str) -> Response:
    row = _row(db, report_id)
    if row.status != "ready":
        raise Problem(409, f"report {report_id} is {row.status}, not ready", "report_id")
    sha = getattr(row, f"{ext}_sha256")
    return Response(request.app.state.lfd.blobs.read(sha), media_type=_MEDIA[ext])


@router.get(
    "/v1/reports/{report_id}.html",
    summary="The report as a self-contained HTML page",
    responses={200: {"content": {"text/html": {}}, "description": "report.html"}},
)
def report_html(
    request: Request,
    report_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> Response:
    """report.html (409 until ready)."""
    return _file(request, db, report_id, "html")


@router.get(
    "/v1/reports/{report_id}.csv",
    summary="The report as CSV: wide (one column per scan) or long (one row per scan × metric)",
    responses={
        200: {
            "content": {"text/csv": {}},
            "description": "wide: report.csv; long: report-long.csv, the columns scan, "
            "label, dataset_id, metric, value, unit, tolerance, pass (mm, deg)",
        }
    },
)
def report_csv(
    request: Request,
    report_id: str,
    layout: Literal["wide", "long"] = Query(
        "wide",
        description="'wide': the comparison table, one column per scan; 'long': one row "
        "per scan × metric, for SPC tools",
    ),
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> Response:
    """report.csv or report-long.csv (409 until ready)."""
    if layout == "wide":
        return _file(request, db, report_id, "csv")
    from lfd_deburr.reports.spc import long_csv

    row = _row(db, report_id)
    if row.status != "ready":
        raise Problem(409, f"report {report_id} is {row.status}, not ready", "report_id")
    document = json.loads(request.app.state.lfd.blobs.read(row.json_sha256))
    for scan, asked in zip(document["scans"], row.request["scans"]):
        if not scan.get("dataset_id"):  # a report written before the ids were kept in it
            scan["dataset_id"] = asked["dataset_id"]
    return Response(long_csv(document).encode(), media_type=_MEDIA["csv"])


@router.get(
    "/v1/reports/{report_id}.json",
    summary="The report document as JSON",
    responses={200: {"content": {"application/json": {}}, "description": "report.json"}},
)
def report_json(
    request: Request,
    report_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> Response:
    """report.json (409 until ready)."""
    return _file(request, db, report_id, "json")


@router.get("/v1/reports/{report_id}", response_model=ReportOut, summary="Report job status")
def get_report(
    request: Request,
    report_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ReportOut:
    """Status, progress, error; ``result`` (report.json) once ready."""
    return _out(request.app.state.lfd, _row(db, report_id))


@router.get("/v1/reports", response_model=ReportList, summary="List reports")
def list_reports(
    request: Request,
    status: JobStatus | None = Query(None, description="only reports in this state"),
    limit: int = LIMIT,
    cursor: str | None = CURSOR,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ReportList:
    """Reports, newest first, a page at a time (``next_cursor`` for the next); without
    ``result`` (``GET /v1/reports/{id}`` has it)."""
    stmt = select(ReportRow)
    if status is not None:
        stmt = stmt.where(ReportRow.status == status)
    rows, after = page(db, stmt, ReportRow, limit, cursor)
    state = request.app.state.lfd
    return ReportList(reports=[_out(state, r, with_result=False) for r in rows], next_cursor=after)


@router.post(
    "/v1/reports/{report_id}/cancel",
    response_model=ReportOut,
    summary="Cancel a queued or running report job",
)
def cancel_report(
    request: Request,
    report_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ReportOut:
    """Status ``cancelled``; a running report's worker is stopped at once (within 2 s), no
    files are kept. 409 when the job has ended already."""
    row = _row(db, report_id)
    return _out(request.app.state.lfd, cancel_job(request, db, row, "report", "report"))


@router.delete("/v1/reports/{report_id}", status_code=204, summary="Delete a report")
def delete_report(
    request: Request,
    report_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> Response:
    """Remove a report and its files (those no other row uses). 409 while its job is queued
    or running (cancel it first)."""
    from service.jobs import blob_in_use

    row = _row(db, report_id)
    if row.status in ("queued", "running"):
        raise Problem(409, f"report {report_id} is {row.status}; cancel it first", "report_id")
    shas = {s for s in (row.json_sha256, row.csv_sha256, row.html_sha256) if s is not None}
    from sqlalchemy import delete

    from service.storage.models import ReportScanRow

    # a fanned-out report's scans (a cancelled or failed one may still hold analyses)
    scans = db.scalars(select(ReportScanRow).where(ReportScanRow.report_id == report_id)).all()
    scan_shas = {s.result_sha256 for s in scans} - {None}
    db.execute(delete(ReportScanRow).where(ReportScanRow.report_id == report_id))
    db.delete(row)
    db.commit()
    for sha in scan_shas:  # each tagged with its own scan row: no other row uses it
        request.app.state.lfd.blobs.delete(sha)
    for sha in shas:
        if not blob_in_use(db, sha):
            request.app.state.lfd.blobs.delete(sha)
    return Response(status_code=204)
