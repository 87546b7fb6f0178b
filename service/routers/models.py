"""``/v1/models``: train a model (a job), poll it, fetch its JSON artifact.

Two kinds: ``compensation`` (deflection datasets → ``lfd-deburr/model@1``, for the
``dmp-l``/``dmp-al`` policies) and ``skill`` (demonstration datasets → the human-skill DMP
``lfd-deburr/skill@1``, for the ``skill`` policy).
"""

from __future__ import annotations

import json
import math
import secrets

from fastapi import APIRouter, Depends, Request, Response
from sqlalchemy import select
from sqlalchemy.orm import Session

from lfd_deburr.errors import InputError
from service.auth import Principal, require
from service.deps import get_db
from service.problems import Problem
from service.routers._common import get_or_404, iso
from service.schemas import PROBLEM_RESPONSES, ModelIn, ModelList, ModelOut
from service.storage.models import CalibrationRow, DatasetRow, ModelRow

router = APIRouter(tags=["models"], responses=PROBLEM_RESPONSES)


def _out(row: ModelRow) -> ModelOut:
    return ModelOut(id=row.id, kind=row.kind or "compensation", name=row.name, status=row.status, stage=row.stage or "",
                    progress=row.progress or 0.0, error=row.error, metrics=row.metrics or {},
                    dataset_ids=row.dataset_ids, config=row.config or {},
                    calibration=row.calibration, created=iso(row.created))


#: the dataset kind each model kind trains on
DATASET_KIND = {"compensation": "deflection", "skill": "demonstration"}


def _finite_config(config: dict) -> None:
    for key, value in config.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise Problem(422, "must be a finite number", f"config.{key}")


def check_skill_config(config: dict) -> dict:
    """Validate skill settings with the library's ``SkillConfig``; JSON-ready dict.

    Only the fields given are kept (the library's defaults apply to the others at training
    time, and are recorded in the artifact).
    """
    from lfd_deburr.skills.skill import config_from

    _finite_config(config)
    try:
        config_from(config)
    except InputError as exc:
        field = exc.field if exc.field.startswith("config") else f"config.{exc.field}"
        raise Problem(422, exc.message, field) from None
    return json.loads(json.dumps(config, allow_nan=False))


def check_config(config: dict) -> dict:
    """Validate training settings with the library's ``TrainConfig``; JSON-ready dict."""
    from lfd_deburr.training.fitting import TrainConfig

    _finite_config(config)
    try:
        if hasattr(TrainConfig, "model_validate"):
            checked = TrainConfig.model_validate(config)
            return json.loads(checked.model_dump_json())
        import dataclasses

        checked = TrainConfig(**config)
        return json.loads(json.dumps(dataclasses.asdict(checked), allow_nan=False))
    except InputError as exc:
        raise Problem(422, exc.message, f"config.{exc.field}") from None
    except TypeError as exc:
        raise Problem(422, f"bad training settings: {exc}", "config") from None
    except ValueError as exc:  # pydantic ValidationError is a ValueError
        errors = getattr(exc, "errors", None)
        if callable(errors):
            first = errors()[0]
            field = ".".join(str(p) for p in first.get("loc", ())) or "config"
            raise Problem(422, first.get("msg", str(exc)), f"config.{field}") from None
        raise Problem(422, str(exc), "config") from None


@router.post("/v1/models", status_code=202, response_model=ModelOut,
             summary="Train a model (a job)")
def create_model(request: Request, body: ModelIn, _: Principal = Depends(require("engineer")),
                 db: Session = Depends(get_db)) -> ModelOut:
    """Queue a training job; poll ``GET /v1/models/{id}``.

    Kind ``compensation`` (default) trains on ``deflection`` datasets, kind ``skill`` on
    ``demonstration`` datasets (several demonstrations of one skill)."""
    needed = DATASET_KIND[body.kind]
    for i, dataset_id in enumerate(body.dataset_ids):
        row = db.get(DatasetRow, dataset_id)
        if row is None:
            raise Problem(404, f"no dataset {dataset_id!r}", f"dataset_ids.{i}")
        if row.kind != needed:
            raise Problem(422, f"dataset {dataset_id!r} is a {row.kind!r} dataset; a "
                               f"{body.kind!r} model trains on {needed!r} datasets",
                          f"dataset_ids.{i}")
    if len(set(body.dataset_ids)) != len(body.dataset_ids):
        raise Problem(422, "a dataset is listed twice", "dataset_ids")
    if body.kind == "skill":
        config = body.config.model_dump(exclude_unset=True)
    else:
        config = body.config.model_dump()
    calibration = None
    if body.calibration_id is not None:
        cal = get_or_404(db, CalibrationRow, body.calibration_id, "calibration")
        calibration = {"id": cal.id, "hash": cal.content_hash, "cell_name": cal.cell_name}
        if "force_limit" not in config and "force_limit" in cal.profile:
            config["force_limit"] = float(cal.profile["force_limit"])
    config = check_skill_config(config) if body.kind == "skill" else check_config(config)
    row = ModelRow(id="md_" + secrets.token_hex(8), kind=body.kind, name=body.name,
                   dataset_ids=list(body.dataset_ids), config=config, status="queued",
                   stage="queued", progress=0.0, metrics={}, calibration=calibration)
    db.add(row)
    db.commit()
    request.app.state.lfd.jobs.submit("train", row.id)
    return _out(row)


@router.get("/v1/models", response_model=ModelList, summary="List models")
def list_models(_: Principal = Depends(require("engineer")),
                db: Session = Depends(get_db)) -> ModelList:
    """Every model, newest first."""
    rows = db.scalars(select(ModelRow).order_by(ModelRow.created.desc()))
    return ModelList(models=[_out(r) for r in rows])


@router.get("/v1/models/{model_id}", response_model=ModelOut, summary="Model and job status")
def get_model(model_id: str, _: Principal = Depends(require("engineer")),
              db: Session = Depends(get_db)) -> ModelOut:
    """Status queued / running / ready / failed, progress, metrics, and why it failed."""
    row = get_or_404(db, ModelRow, model_id, "model")
    return _out(row)


@router.get("/v1/models/{model_id}/artifact", summary="The model artifact (JSON)",
            responses={200: {"content": {"application/json": {}},
                             "description": "lfd-deburr/model@1 (compensation) or "
                                            "lfd-deburr/skill@1 (skill) artifact"}})
def get_artifact(request: Request, model_id: str, _: Principal = Depends(require("engineer")),
                 db: Session = Depends(get_db)) -> Response:
    """The JSON artifact of a ready model (409 until it is ready)."""
    row = get_or_404(db, ModelRow, model_id, "model")
    if row.status != "ready" or not row.artifact_sha256:
        raise Problem(409, f"model {model_id} is {row.status}, not ready", "model_id")
    data = request.app.state.lfd.blobs.read(row.artifact_sha256)
    return Response(data, media_type="application/json",
                    headers={"ETag": f'"{row.artifact_sha256}"'})
