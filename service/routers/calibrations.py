"""``/v1/calibrations``: cell calibration profiles (validated by ``calibration.profile``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Depends, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from calibration.profile import profile_from_dict
from service.auth import Principal, require
from service.deps import get_db
from service.problems import Problem
from service.routers._common import get_or_404, iso
from service.schemas import PROBLEM_RESPONSES, CalibrationList, CalibrationOut
from service.storage.models import CalibrationRow

router = APIRouter(tags=["calibrations"], responses=PROBLEM_RESPONSES)


def _out(row: CalibrationRow) -> CalibrationOut:
    return CalibrationOut(id=row.id, content_hash=row.content_hash, cell_name=row.cell_name,
                          profile=row.profile, created=iso(row.created))


@router.post("/v1/calibrations", status_code=201, response_model=CalibrationOut,
             summary="Store a calibration profile")
def create_calibration(response: Response,
                       profile: dict[str, Any] = Body(description="a calibration profile "
                                                      "(keys as in calibration/profiles/default.toml)"),
                       _: Principal = Depends(require("engineer")),
                       db: Session = Depends(get_db)) -> CalibrationOut:
    """Validate and store a profile; the same values twice give the same id (200)."""
    checked = profile_from_dict(profile, "profile")
    content_hash = checked.content_hash()
    row = db.scalar(select(CalibrationRow).where(CalibrationRow.content_hash == content_hash))
    if row is not None:
        response.status_code = 200
        return _out(row)
    row = CalibrationRow(id="cal_" + content_hash.split(":")[1][:16], content_hash=content_hash,
                         cell_name=checked.cell_name, profile=checked.model_dump(mode="json"))
    db.add(row)
    db.commit()
    return _out(row)


@router.get("/v1/calibrations", response_model=CalibrationList, summary="List calibration profiles")
def list_calibrations(_: Principal = Depends(require("engineer", "controller")),
                      db: Session = Depends(get_db)) -> CalibrationList:
    """Every stored profile, newest first."""
    rows = db.scalars(select(CalibrationRow).order_by(CalibrationRow.created.desc()))
    return CalibrationList(calibrations=[_out(r) for r in rows])


@router.get("/v1/calibrations/{calibration_id}", response_model=CalibrationOut,
            summary="Get a calibration profile")
def get_calibration(calibration_id: str, _: Principal = Depends(require("engineer", "controller")),
                    db: Session = Depends(get_db)) -> CalibrationOut:
    """One profile by id."""
    row = get_or_404(db, CalibrationRow, calibration_id, "calibration")
    return _out(row)
