"""``/v1/datasets``: upload (a zip bundle, or a manifest plus files), list, get, delete.

An upload is streamed to a scratch folder in the data directory (size-limited), unpacked
and validated by :func:`lfd_deburr.datasets.read_dataset` in a throw-away
subprocess with memory and time limits (:mod:`service.validation`: a reader that crashes
costs that process, not the server), and stored as one canonical zip blob (manifest.json
and the files it names, in name order). The dataset id is the content id
of the dataset, so the same content uploaded twice — zipped or as files — has one id.
"""

from __future__ import annotations

import hashlib
import os
import re
import zipfile
from pathlib import Path
from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.auth import CELL_UPLOAD_KINDS, Principal, require
from service.bodies import BoundedJSONRoute
from service.deps import get_db
from service.problems import Problem
from service.routers._common import get_or_404, iso
from service.routers.paging import CURSOR, LIMIT, page
from service.schemas import PROBLEM_RESPONSES, DatasetList, DatasetOut
from service.storage.models import DatasetRow, ModelRow
from service.uploads import Upload, receive_multipart, safe_relative_name
from service.validation import validate_upload

_SAFE_LABEL = re.compile(r"^[A-Za-z0-9._ -]{1,100}$")

router = APIRouter(tags=["datasets"], responses=PROBLEM_RESPONSES, route_class=BoundedJSONRoute)

_UPLOAD_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "properties": {
                    "bundle": {
                        "type": "string",
                        "format": "binary",
                        "description": "a .zip holding manifest.json and the files it names",
                    },
                    "manifest": {
                        "type": "string",
                        "description": "manifest.json text (instead of bundle)",
                    },
                    "files": {
                        "type": "array",
                        "items": {"type": "string", "format": "binary"},
                        "description": "one part per file the manifest names (file name as in the manifest)",
                    },
                },
                # one form or the other (``_assemble`` refuses both, neither, or another
                # field): a bundle alone, or a manifest with or without files
                "additionalProperties": False,
                "oneOf": [
                    {"required": ["bundle"], "maxProperties": 1},
                    {
                        "required": ["manifest"],
                        "properties": {"manifest": {}, "files": {}},
                        "additionalProperties": False,
                    },
                ],
            }
        }
    },
}


def _out(row: DatasetRow) -> DatasetOut:
    return DatasetOut(
        id=row.id,
        kind=row.kind,
        name=row.name,
        sha256=row.sha256,
        summary=row.summary,
        size=row.size,
        created=iso(row.created),
    )


#: the API form of a dataset row (for the routes that derive datasets)
dataset_out = _out


def _assemble(upload: Upload, state) -> tuple[Path, Path | None, str]:
    """(dataset folder, zip bundle or None, bundle label) inside the upload's scratch
    folder; a bundle is unpacked into the folder by the validating subprocess."""
    bundles = [p for p in upload.files if p.field == "bundle"]
    if bundles:
        if (
            len(bundles) > 1
            or "manifest" in upload.fields
            or any(p.field == "files" for p in upload.files)
        ):
            raise Problem(422, "give one 'bundle', or 'manifest' + 'files', not both", "bundle")
        # name the zip as the client did, so errors read "ramp.zip:member"
        label = bundles[0].filename.replace("\\", "/").rsplit("/", 1)[-1] or "bundle.zip"
        if not _SAFE_LABEL.match(label):
            label = "bundle.zip"
        zip_path = upload.folder / "bundle" / label
        zip_path.parent.mkdir()
        os.replace(bundles[0].path, zip_path)
        return upload.folder / "dataset", zip_path, label
    manifest_parts = [p for p in upload.files if p.field == "manifest"]
    if "manifest" not in upload.fields and not manifest_parts:
        raise Problem(
            422, "multipart field 'bundle' (a .zip) or 'manifest' (+ 'files') is required", "bundle"
        )
    if len(manifest_parts) + ("manifest" in upload.fields) > 1:
        raise Problem(422, "'manifest' given twice", "manifest")
    dest = upload.folder / "dataset"
    dest.mkdir()
    if manifest_parts:
        os.replace(manifest_parts[0].path, dest / "manifest.json")
    else:
        (dest / "manifest.json").write_text(upload.fields["manifest"], encoding="utf-8")
    unknown = sorted(set(upload.fields) - {"manifest"}) + sorted(
        {p.field for p in upload.files} - {"files", "manifest"}
    )
    if unknown:
        raise Problem(422, f"unknown multipart field {unknown[0]!r}", unknown[0])
    for part in upload.files:
        if part.field != "files":
            continue
        name = safe_relative_name(part.filename, "files")
        if name == "manifest.json":
            raise Problem(422, "manifest.json goes in the 'manifest' field", "files")
        target = dest / name
        if target.exists():
            raise Problem(422, f"file {name!r} given twice", "files")
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(part.path, target)
    return dest, None, ""


