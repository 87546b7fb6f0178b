"""Learning across passes (docs/design.md §10): a session's per-cycle log, the post-pass
scan that turns it into a ``deflection`` dataset (and updates the model's feedforward u(y)
for a session that iterated), and ``refine``: a model retrained on its datasets plus passes.

The scan is untrusted like every upload: it is streamed to a scratch folder, written next
to the session's log as a dataset folder and validated by the same subprocess as
``POST /v1/datasets`` (:func:`service.validation.validate_upload`), which also measures its
error profile e(y) for the feedforward update: the server process never parses it.
"""

from __future__ import annotations

import hashlib
import json
import math
import secrets
from pathlib import Path

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from sqlalchemy import update
from sqlalchemy.exc import IntegrityError
from starlette.concurrency import run_in_threadpool

from lfd_deburr.errors import InputError
from service.auth import Principal, require
from service.bodies import BoundedJSONRoute, loads
from service.problems import Problem
from service.routers._common import get_or_404
from service.schemas import PROBLEM_RESPONSES, FeedforwardOut, ModelOut, RefineIn, ScanOut
from service.storage.models import (
    DatasetRow,
    FeedforwardRow,
    ModelRow,
    SessionRow,
    utcnow,
)
from service.uploads import receive_multipart

router = APIRouter(tags=["learning"], responses=PROBLEM_RESPONSES, route_class=BoundedJSONRoute)

_SCAN_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["scan"],
                "properties": {
                    "scan": {
                        "type": "string",
                        "format": "binary",
                        "description": "the part's scan after the pass (PLY, PCD, XYZ, CSV, "
                        "NPY; x, y, z in mm in the process frame)",
                    },
                    "gain": {
                        "type": "number",
                        "exclusiveMinimum": 0,
                        "maximum": 1,
                        "description": "learning gain L, 0 < L <= 1",
                    },
                    "smooth_mm": {
                        "type": "number",
                        "exclusiveMinimum": 0,
                        "description": "length of Q (mm), > 0",
                    },
                    "name": {"type": "string", "description": "the derived dataset's name"},
                    "scan_direction": {
                        "type": "string",
                        "description": "JSON [x, y, z]: process y in scan coordinates "
                        "(default [0, 1, 0])",
                    },
                    "reference": {
                        "type": "string",
                        "description": "JSON: the desired surface, as a deflection "
                        "manifest's reference (default the plane z = 0)",
                    },
                },
                "additionalProperties": False,  # another field is refused, naming it
            },
            # the file name's suffix picks the reader (.ply, .pcd, .xyz, .csv, .npy, ...)
            "encoding": {
                "scan": {
                    "headers": {
                        "Content-Disposition": {
                            "schema": {
                                "type": "string",
                                "example": 'form-data; name="scan"; filename="scan.csv"',
                            }
                        }
                    }
                }
            },
        }
    },
}
_SCAN_FIELDS = ("gain", "smooth_mm", "name", "scan_direction", "reference")


def _visible_row(db, session_id: str, who: Principal) -> SessionRow:
    """The session row if the caller may read it: the key that opened it, or an engineer
    or admin key; 404 otherwise (a controller key learns nothing of other keys' sessions)."""
    row = db.get(SessionRow, session_id)
    if row is None or (row.key_id != who.key_id and who.role not in ("engineer", "admin")):
        raise Problem(404, f"no session {session_id!r} for this key", "session_id")
    return row


#: bytes per piece of a stored log sent
_BLOB_CHUNK = 256 * 1024


def _log_csv(state, row: SessionRow):
    """The session's log as pass-log CSV in pieces (an iterator of bytes): live while it
    is open, else as stored; None without a log. Rendered and sent a piece at a time, so a
    large log never holds the server for long (docs/design.md §7, the per-cycle path)."""
    live = state.sessions.sessions.get(row.id)
    if live is not None and live.log is not None:
        return live.log.csv_chunks()
    pending = state.sessions.unsaved_logs.get(row.id)
    if pending is not None:
        return pending.csv_chunks()
    if row.log_sha256:
        data = state.blobs.read(row.log_sha256)
        return (data[i : i + _BLOB_CHUNK] for i in range(0, len(data), _BLOB_CHUNK))
    return None


