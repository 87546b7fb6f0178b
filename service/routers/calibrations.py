"""``/v1/calibrations``: cell calibration profiles (validated by ``calibration.profile``).

A profile is posted as JSON, or as the TOML file ``lfd-deburr calibrate`` writes
(``Content-Type: application/toml``).
"""

from __future__ import annotations

import tomllib

from fastapi import APIRouter, Depends, Query, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from calibration.profile import SCHEMA_VERSION, profile_from_dict
from lfd_deburr.errors import InputError
from service.auth import Principal, require
from service.bodies import BoundedJSONRoute, loads
from service.deps import get_db
from service.problems import Problem
from service.routers._common import get_or_404, iso
from service.routers.paging import CURSOR, LIMIT, page
from service.schemas import PROBLEM_RESPONSES, CalibrationList, CalibrationOut
from service.storage.models import CalibrationRow

router = APIRouter(tags=["calibrations"], responses=PROBLEM_RESPONSES, route_class=BoundedJSONRoute)


def _out(row: CalibrationRow) -> CalibrationOut:
    return CalibrationOut(
        id=row.id,
        content_hash=row.content_hash,
        cell_name=row.cell_name,
        profile=row.profile,
        created=iso(row.created),
    )


_TOML_TYPES = ("application/toml", "text/toml", "application/x-toml")
_BODY = {
    "required": True,
    "content": {
        "application/json": {
            "schema": {
                "type": "object",
                "description": "a calibration profile (keys as in "
                "calibration/profiles/default.toml)",
            }
        },
        "application/toml": {
            "schema": {
                "type": "string",
                "description": "the profile TOML file as 'lfd-deburr calibrate' writes it (UTF-8)",
            }
        },
    },
}


def _profile_body(content_type: str, raw: bytes) -> dict:
    """The profile document of a JSON or TOML body; 422/415 problems when it is neither."""
    media = content_type.split(";")[0].strip().lower()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise Problem(422, "the body is not UTF-8 text", "body") from None
    if media in _TOML_TYPES:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise Problem(422, f"not valid TOML: {exc}", "body") from None
        except RecursionError:  # tomllib recurses into nested arrays and tables
            raise Problem(422, "not valid TOML: nested too deeply", "body") from None
        if "schema_version" not in data:
            raise Problem(
                422, f"missing; expected schema_version = {SCHEMA_VERSION}", "schema_version"
            )
        return data
    if media not in ("application/json", ""):
        raise Problem(
            415,
            f"send the profile as application/json or application/toml, not {media!r}",
            "Content-Type",
        )
    data = loads(text)  # bounded in depth, numbers finite: 422 naming the field
    if not isinstance(data, dict):
        raise Problem(422, "a profile is a JSON object", "body")
    return data


@router.post(
    "/v1/calibrations",
    status_code=201,
    response_model=CalibrationOut,
    responses={200: {"model": CalibrationOut, "description": "the same profile, stored already"}},
    openapi_extra={"requestBody": _BODY},
    summary="Store a calibration profile",
)
async def create_calibration(
    request: Request,
    response: Response,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> CalibrationOut:
    """Validate and store a profile (JSON, or the TOML of ``lfd-deburr calibrate`` with
    ``Content-Type: application/toml``); the same values twice give the same id (200)."""
    profile = _profile_body(request.headers.get("content-type", ""), await request.body())
    return await run_in_threadpool(_store, response, profile, db)


def _store(response: Response, profile: dict, db: Session) -> CalibrationOut:
    try:
        checked = profile_from_dict(profile, "profile")
    except InputError as exc:
        raise Problem(422, exc.message, exc.field) from None
    content_hash = checked.content_hash()
    row = db.scalar(select(CalibrationRow).where(CalibrationRow.content_hash == content_hash))
    if row is not None:
        response.status_code = 200
        return _out(row)
    row = CalibrationRow(
        id="cal_" + content_hash.split(":")[1][:16],
        content_hash=content_hash,
        cell_name=checked.cell_name,
        profile=checked.model_dump(mode="json"),
    )
    db.add(row)
    db.commit()
    return _out(row)


@router.get("/v1/calibrations", response_model=CalibrationList, summary="List calibration profiles")
def list_calibrations(
    cell_name: str | None = Query(None, max_length=200, description="only this cell's profiles"),
    limit: int = LIMIT,
    cursor: str | None = CURSOR,
    _: Principal = Depends(require("engineer", "controller")),
    db: Session = Depends(get_db),
) -> CalibrationList:
    """Stored profiles, newest first, a page at a time (``next_cursor`` for the next)."""
    stmt = select(CalibrationRow)
    if cell_name is not None:
        stmt = stmt.where(CalibrationRow.cell_name == cell_name)
    rows, after = page(db, stmt, CalibrationRow, limit, cursor)
    return CalibrationList(calibrations=[_out(r) for r in rows], next_cursor=after)


@router.get(
    "/v1/calibrations/{calibration_id}",
    response_model=CalibrationOut,
    summary="Get a calibration profile",
)
def get_calibration(
    calibration_id: str,
    _: Principal = Depends(require("engineer", "controller")),
    db: Session = Depends(get_db),
) -> CalibrationOut:
    """One profile by id."""
    row = get_or_404(db, CalibrationRow, calibration_id, "calibration")
    return _out(row)