def _check_ratio(bundle: Path) -> None:
    """Refuse content the job workers would refuse to unpack: a stored member over the
    library's compression-ratio limit (only a multipart upload can get here with one)."""
    from lfd_deburr.datasets import MAX_RATIO, over_ratio

    with zipfile.ZipFile(bundle) as zf:
        for info in zf.infolist():
            if over_ratio(info.file_size, info.compress_size, MAX_RATIO):
                raise Problem(
                    422,
                    f"{info.filename} compresses more than {MAX_RATIO:g}:1 "
                    "(repeated content?); stored bundles are held to that limit",
                    info.filename,
                )


def _store(upload: Upload, state, who: Principal | None = None) -> tuple[DatasetRow, bool]:
    """Validate and store an upload; (row, created). A ``cell`` key's upload must be a pass
    log (:data:`service.auth.CELL_UPLOAD_KINDS`): 403 naming the role otherwise, nothing
    stored."""
    folder, zip_path, label = _assemble(upload, state)
    if who is None or who.role != "cell":
        return store_folder(state, folder, upload.folder, zip_path, label)
    ds = validate_upload(folder, upload.folder, state.settings, zip_path, label)
    if ds["kind"] not in CELL_UPLOAD_KINDS:
        raise Problem(
            403,
            f"a 'cell' key may upload pass logs only (kind {', '.join(CELL_UPLOAD_KINDS)}), "
            f"not a {ds['kind']!r} dataset; use an engineer key",
            "Authorization",
        )
    return store_validated(state, ds)


def store_folder(
    state, folder: Path, scratch: Path, zip_path: Path | None = None, label: str = ""
) -> tuple[DatasetRow, bool]:
    """Validate a dataset folder (or a bundle to unpack into it) in the validating
    subprocess and store it as a canonical bundle; (row, created). ``scratch`` holds the
    validation's files (the caller removes it)."""
    return store_validated(state, validate_upload(folder, scratch, state.settings, zip_path, label))


def store_validated(state, ds: dict) -> tuple[DatasetRow, bool]:
    """Store a dataset that :func:`service.validation.validate_upload` accepted (its
    result ``ds``) as a canonical bundle; (row, created: False if the content was stored)."""
    with state.db() as db:
        row = db.scalar(select(DatasetRow).where(DatasetRow.sha256 == ds["sha256"]))
        if row is not None:
            return row, False
    summary = ds["summary"]
    # canonical bundle: manifest + named files, sorted, fixed times, written to a temp
    # file in the blob store and renamed into place under its sha256
    fd, tmp = state.blobs.new_temp()
    try:
        with os.fdopen(fd, "wb") as fh:
            with zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
                members = {
                    "manifest.json": ds["root"] / "manifest.json",
                    **{name: Path(p) for name, p in ds["files"].items()},
                }
                for name in sorted(members):
                    info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info.external_attr = 0o644 << 16
                    with zf.open(info, "w") as out, open(members[name], "rb") as src:
                        while chunk := src.read(1 << 20):
                            out.write(chunk)
        _check_ratio(tmp)
        digest = hashlib.sha256()
        with open(tmp, "rb") as fh:
            while chunk := fh.read(1 << 20):
                digest.update(chunk)
        blob_sha = digest.hexdigest()
        size = tmp.stat().st_size
        state.blobs.commit_temp(tmp, blob_sha)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    row = DatasetRow(
        id=ds["id"],
        sha256=ds["sha256"],
        kind=ds["kind"],
        name=ds["name"],
        summary=summary,
        blob_sha256=blob_sha,
        size=size,
    )
    with state.db() as db:
        db.add(row)
        try:
            db.commit()
        except IntegrityError:  # the same content uploaded concurrently
            db.rollback()
            return db.scalar(select(DatasetRow).where(DatasetRow.sha256 == ds["sha256"])), False
    return row, True