@router.get(
    "/v1/sessions/{session_id}/log",
    summary="A session's per-cycle log (pass-log CSV)",
    responses={200: {"content": {"text/csv": {}}, "description": "the pass log"}},
)
def get_log(
    request: Request, session_id: str, who: Principal = Depends(require("controller", "engineer"))
) -> Response:
    """One row per integrated cycle: ``counter`` (the step's seq), ``t`` (s), ``y`` (mm,
    when every step sent it), ``fn``, ``ft`` (N), ``dz``, ``dv``, ``dx`` (the answer: mm,
    deg, mm), ``flags`` (bits), ``answer_us`` (the policy's step time, µs) — the format of
    the bridge's ``pass-log`` datasets. Readable while the session is open; stored when it
    closes. 404 for a session without a log (policy ``skill``, or lost in a restart)."""
    state = request.app.state.lfd
    with state.db() as db:
        row = _visible_row(db, session_id, who)
        data = _log_csv(state, row)
    if data is None:
        raise Problem(404, f"session {session_id} has no per-cycle log", "session_id")
    return StreamingResponse(
        data,
        media_type="text/csv",
        headers={"Content-Disposition": f'attachment; filename="{session_id}.csv"'},
    )


def _number_field(fields: dict, name: str, default: float) -> float:
    if name not in fields:
        return default
    try:
        value = float(fields[name])
    except ValueError:
        raise Problem(422, f"must be a number, got {fields[name]!r}", name) from None
    if not math.isfinite(value):
        raise Problem(422, "must be a finite number", name)
    return value


def _json_field(fields: dict, name: str, default):
    """A multipart text field holding JSON (checked again with the manifest, in the
    validating subprocess)."""
    if name not in fields:
        return default
    return loads(fields[name], name)  # bounded in depth, numbers finite


def _read_log(data: bytes, folder: Path) -> dict:
    from lfd_deburr.learning.passlog import read_pass_log

    path = folder / "session-log.csv"
    path.write_bytes(data)
    return read_pass_log(path)


def _scan_part(state, upload):
    """The upload's one ``scan`` file, its suffix and the learning's gain and Q length
    (mm), checked (422 naming the field otherwise)."""
    from lfd_deburr.datasets.manifest import SCAN_SUFFIXES

    unknown = sorted(set(upload.fields) - set(_SCAN_FIELDS)) + sorted(
        {p.field for p in upload.files} - {"scan"}
    )
    if unknown:
        raise Problem(422, f"unknown multipart field {unknown[0]!r}", unknown[0])
    scans = [p for p in upload.files if p.field == "scan"]
    if len(scans) != 1:
        raise Problem(422, "give the scan as one multipart file field 'scan'", "scan")
    suffix = Path(scans[0].filename).suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise Problem(
            422, f"a scan file ends in one of {list(SCAN_SUFFIXES)}, got {suffix!r}", "scan"
        )
    gain = _number_field(upload.fields, "gain", state.settings.ilc_gain)
    smooth_mm = _number_field(upload.fields, "smooth_mm", state.settings.ilc_smooth_mm)
    if not 0.0 < gain <= 1.0:
        raise Problem(422, f"must be in (0, 1], got {gain:g}", "gain")
    if not smooth_mm > 0.0:
        raise Problem(422, f"must be > 0, got {smooth_mm:g}", "smooth_mm")
    return scans[0], suffix, gain, smooth_mm


def _closed_session_log(state, session_id: str, who: Principal, upload):
    """The closed session's parsed log (with y, mm), its settings, model id, policy and
    summary; 409 while it is open, 422 without a log or without y."""
    with state.db() as db:
        row = _visible_row(db, session_id, who)
        if row.status == "open":
            raise Problem(
                409, f"session {session_id} is open: close it (DELETE) after the pass", "session_id"
            )
        pieces = _log_csv(state, row)
        data = None if pieces is None else b"".join(pieces)
        settings = dict(row.settings or {})
        model_id, policy = row.model_id, row.policy
        summary = dict(row.summary or {})
    if data is None:
        raise Problem(422, f"session {session_id} has no per-cycle log", "session_id")
    try:
        log = _read_log(data, upload.folder)
    except InputError as exc:
        raise Problem(422, f"the session's log: {exc.message}", "session_id") from None
    if "y" not in log:
        raise Problem(
            422,
            "the session's steps did not all send the path coordinate y (mm): its log "
            "cannot be matched to a scan",
            "y",
        )
    return log, settings, model_id, policy, summary


