"""``/v1/models``: train a model (a job), poll, list, cancel and delete it, fetch its
JSON artifact.

Two kinds: ``compensation`` (deflection datasets → ``lfd-deburr/model@1``, for the
``dmp-l``/``dmp-al`` policies) and ``skill`` (demonstration datasets → the human-skill DMP
``lfd-deburr/skill@1``, for the ``skill`` policy).
"""

from __future__ import annotations

import json
import math
import secrets
from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from lfd_deburr.errors import InputError, input_error_from
from service.auth import Principal, require
from service.bodies import BoundedJSONRoute
from service.deps import get_db
from service.problems import Problem
from service.routers import keys as _keys
from service.routers._common import get_or_404, iso
from service.routers.paging import CURSOR, LIMIT, page
from service.schemas import PROBLEM_RESPONSES, JobStatus, ModelIn, ModelList, ModelOut
from service.storage.models import CalibrationRow, DatasetRow, FeedforwardRow, ModelRow

router = APIRouter(tags=["models"], responses=PROBLEM_RESPONSES, route_class=BoundedJSONRoute)
# the key routes (admin) ride on this router so the app needs no new include
router.include_router(_keys.router)


def _out(row: ModelRow) -> ModelOut:
    return ModelOut(
        id=row.id,
        kind=row.kind or "compensation",
        name=row.name,
        status=row.status,
        stage=row.stage or "",
        progress=row.progress or 0.0,
        error=row.error,
        metrics=row.metrics or {},
        dataset_ids=row.dataset_ids,
        config=row.config or {},
        calibration=row.calibration,
        created=iso(row.created),
        lineage=row.lineage,
        feedforward_version=row.feedforward_version,
    )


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
    from lfd_deburr.skills.config import config_from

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
        if callable(getattr(exc, "errors", None)):
            err = input_error_from(exc, "config")
            raise Problem(422, err.message, err.field) from None
        raise Problem(422, str(exc), "config") from None


