"""SQLAlchemy 2 tables of the service (the Alembic migrations create exactly these).

Large content (dataset bundles, model artifacts, report files) lives in the blob store;
rows hold its sha256. API keys are stored as the sha256 of the key, never the key.
"""

from __future__ import annotations

import datetime as _dt
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = [
    "Base",
    "ApiKey",
    "DatasetRow",
    "ModelRow",
    "ReportRow",
    "CalibrationRow",
    "SessionRow",
    "ReportScanRow",
    "InstanceRow",
    "OutboxRow",
    "FeedforwardRow",
    "utcnow",
]


def utcnow() -> _dt.datetime:
    """Now, timezone-aware UTC."""
    return _dt.datetime.now(_dt.UTC)


class Base(DeclarativeBase):
    """Declarative base of every service table."""


_TS = DateTime(timezone=True)


class ApiKey(Base):
    """A bearer key: its sha256 (hex) and role; the key itself is never stored."""

    __tablename__ = "api_keys"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    role: Mapped[str] = mapped_column(String(16))
    name: Mapped[str] = mapped_column(String(200), default="")
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)
    revoked: Mapped[bool] = mapped_column(default=False)
    #: last time the key authenticated a request (kept to the minute: written at most once
    #: a minute per key, not per request)
    last_used: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)


class DatasetRow(Base):
    """An uploaded dataset; the bundle (a zip) is blob ``blob_sha256``."""

    __tablename__ = "datasets"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64), unique=True, index=True)
    kind: Mapped[str] = mapped_column(String(32))
    name: Mapped[str] = mapped_column(String(200))
    summary: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    blob_sha256: Mapped[str] = mapped_column(String(64))
    size: Mapped[int] = mapped_column(BigInteger)
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)


class ModelRow(Base):
    """A model of either kind and its training job (status queued/running/ready/failed/
    cancelled)."""

    __tablename__ = "models"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    #: "compensation" (deflection datasets → DMP-L/AL policies) or "skill" (demonstration
    #: datasets → the human-skill DMP, session policy "skill")
    kind: Mapped[str] = mapped_column(
        String(16), default="compensation", server_default="compensation"
    )
    name: Mapped[str] = mapped_column(String(200))
    dataset_ids: Mapped[list[str]] = mapped_column(JSON)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    stage: Mapped[str] = mapped_column(String(64), default="")
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    artifact_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    #: {"id", "hash", "cell_name"} of the calibration profile, or None
    calibration: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)
    started: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    finished: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    #: last sign of life of the worker running the job (written every few seconds)
    heartbeat: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    #: process id of the worker that claimed the job
    worker_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: how many times a worker claimed the job (a retry after a lost worker is one more)
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: ``<instance id>/<run>`` of the process running (or last running) the job
    owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    #: one record per attempt: ``{"attempt", "owner", "started", "ended", "outcome"}``
    attempt_log: Mapped[list | None] = mapped_column(JSON, nullable=True)
    #: a refined model's provenance: {"parent", "sessions", "passes", "forgetting",
    #: "weights"} (docs/design.md §10), or None
    lineage: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    #: blob of the model's feedforward u(y) (``lfd-deburr/feedforward@1``), or None
    feedforward_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    #: its version (updates applied), None without one
    feedforward_version: Mapped[int | None] = mapped_column(Integer, nullable=True)


class ReportRow(Base):
    """A batch form-error report and its job (status as :class:`ModelRow`); files are blobs
    once ready."""

    __tablename__ = "reports"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    stage: Mapped[str] = mapped_column(String(64), default="")
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    json_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    csv_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    html_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    #: a fanned-out report: its scans (``report_scans`` rows) and how many are analysed
    scans_total: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    scans_done: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: its plot phase: ``{"scales": {"deviation", "removal"} (mm), "chunk": scans per
    #: plot task}``, set once every scan is analysed
    plot_plan: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)
    started: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    finished: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    #: last sign of life of the worker running the job (written every few seconds)
    heartbeat: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    #: process id of the worker that claimed the job
    worker_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: how many times a worker claimed the job (a retry after a lost worker is one more)
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: ``<instance id>/<run>`` of the process running (or last running) the job
    owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    #: one record per attempt: ``{"attempt", "owner", "started", "ended", "outcome"}``
    attempt_log: Mapped[list | None] = mapped_column(JSON, nullable=True)


class CalibrationRow(Base):
    """A validated calibration profile, addressed by its content hash."""

    __tablename__ = "calibrations"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    content_hash: Mapped[str] = mapped_column(String(80), unique=True)
    cell_name: Mapped[str] = mapped_column(String(200))
    profile: Mapped[dict[str, Any]] = mapped_column(JSON)
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)