@router.post(
    "/v1/datasets",
    status_code=201,
    response_model=DatasetOut,
    openapi_extra={"requestBody": _UPLOAD_BODY},
    responses={200: {"model": DatasetOut, "description": "the same content is stored already"}},
    summary="Upload a dataset",
)
async def upload_dataset(
    request: Request, who: Principal = Depends(require("engineer", "cell"))
) -> Response:
    """Multipart: ``bundle`` (a .zip), or ``manifest`` (JSON text) plus one ``files`` part
    per file it names. A ``cell`` key uploads pass logs only (403 for any other kind). 201 with the new dataset; 200 if the same content is stored already;
    413 over the size limit (nothing stored); 422 naming the bad file, member or field,
    also when a reader crashed or ran out of memory or time in the validating subprocess."""
    state = request.app.state.lfd
    upload = await receive_multipart(
        request, state.settings.scratch_dir, state.settings.max_upload_bytes
    )
    try:
        row, created = await run_in_threadpool(_store, upload, state, who)
    finally:
        await run_in_threadpool(upload.discard)
    return JSONResponse(_out(row).model_dump(mode="json"), status_code=201 if created else 200)


@router.get("/v1/datasets", response_model=DatasetList, summary="List datasets")
def list_datasets(
    kind: Literal["deflection", "demonstration", "scan", "pass-log"] | None = Query(
        None,
        description="only datasets of this kind (datasets have no job "
        "status: a stored dataset is complete)",
    ),
    limit: int = LIMIT,
    cursor: str | None = CURSOR,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> DatasetList:
    """Datasets, newest first, a page at a time (``next_cursor`` for the next)."""
    stmt = select(DatasetRow)
    if kind is not None:
        stmt = stmt.where(DatasetRow.kind == kind)
    rows, after = page(db, stmt, DatasetRow, limit, cursor)
    return DatasetList(datasets=[_out(r) for r in rows], next_cursor=after)


@router.get("/v1/datasets/{dataset_id}", response_model=DatasetOut, summary="Get a dataset")
def get_dataset(
    dataset_id: str, _: Principal = Depends(require("engineer")), db: Session = Depends(get_db)
) -> DatasetOut:
    """One dataset by id."""
    row = get_or_404(db, DatasetRow, dataset_id, "dataset")
    return _out(row)


@router.delete("/v1/datasets/{dataset_id}", status_code=204, summary="Delete a dataset")
def delete_dataset(
    request: Request,
    dataset_id: str,
    _: Principal = Depends(require("engineer")),
    db: Session = Depends(get_db),
) -> Response:
    """Remove a dataset and its bundle (models trained on it keep their artifacts)."""
    row = get_or_404(db, DatasetRow, dataset_id, "dataset")
    busy = [
        m.id
        for m in db.scalars(select(ModelRow).where(ModelRow.status.in_(("queued", "running"))))
        if dataset_id in (m.dataset_ids or [])
    ]
    if busy:
        raise Problem(409, f"model {busy[0]} is training on this dataset", "dataset_id")
    blob = row.blob_sha256
    db.delete(row)
    db.commit()
    if db.scalar(select(DatasetRow).where(DatasetRow.blob_sha256 == blob)) is None:
        request.app.state.lfd.blobs.delete(blob)
    return Response(status_code=204)