def _file_sha256(path: Path) -> str:
    """The file's SHA-256 (hex), read a MiB at a time."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _scan_geometry(fields: dict):
    """The scan's direction (process y in scan coordinates) and the desired surface's
    reference (None: the plane z = 0), checked (422 naming the field otherwise)."""
    direction = _json_field(fields, "scan_direction", [0, 1, 0])
    if not (
        isinstance(direction, list)
        and len(direction) == 3
        and all(isinstance(v, (int, float)) and math.isfinite(v) for v in direction)
    ):
        raise Problem(422, "must be three finite numbers [x, y, z]", "scan_direction")
    reference = _json_field(fields, "reference", None)
    if reference is not None and (
        not isinstance(reference, dict) or reference.get("type") not in ("plane", "fit")
    ):
        # a mesh would be one more file to upload and validate: not taken here
        raise Problem(422, "must be a 'plane' or 'fit' reference (JSON object)", "reference")
    return direction, reference


def _record_pass(state, session_id: str, ds_row, model_id, policy, validated, scan_sha: str):
    """Link the derived dataset to its session and publish the pass's result (a few
    figures of e(y)): on MQTT with the dataset that holds it, the cell's last pass on OPC
    UA once committed, and kept in the session's summary (the operator page's passes)."""
    from service import events
    from service.opcua import remember_pass

    with state.db() as db:
        srow = db.get(SessionRow, session_id)
        srow.derived_dataset_id = ds_row.id
        y, e, theta = validated["profile"]
        cell = events.session_cell(srow)
        result = events.pass_result(
            state.settings, cell, session_id, ds_row.id, model_id, policy, y, e, scan_sha, theta
        )
        srow.summary = {
            **(srow.summary or {}),
            "pass_result": result.model_dump(
                mode="json", include=set(events.PASS_FIGURES) | {"dataset_id", "time"}
            ),
        }
        events.record(db, state.settings, result)  # nothing without --mqtt
        db.commit()
    remember_pass(state, cell, result)
    if state.live is not None:  # the operator page reloads its passes
        state.live.note_pass()


def _store_feedforward(state, model_id: str, cell: str, ran_with, previous, new, sha: str):
    """Make ``new`` (stored as blob ``sha``) the cell's feedforward, conditional on the one
    the session ran with (``ran_with``; None: the cell's first); 409 if another pass
    updated it first, or the model was deleted."""
    from service.routers.sessions import feedforward_id

    key = feedforward_id(model_id, cell)
    with state.db() as db:
        # conditional on the feedforward this session ran with, on its own cell: two
        # cells keep two histories, and two passes of one cell (or one scan posted
        # twice) never overwrite each other's learning
        if db.get(ModelRow, model_id) is None:
            raise Problem(409, f"model {model_id} was deleted", "model_id")
        if ran_with is None:  # the cell's first update: an insert, one of two wins
            db.add(
                FeedforwardRow(
                    id=key, model_id=model_id, cell=cell, sha256=sha, version=new.version
                )
            )
            try:
                db.flush()
                done = 1
            except IntegrityError:
                db.rollback()
                done = 0
        else:
            done = db.execute(
                update(FeedforwardRow)
                .where(FeedforwardRow.id == key, FeedforwardRow.sha256 == ran_with)
                .values(sha256=sha, version=new.version, updated=utcnow())
            ).rowcount
        if done and cell == "default":  # the model's own columns: its default cell's
            db.execute(
                update(ModelRow)
                .where(ModelRow.id == model_id)
                .values(feedforward_sha256=sha, feedforward_version=new.version)
            )
        db.commit()
        if not done:
            current = db.get(FeedforwardRow, key)
            raise Problem(
                409,
                f"model {model_id}'s feedforward on cell {cell!r} is at version "
                f"{current.version if current is not None else 0}, this session ran "
                f"with version {previous.version if previous is not None else 0}: "
                "another pass updated it first (its learning is kept); run the next "
                "pass with the current version and post that pass's scan",
                "session_id",
            )


def _iterate_feedforward(
    state,
    session_id: str,
    settings: dict,
    model_id: str,
    policy: str | None,
    validated: dict,
    ds_row,
    *,
    gain: float,
    smooth_mm: float,
    scan_sha: str,
) -> FeedforwardOut:
    """One learning update of the session's cell's feedforward u(y) (mm) from the scan's
    error profile e(y) (``validated["profile"]``), stored as the cell's current one."""
    from lfd_deburr.learning import update_feedforward
    from service.routers.sessions import _feedforward

    y, e, theta = validated["profile"]
    previous = _feedforward(state, settings.get("feedforward_sha256"))
    if previous.version == 0:
        previous = None  # u = 0 on the scan's own grid
    # the tilt u_v(y) is learnt for the law that corrects the angle (its dv), from the
    # scan's line angles when every bin has one
    tilt = (
        theta
        if policy == "dmp-al" and theta.size == e.size and bool(np.isfinite(theta).all())
        else None
    )
    try:
        new = update_feedforward(
            previous,
            y,
            e,
            gain,
            smooth_mm,
            source={"session_id": session_id, "scan_sha256": scan_sha, "dataset": ds_row.id},
            tilt=tilt,
        )
    except InputError as exc:
        raise Problem(422, exc.message, "scan") from None
    text = json.dumps(new.to_dict(), sort_keys=True, allow_nan=False).encode()
    sha = state.blobs.put_bytes(text)
    cell = settings.get("cell") or "default"  # a session opened before cells: default
    _store_feedforward(
        state, model_id, cell, settings.get("feedforward_sha256"), previous, new, sha
    )
    return FeedforwardOut(
        model_id=model_id,
        cell=cell,
        version=new.version,
        gain=new.gain,
        smooth_mm=new.smooth_mm,
        error_rms_mm=new.history[-1]["error_rms_mm"],
        u_max_mm=float(abs(new.u).max()),
        v_max_deg=None if new.v is None else float(abs(new.v).max()),
    )


def _attach_scan(state, session_id: str, who: Principal, upload) -> dict:
    """The scan route's work (in a thread): the session's log and the scan as a validated
    ``deflection`` dataset, the pass's result, and for an iterating session its cell's
    feedforward update; the ``ScanOut`` as JSON."""
    from lfd_deburr.learning.passes import write_pass_dataset
    from service.routers.datasets import dataset_out, store_validated
    from service.validation import validate_upload

    scan, suffix, gain, smooth_mm = _scan_part(state, upload)
    log, settings, model_id, policy, summary = _closed_session_log(state, session_id, who, upload)
    scan_sha = _file_sha256(scan.path)
    provenance = {
        "session_id": session_id,
        "model_id": model_id,
        "policy": policy,
        "learning": settings.get("learning"),
        "feedforward_sha256": settings.get("feedforward_sha256"),
        "scan_sha256": scan_sha,
    }
    name = upload.fields.get("name") or f"pass {session_id}"
    folder = upload.folder / "dataset"
    staged = upload.folder / f"scan{suffix}"
    scan.path.rename(staged)
    direction, reference = _scan_geometry(upload.fields)
    try:
        write_pass_dataset(folder, log, staged, name[:200], provenance, direction, reference)
    except InputError as exc:
        raise Problem(422, exc.message, exc.field) from None
    # validated, and its e(y) measured, in the throw-away subprocess: the scan is untrusted
    validated = validate_upload(folder, upload.folder, state.settings, error_profile=True)
    ds_row, _created = store_validated(state, validated)
    _record_pass(state, session_id, ds_row, model_id, policy, validated, scan_sha)
    feedforward_out = None
    if settings.get("learning") == "iterate" and model_id is not None:
        feedforward_out = _iterate_feedforward(
            state,
            session_id,
            settings,
            model_id,
            policy,
            validated,
            ds_row,
            gain=gain,
            smooth_mm=smooth_mm,
            scan_sha=scan_sha,
        )
    return ScanOut(
        session_id=session_id,
        dataset=dataset_out(ds_row),
        feedforward=feedforward_out,
        beyond_range_share=summary.get("beyond_range_share"),
    ).model_dump(mode="json")


@router.post(
    "/v1/sessions/{session_id}/scan",
    status_code=201,
    response_model=ScanOut,
    openapi_extra={"requestBody": _SCAN_BODY},
    summary="Attach the post-pass scan: a derived deflection dataset",
)
async def attach_scan(
    request: Request, session_id: str, who: Principal = Depends(require("controller", "engineer"))
) -> Response:
    """Multipart ``scan`` (the part after the pass) for a closed session whose steps sent
    ``y``: builds a ``deflection`` dataset from the session's log and the scan — δ(y) =
    e(y) − dz(y), θ(y) = θ_e(y) − dv(y) over the forces the pass visited, at training's
    alignment — with provenance (session, model, scan sha256) in ``meta.derived_from``. For
    a session with learning ``iterate`` it also updates the model's feedforward u(y) (the
    one the session ran with) by u ← Q[u − L·e]: ``gain`` L and ``smooth_mm`` default to
    the server's settings. 409 while the session is open; 422 naming ``y`` when its steps
    did not send y, or the scan's field when the file is refused."""
    state = request.app.state.lfd
    upload = await receive_multipart(
        request, state.settings.scratch_dir, state.settings.max_upload_bytes
    )
    try:
        out = await run_in_threadpool(_attach_scan, state, session_id, who, upload)
    finally:
        await run_in_threadpool(upload.discard)
    return JSONResponse(out, status_code=201)


def _refine(state, model_id: str, body: RefineIn) -> ModelRow:
    from lfd_deburr.learning import pass_weights

    with state.db() as db:
        parent = get_or_404(db, ModelRow, model_id, "model")
        if (parent.kind or "compensation") != "compensation":
            raise Problem(422, f"model {model_id} is a {parent.kind!r} model", "model_id")
        if parent.status != "ready":
            raise Problem(409, f"model {model_id} is {parent.status}, not ready", "model_id")
        if len(set(body.session_ids)) != len(body.session_ids):
            raise Problem(422, "a session is listed twice", "session_ids")
        passes = []
        for i, sid in enumerate(body.session_ids):
            srow = db.get(SessionRow, sid)
            if srow is None:
                raise Problem(404, f"no session {sid!r}", f"session_ids.{i}")
            if not srow.derived_dataset_id or db.get(DatasetRow, srow.derived_dataset_id) is None:
                raise Problem(
                    422,
                    f"session {sid} has no scan attached (POST /v1/sessions/{sid}/scan)",
                    f"session_ids.{i}",
                )
            passes.append(srow.derived_dataset_id)
        earlier = list((parent.lineage or {}).get("passes", []))
        calibration = [d for d in parent.dataset_ids if d not in earlier and d not in passes]
        all_passes = [d for d in earlier if d not in passes] + passes
        weights = pass_weights(len(calibration), len(all_passes), body.forgetting)
        lineage = {
            "parent": parent.id,
            "sessions": list(body.session_ids),
            "passes": all_passes,
            "forgetting": body.forgetting,
            "weights": weights,
        }
        row = ModelRow(
            id="md_" + secrets.token_hex(8),
            kind="compensation",
            name=body.name or f"{parent.name} refined",
            dataset_ids=[*calibration, *all_passes],
            config=dict(parent.config or {}),
            status="queued",
            stage="queued",
            progress=0.0,
            metrics={},
            calibration=parent.calibration,
            lineage=lineage,
            # no feedforward: the parent's u(y) cancelled the parent's residual error, which
            # the refit changes (docs/design.md §10); the new model's iterate starts at 0
        )
        db.add(row)
        db.commit()
        db.refresh(row)
        return row


@router.post(
    "/v1/models/{model_id}/refine",
    status_code=202,
    response_model=ModelOut,
    summary="Retrain a model on its datasets plus passes (a job)",
)
async def refine_model(
    request: Request, model_id: str, body: RefineIn, _: Principal = Depends(require("engineer"))
) -> ModelOut:
    """A training job on the parent's datasets plus the datasets derived from the
    ``session_ids``' scans (oldest first): newest weighted highest (pass j of n counts
    j + 1 times, calibration runs once; with ``forgetting`` λ a dataset k passes older than
    the newest weighs λ^k). The new model's ``lineage`` names its parent, the sessions and
    every pass it was trained on (a refine of a refined model keeps the earlier passes). It
    has no feedforward u(y) yet: the parent's cancelled the parent's residual error, not the
    new model's. Poll ``GET /v1/models/{id}``."""
    from service.routers.models import _out

    state = request.app.state.lfd
    row = await run_in_threadpool(_refine, state, model_id, body)
    state.jobs.submit("train", row.id)
    return _out(row)


@router.get(
    "/v1/models/{model_id}/feedforward",
    summary="The model's feedforward u(y) (JSON)",
    responses={200: {"content": {"application/json": {}}, "description": "feedforward@1"}},
)
def get_feedforward(
    request: Request,
    model_id: str,
    cell: str = Query(
        "default",
        pattern=r"^[A-Za-z0-9_.:-]{1,120}$",
        description="the cell (as a session's 'cell': the one it named, else its "
        "calibration profile's cell_name, else 'default')",
    ),
    _: Principal = Depends(require("engineer", "cell")),
) -> Response:
    """(``engineer`` or ``cell``.) ``lfd-deburr/feedforward@1`` of the model on ``cell``:
    ``y0``, ``dy`` (mm), ``u`` (mm), ``v`` (deg, the tilt, once a ``dmp-al`` pass learnt
    it), ``version``, ``gain``, ``smooth_mm`` and ``history`` (one entry per update:
    session, scan sha256, error RMS). 404 while it has none (no scan of an ``iterate``
    session on that cell yet)."""
    from service.routers.sessions import feedforward_id

    state = request.app.state.lfd
    with state.db() as db:
        get_or_404(db, ModelRow, model_id, "model")
        row = db.get(FeedforwardRow, feedforward_id(model_id, cell))
        sha = None if row is None else row.sha256
    if not sha:
        raise Problem(404, f"model {model_id} has no feedforward on cell {cell!r} yet", "cell")
    return Response(state.blobs.read(sha), media_type="application/json")