class SessionRow(Base):
    """What is kept of a correction session: its set-up and, once closed, its summary."""

    __tablename__ = "sessions"
    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    key_id: Mapped[str] = mapped_column(String(40), ForeignKey("api_keys.id"))
    model_id: Mapped[str | None] = mapped_column(String(40), nullable=True)
    policy: Mapped[str] = mapped_column(String(32))
    dt: Mapped[float] = mapped_column(Float)
    calibration_hash: Mapped[str] = mapped_column(String(80))
    settings: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default="open")
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    cycles: Mapped[int] = mapped_column(Integer, default=0)
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)
    closed: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    #: the instance (``Settings.instance_id``) the session lives on
    instance_id: Mapped[str | None] = mapped_column(String(120), nullable=True)
    #: blob of the per-cycle log (pass-log CSV), stored when the session closes
    log_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    #: the ``deflection`` dataset derived from the log and the post-pass scan
    derived_dataset_id: Mapped[str | None] = mapped_column(String(40), nullable=True)


class FeedforwardRow(Base):
    """A model's feedforward u(y) on one cell (docs/design.md §10): u belongs to one robot
    and fixture, so it is keyed by model and cell; the id is ``{model_id}/{cell}``, so two
    first updates of one cell cannot both be inserted."""

    __tablename__ = "feedforwards"
    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    model_id: Mapped[str] = mapped_column(String(40), index=True)
    cell: Mapped[str] = mapped_column(String(120))
    #: blob of the ``lfd-deburr/feedforward@1`` JSON
    sha256: Mapped[str] = mapped_column(String(64))
    version: Mapped[int] = mapped_column(Integer)
    updated: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)


class ReportScanRow(Base):
    """One scan of a fanned-out report: a job of its own (status as :class:`ModelRow`);
    its analysis (a :class:`lfd_deburr.reports.analysis.ScanSummary`) is blob
    ``result_sha256`` once ready."""

    __tablename__ = "report_scans"
    id: Mapped[str] = mapped_column(String(60), primary_key=True)
    report_id: Mapped[str] = mapped_column(String(40), index=True)
    idx: Mapped[int] = mapped_column(Integer)
    #: ``analyse``: scan ``idx``'s analysis (a ScanSummary blob); ``plot``: the maps of
    #: chunk ``idx`` of the scans (:func:`lfd_deburr.reports.batch.plots_to_bytes` blob)
    phase: Mapped[str] = mapped_column(String(16), default="analyse", server_default="analyse")
    status: Mapped[str] = mapped_column(String(16), default="queued", index=True)
    #: text("''"), not "": the same DDL (DEFAULT ''), and Alembic's comparison of the
    #: models with a migrated database reads a plain "" as no default
    stage: Mapped[str] = mapped_column(String(64), default="", server_default=text("''"))
    progress: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    result_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    created: Mapped[_dt.datetime | None] = mapped_column(_TS, default=utcnow, nullable=True)
    started: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    finished: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    heartbeat: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    worker_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: how many times a worker claimed the job (a retry after a lost worker is one more)
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: ``<instance id>/<run>`` of the process running (or last running) the job
    owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    #: one record per attempt: ``{"attempt", "owner", "started", "ended", "outcome"}``
    attempt_log: Mapped[list | None] = mapped_column(JSON, nullable=True)


class InstanceRow(Base):
    """A live (or once live) API instance or worker: one row per run of a process."""

    __tablename__ = "instances"
    #: ``<instance id>/<run>``: the owner string of the jobs it runs
    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    instance_id: Mapped[str] = mapped_column(String(120), index=True)
    #: "api" or "worker"
    role: Mapped[str] = mapped_column(String(16))
    #: the URL clients reach it at (API instances)
    url: Mapped[str | None] = mapped_column(String(300), nullable=True)
    started: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)
    heartbeat: Mapped[_dt.datetime | None] = mapped_column(_TS, nullable=True)


class OutboxRow(Base):
    """A plant-floor event not yet acknowledged by the MQTT broker (service/events.py):
    written in the transaction of its cause, deleted once the broker's PUBACK came; sent in
    ``id`` order."""

    __tablename__ = "event_outbox"
    #: ids never reused after the drained rows are deleted (each event's ``event_id``)
    __table_args__ = {"sqlite_autoincrement": True}
    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    #: the cell's topic level (``lfd/<site>/<cell>/<kind>``)
    cell: Mapped[str] = mapped_column(String(100))
    #: the topic's suffix: ``state``, ``session/opened``, ``pass/result``, ...
    kind: Mapped[str] = mapped_column(String(32))
    #: sent with the MQTT retain flag (the cell's state)
    retained: Mapped[bool] = mapped_column(Boolean, default=False)
    #: the event's JSON (without ``event_id`` and ``site``, added when it is sent)
    payload: Mapped[str] = mapped_column(Text)
    created: Mapped[_dt.datetime] = mapped_column(_TS, default=utcnow)