@router.post(
    "/v1/models", status_code=202, response_model=ModelOut, summary="Train a model (a job)"
)
def create_model(
    request: Request,
    body: ModelIn,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ModelOut:
    """Queue a training job; poll ``GET /v1/models/{id}``.

    Kind ``compensation`` (default) trains on ``deflection`` datasets, kind ``skill`` on
    ``demonstration`` datasets (several demonstrations of one skill)."""
    needed = DATASET_KIND[body.kind]
    for i, dataset_id in enumerate(body.dataset_ids):
        row = db.get(DatasetRow, dataset_id)
        if row is None:
            raise Problem(404, f"no dataset {dataset_id!r}", f"dataset_ids.{i}")
        if row.kind != needed:
            raise Problem(
                422,
                f"dataset {dataset_id!r} is a {row.kind!r} dataset; a "
                f"{body.kind!r} model trains on {needed!r} datasets",
                f"dataset_ids.{i}",
            )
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
    row = ModelRow(
        id="md_" + secrets.token_hex(8),
        kind=body.kind,
        name=body.name,
        dataset_ids=list(body.dataset_ids),
        config=config,
        status="queued",
        stage="queued",
        progress=0.0,
        metrics={},
        calibration=calibration,
    )
    db.add(row)
    db.commit()
    request.app.state.lfd.jobs.submit("train", row.id)
    return _out(row)


@router.get("/v1/models", response_model=ModelList, summary="List models")
def list_models(
    status: JobStatus | None = Query(None, description="only models in this state"),
    kind: Literal["compensation", "skill"] | None = Query(
        None, description="only models of this kind"
    ),
    limit: int = LIMIT,
    cursor: str | None = CURSOR,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ModelList:
    """Models, newest first, a page at a time (``next_cursor`` for the next)."""
    stmt = select(ModelRow)
    if status is not None:
        stmt = stmt.where(ModelRow.status == status)
    if kind is not None:
        stmt = stmt.where(ModelRow.kind == kind)
    rows, after = page(db, stmt, ModelRow, limit, cursor)
    return ModelList(models=[_out(r) for r in rows], next_cursor=after)


def cancel_job(request: Request, db: Session, row, kind: str, what: str):
    """Cancel the queued or running job of ``row``; 409 when it has finished already."""
    status = row.status
    if status in ("queued", "running"):
        if request.app.state.lfd.jobs.cancel(request.app.state.lfd, kind, row.id) is not None:
            db.expire_all()
            return db.get(type(row), row.id)
        db.expire_all()
        status = db.get(type(row), row.id).status
    raise Problem(
        409,
        f"{what} {row.id} is {status}: only a queued or running job can be cancelled",
        f"{what}_id",
    )


@router.post(
    "/v1/models/{model_id}/cancel",
    response_model=ModelOut,
    summary="Cancel a queued or running training job",
)
def cancel_model(
    request: Request,
    model_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> ModelOut:
    """Status ``cancelled``; a running fit's worker is stopped at once (within 2 s), no
    artifact is kept. 409 when the job has ended already (ready, failed, cancelled)."""
    row = get_or_404(db, ModelRow, model_id, "model")
    return _out(cancel_job(request, db, row, "train", "model"))


def hold_model(db, model_id: str, ready: bool = False) -> bool:
    """Take the write lock of model row ``model_id`` as the *first* statement of ``db``'s
    transaction (a no-op ``UPDATE``: a row lock on PostgreSQL, the database's write lock on
    SQLite), so a model's delete and a session opening on it run one after the other, on one
    instance or many. False when there is no such row (``ready``: no such ready row)."""
    stmt = update(ModelRow).where(ModelRow.id == model_id)
    if ready:
        stmt = stmt.where(ModelRow.status == "ready")
    return bool(db.execute(stmt.values(id=ModelRow.id)).rowcount)


def open_on_model(state, db) -> None:
    """Commit the session row pending in ``db`` (added, not flushed), in a transaction of
    its own that first holds the row's model (:func:`hold_model`), if it has one: 409
    naming ``model_id`` when the model was deleted (or stopped being ready) meanwhile.
    (Its own transaction: on SQLite one that began by reading cannot take the write lock
    once another write committed.)"""
    rows = list(db.new)
    for row in rows:
        db.expunge(row)
    db.rollback()
    with state.db() as tx:
        for model_id in {r.model_id for r in rows if getattr(r, "model_id", None)}:
            if not hold_model(tx, model_id, ready=True):
                tx.rollback()
                raise Problem(
                    409, f"model {model_id} was deleted while the session opened", "model_id"
                )
        tx.add_all(rows)
        tx.commit()


def open_sessions_on(state, db, model_id: str) -> list[str]:
    """Ids of the open sessions on model ``model_id`` that the database records for this
    instance or a live one (a dead instance's sessions are gone with it)."""
    from service.cluster import live_instances
    from service.storage.models import SessionRow

    alive = {state.settings.instance_id}
    alive |= {i.instance_id for i in live_instances(db, state.settings.job_lease_s)}
    rows = db.execute(
        select(SessionRow.id, SessionRow.instance_id).where(
            SessionRow.model_id == model_id, SessionRow.status == "open"
        )
    ).all()
    return [r.id for r in rows if r.instance_id in alive or r.instance_id is None]


def sessions_using(state, model_id: str) -> list[str]:
    """Ids of the open sessions driven by model ``model_id``."""
    return [
        s.id for s in list(state.sessions.sessions.values()) if s.info.get("model_id") == model_id
    ]


@router.delete("/v1/models/{model_id}", status_code=204, summary="Delete a model")
def delete_model(
    request: Request,
    model_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> Response:
    """Remove a model and its artifact (unless another row uses the same blob). 409 while
    its job is queued or running (cancel it first) or an open session uses it (on any
    live instance); a session opening on it at the same time is either refused (409) or
    makes this a 409."""
    from service.jobs import blob_in_use

    state = request.app.state.lfd
    get_or_404(db, ModelRow, model_id, "model")
    db.rollback()  # the lock below begins a transaction of its own
    # one at a time with a session opening on it (open_on_model): whichever holds the
    # model first wins, the other is refused
    if not hold_model(db, model_id):
        raise Problem(404, f"no model {model_id!r}", "model_id")
    row = db.get(ModelRow, model_id, populate_existing=True)
    if row.status in ("queued", "running"):
        raise Problem(409, f"model {model_id} is {row.status}; cancel it first", "model_id")
    busy = sessions_using(state, model_id) or open_sessions_on(state, db, model_id)
    if busy:
        raise Problem(
            409, f"open session {busy[0]} uses model {model_id}; close it first", "model_id"
        )
    sha = row.artifact_sha256
    db.delete(row)
    # its feedforwards, every cell's (their blobs are left, as the model's own u(y)'s)
    db.execute(delete(FeedforwardRow).where(FeedforwardRow.model_id == model_id))
    db.commit()
    state.models.pop(model_id, None)
    if sha and not blob_in_use(db, sha):
        state.blobs.delete(sha)
    return Response(status_code=204)


@router.get("/v1/models/{model_id}", response_model=ModelOut, summary="Model and job status")
def get_model(
    model_id: str,
    _: Principal = Depends(require("engineer", "cell")),
    db: Session = Depends(get_db),
) -> ModelOut:
    """Status queued / running / ready / failed, progress, metrics, and why it failed.
    (A ``cell`` key may read it: the bridge checks the model is ready.)"""
    row = get_or_404(db, ModelRow, model_id, "model")
    return _out(row)


@router.get(
    "/v1/models/{model_id}/artifact",
    summary="The model artifact (JSON)",
    responses={
        200: {
            "content": {"application/json": {}},
            "description": "lfd-deburr/model@1 (compensation) or "
            "lfd-deburr/skill@1 (skill) artifact",
        }
    },
)
def get_artifact(
    request: Request,
    model_id: str,
    _: Principal = Depends(require("engineer", "cell")),
    db: Session = Depends(get_db),
) -> Response:
    """The JSON artifact of a ready model (409 until it is ready); ``engineer`` or
    ``cell`` (the bridge's ``--service`` mode)."""
    row = get_or_404(db, ModelRow, model_id, "model")
    if row.status != "ready" or not row.artifact_sha256:
        raise Problem(409, f"model {model_id} is {row.status}, not ready", "model_id")
    data = request.app.state.lfd.blobs.read(row.artifact_sha256)
    return Response(
        data, media_type="application/json", headers={"ETag": f'"{row.artifact_sha256}"'}
    )
