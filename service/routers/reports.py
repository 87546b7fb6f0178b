"""``/v1/reports``: batch form-error report jobs (Tables 7.2–7.6, plots, JSON/CSV/HTML)."""

from __future__ import annotations

import json
import secrets

from fastapi import APIRouter, Depends, Request, Response
from sqlalchemy.orm import Session

from lfd_deburr.errors import InputError
from service.auth import Principal, require
from service.deps import get_db
from service.problems import Problem
from service.routers._common import get_or_404, iso
from service.schemas import PROBLEM_RESPONSES, ReportIn, ReportOut
from service.storage.models import DatasetRow, ReportRow

router = APIRouter(tags=["reports"], responses=PROBLEM_RESPONSES)

_MEDIA = {"json": "application/json", "csv": "text/csv; charset=utf-8",
          "html": "text/html; charset=utf-8"}


def _row(db: Session, report_id: str) -> ReportRow:
    row = get_or_404(db, ReportRow, report_id, "report")
    return row


def _out(state, row: ReportRow) -> ReportOut:
    result = None
    if row.status == "ready" and row.json_sha256:
        result = json.loads(state.blobs.read(row.json_sha256))
    return ReportOut(id=row.id, status=row.status, stage=row.stage or "",
                     progress=row.progress or 0.0, error=row.error, result=result,
                     created=iso(row.created))


@router.post("/v1/reports", status_code=202, response_model=ReportOut,
             summary="Run a batch form-error report (a job)")
def create_report(request: Request, body: ReportIn, _: Principal = Depends(require("engineer")),
                  db: Session = Depends(get_db)) -> ReportOut:
    """Queue a report over scans of stored datasets; the first scan is the baseline."""
    from lfd_deburr.reports import validate_reference_spec
    from lfd_deburr.reports.analysis import validate_tolerances

    labels = set()
    for i, scan in enumerate(body.scans):
        row = get_or_404(db, DatasetRow, scan.dataset_id, "dataset", f"scans.{i}.dataset_id")
        if row.kind not in ("deflection", "scan"):
            raise Problem(422, f"dataset {scan.dataset_id!r} ({row.kind}) holds no scan",
                          f"scans.{i}.dataset_id")
        if scan.label in labels:
            raise Problem(422, f"label {scan.label!r} is used twice", f"scans.{i}.label")
        labels.add(scan.label)
    if body.reference.get("type") == "mesh":
        raise Problem(422, "a mesh reference is not available over the API; use 'plane' or 'fit'",
                      "reference.type")
    try:
        reference = validate_reference_spec(body.reference)
    except InputError as exc:
        field = exc.field if exc.field.startswith("reference") else f"reference.{exc.field}"
        raise Problem(422, exc.message, field) from None
    try:
        tolerances = validate_tolerances(body.tolerances)
    except InputError as exc:
        raise Problem(422, exc.message, "tolerances") from None
    request_doc = {"scans": [s.model_dump() for s in body.scans], "reference": reference,
                   "title": body.title, "tolerances": tolerances, "strict": body.strict}
    row = ReportRow(id="rp_" + secrets.token_hex(8), request=request_doc, status="queued",
                    stage="queued", progress=0.0)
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


@router.get("/v1/reports/{report_id}.html", summary="The report as a self-contained HTML page",
            responses={200: {"content": {"text/html": {}}, "description": "report.html"}})
def report_html(request: Request, report_id: str, _: Principal = Depends(require("engineer")),
                db: Session = Depends(get_db)) -> Response:
    """report.html (409 until ready)."""
    return _file(request, db, report_id, "html")


@router.get("/v1/reports/{report_id}.csv", summary="The comparison table as CSV",
            responses={200: {"content": {"text/csv": {}}, "description": "report.csv (mm, deg)"}})
def report_csv(request: Request, report_id: str, _: Principal = Depends(require("engineer")),
               db: Session = Depends(get_db)) -> Response:
    """report.csv (409 until ready)."""
    return _file(request, db, report_id, "csv")


@router.get("/v1/reports/{report_id}.json", summary="The report document as JSON",
            responses={200: {"content": {"application/json": {}}, "description": "report.json"}})
def report_json(request: Request, report_id: str, _: Principal = Depends(require("engineer")),
                db: Session = Depends(get_db)) -> Response:
    """report.json (409 until ready)."""
    return _file(request, db, report_id, "json")


@router.get("/v1/reports/{report_id}", response_model=ReportOut, summary="Report job status")
def get_report(request: Request, report_id: str, _: Principal = Depends(require("engineer")),
               db: Session = Depends(get_db)) -> ReportOut:
    """Status, progress, error; ``result`` (report.json) once ready."""
    return _out(request.app.state.lfd, _row(db, report_id))
